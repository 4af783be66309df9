"""Run folder names: a config value as one folder name, and a sweep run's name from what the
sweep varies, kept short enough for any file system."""

from __future__ import annotations

from pathlib import Path

from omegaconf import OmegaConf


def safe_path_part(value) -> str:
    """A config value as one folder name: characters other than letters, digits and `=.,_+-`
    replaced, and a name of dots alone (`..`) made harmless, so that no value writes outside
    outputs/."""
    import re

    part = re.sub(r"[^A-Za-z0-9=.,_+-]", "_", str(value))
    return "_" if not part.strip(".") else part


SWEEP_FUNCTIONS = ("range(", "choice(", "interval(", "glob(", "sort(", "shuffle(", "tag(")
MAX_RUN_NAME = 100


def _is_sweep(value: str) -> bool:
    """Whether an override's value asks for several runs: a top-level comma list or a sweep function."""
    depth = 0
    for char in value:
        depth += char in "[{("
        depth -= char in "]})"
        if char == "," and depth == 0:
            return True
    return value.startswith(SWEEP_FUNCTIONS)


def sweep_run_name(job_overrides, sweeper_params, sweep_dir=None, argv=None) -> str:
    """A sweep run's folder name: its own values of the keys that the sweep varies (the sweeper's
    params and the sweep's comma lists), e.g. `model=dirac,seed=0`, with characters other than
    letters, digits and `=.,_+-` replaced, and names beyond 100 characters cut and ended by a
    hash of the whole. The run's full overrides stay in its .hydra/ folder.

    The sweep's overrides are read from `<sweep_dir>/multirun.yaml`, which Hydra writes before
    launching (a launcher such as submitit resolves this name in the job's own process, whose
    command line is not the sweep's), else from `argv` (default: this process's)."""
    import re
    import sys

    if argv is None:
        saved = Path(sweep_dir) / "multirun.yaml" if sweep_dir else None
        argv = (
            list(OmegaConf.load(saved).hydra.overrides.task) if saved is not None and saved.is_file() else sys.argv[1:]
        )
    key = lambda override: override.split("=", 1)[0].lstrip("+~")  # noqa: E731
    varying = set(sweeper_params or ())
    varying |= {key(a) for a in argv if "=" in a and _is_sweep(a.split("=", 1)[1])}
    name = ",".join(o for o in job_overrides if key(o) in varying) or "run"
    return short_name(re.sub(r"[^A-Za-z0-9=.,_+-]", "_", name))


def short_name(name: str) -> str:
    """`name` as a folder name of at most MAX_RUN_NAME characters (file systems allow 255): a
    longer one is cut and ended by a hash of the whole, so that different names stay different."""
    import hashlib

    if len(name) <= MAX_RUN_NAME:
        return name
    return f"{name[: MAX_RUN_NAME - 9]}-{hashlib.sha1(name.encode()).hexdigest()[:8]}"
