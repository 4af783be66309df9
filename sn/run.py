"""Hydra entry point: `python -m sn.run task=temporal model=dirac [experiment=quick]`."""

from __future__ import annotations

import logging
import os
import signal
import sys
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from hydra.experimental.callback import Callback
from hydra.types import RunMode
from lightning.pytorch.utilities.exceptions import SIGTERMException
from omegaconf import DictConfig, OmegaConf

from sn.errors import UserError
from sn.resume import resume_config
from sn.runs import RUN_CONFIG, write_file, write_json
from sn.config import register_resolvers
from sn.resume import resumed_run_dir
from sn.runs import CONFIG_MODULE
from sn.signals import TerminatedBeforeTraining
from sn.train import train

log = logging.getLogger("sn")
# Before @hydra.main composes the config (also in a submitit job, which imports this module).
register_resolvers()


def run_log_handlers() -> list[logging.FileHandler]:
    """The handlers of Hydra's job logging that write the run folder's run.log."""
    return [h for h in logging.getLogger().handlers if isinstance(h, logging.FileHandler)]


def log_to_run_file() -> None:
    """Lightning's messages into run.log as well: Hydra's job logging writes the root logger's
    records there, but Lightning's logger does not pass its records up."""
    lightning = logging.getLogger("lightning.pytorch")
    for handler in run_log_handlers():
        if handler not in lightning.handlers:
            lightning.addHandler(handler)


class SweepFailures(Callback):
    """Hydra callback (conf/config.yaml): a sweep in which any run failed on a user error exits 1
    at its end, with one line naming those runs; each run's failed.json holds its message."""

    def on_multirun_end(self, config: DictConfig, **kwargs) -> None:
        sweep = Path(config.hydra.sweep.dir)
        failed = sorted(path.parent for path in sweep.glob("*/failed.json"))
        if failed:
            runs = sorted(path.parent.parent for path in sweep.glob("*/.hydra/overrides.yaml"))
            names = ", ".join(folder.name for folder in failed)
            print(
                f"error: {len(failed)} of the sweep's {len(runs)} runs failed ({names}); each run's "
                f"failed.json in {sweep} says why",
                file=sys.stderr,
            )
            sys.exit(1)


def record_failure(output_dir: str, error: str, message: str, exc_info) -> None:
    """failed.json and a line in run.log: a failed run says so in its folder, for whoever reads the
    sweep later; a failed resume in place in its own .hydra/resume-<n>/, so that the run's state
    stays what its checkpoint says. Into run.log only: the console gets the message, or the traceback."""
    subdir = HydraConfig.get().output_subdir or ""
    folder = Path(output_dir) / subdir if subdir.startswith(".hydra/resume-") else Path(output_dir)
    write_json({"error": error, "message": message}, folder / "failed.json")
    record = log.makeRecord(log.name, logging.ERROR, __file__, 0, f"{error}: {message}", None, exc_info)
    for handler in run_log_handlers():
        handler.handle(record)


def closing_lines(results: dict, output_dir: str) -> list[str]:
    """What a finished run tells its user: the test metric's mean and median (and its terms, e.g.
    accuracy), the same for the predictors that need no learning on the same test, and the
    commands to go on with."""
    test, task = results["test"], results["task"]
    lines = [
        f"{task} / {results['model']}: test {test['metric']}: {_summary(test)} (std {_number(test['std'])}, over "
        f"{test['count']} samples); in {output_dir}/results.json"
    ]
    for entry in results.get("no_learning", {}).values():
        lines.append(f"  no learning, {entry['label']}, on the same test: {_summary(entry['test'])}")
    lines += [
        "  next: tensorboard --logdir outputs   (the curves and pictures of every run)",
        f"        python -m sn.run --multirun --config-dir sweeps --config-name {task}_models experiment=quick"
        "   (the four models)",
        f"        python -m sn.report outputs/{task}/multirun/<time>   (their table, with these rows)",
    ]
    return lines


def _number(value) -> str:
    return f"{value:.4g}" if isinstance(value, (int, float)) else str(value)  # "-": a row without it


def _summary(test: dict) -> str:
    """`mean M, median D; <term> T, ...` of a results.json test entry, with what it has."""
    text = f"mean {_number(test['mean'])}" + (f", median {_number(test['median'])}" if "median" in test else "")
    terms = [f"{name} {_number(term['mean'])}" for name, term in (test.get("terms") or {}).items()]
    return text + (f"; {', '.join(terms)}" if terms else "")


def resumed_config(cfg: DictConfig, output_dir: str) -> DictConfig:
    """`cfg`, or for a resume in place the run's own config (sn.resume), written over the config
    that Hydra saved for this resume (.hydra/resume-<n>/config.yaml), so that it records what trains."""
    run = resumed_run_dir(cfg.resume)
    if run is None or not (run / RUN_CONFIG).is_file():
        return cfg
    hydra_cfg = HydraConfig.get()
    cfg = resume_config(run, cfg, list(hydra_cfg.overrides.task), dict(hydra_cfg.runtime.choices))
    write_file(Path(output_dir) / hydra_cfg.output_subdir, "config.yaml", OmegaConf.to_yaml(cfg))
    return cfg


@hydra.main(version_base="1.3", config_path=f"pkg://{CONFIG_MODULE}", config_name="config")
def main(cfg: DictConfig) -> float:
    output_dir = HydraConfig.get().runtime.output_dir
    log_to_run_file()
    log.info(f"run folder {output_dir}; its resolved config is .hydra/config.yaml there")
    try:
        cfg = resumed_config(cfg, output_dir)
        results = train(cfg, output_dir)
    except TerminatedBeforeTraining as err:
        # Before training: no checkpoint, and Lightning's SIGTERM message has not run.
        message = (
            f"{err} before training, while the run was prepared and its data generated: the data finished "
            "are cached; run the same command again to go on"
        )
        record_failure(output_dir, "TerminatedBeforeTraining", message, None)
        print(f"error: {message}", file=sys.stderr)
        sys.exit(128 + signal.SIGTERM)
    except SIGTERMException:
        # The checkpoint is saved (sn.train.RunCheckpoints); exit as a terminated process does.
        sys.exit(128 + signal.SIGTERM)
    except Exception as err:
        record_failure(output_dir, type(err).__name__, str(err), None if isinstance(err, UserError) else sys.exc_info())
        # A user error's message names the key or file and the fix, and a traceback would bury
        # it. In a sweep the other jobs still run, and SweepFailures fails the sweep at its end.
        if not isinstance(err, UserError) or os.environ.get("HYDRA_FULL_ERROR") == "1":
            raise
        print(f"error: {err}", file=sys.stderr)
        if HydraConfig.get().mode == RunMode.MULTIRUN:
            return float("nan")
        sys.exit(1)
    for line in closing_lines(results, output_dir):
        log.info(line)
    return results["test"]["mean"]


if __name__ == "__main__":
    main()
