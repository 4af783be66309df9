"""`python -m sn.run resume=<run folder>`: the config that a resume in place trains with.

A resume in place continues a run with the run's own config, read from its folder, so that the
command that a run prints on SIGTERM (and that a SLURM requeue runs) is the whole command: no
override of the original needs typing again. Typed overrides may change only RESUME_MAY_CHANGE;
any other that differs from the run's own value or config choice is refused, naming it.

The run folder is untrusted input (sn.runs): its config is read as the reading commands read one,
its resolvers refused and every `_target_` checked, also once resolved. Training builds the
callbacks and loggers too, so theirs are checked alike, but for an entry that the command line
gives again itself: a user's own callback is theirs to run, not a shared folder's.
"""

from __future__ import annotations

import os
import re
import shlex
from pathlib import Path

import yaml
from omegaconf import DictConfig, OmegaConf

from sn.checkpoints import CHECKPOINT
from sn.errors import ConfigError
from sn.nn import with_declared_pattern
from sn.runs import RUN_CONFIG, is_data_cache, links_in, read_run_config, resolved_checked, without_users_own
from sn.tasks.statistics import STATISTICS_KEYS

# What a resume in place may change (a key, or any key below it): the length of training, this
# machine's threads and data cache (keyed by content, so any cache holds the same data), precise
# BatchNorm's batches (they change what validation and the test read, not the weights; results.json
# records each setting with the step it began at, PreciseBatchNorm.record), and the resume itself.
RESUME_MAY_CHANGE = ("trainer.max_steps", "threads", "data.cache_dir", "callbacks.precise_batchnorm", "resume")
PRECISE_BATCHNORM = "callbacks.precise_batchnorm"
HYDRA_RECORD = Path(".hydra") / "hydra.yaml"


def may_change(key: str) -> bool:
    """Whether a resume in place may change `key` (RESUME_MAY_CHANGE)."""
    return any(key == allowed or key.startswith(f"{allowed}.") for allowed in RESUME_MAY_CHANGE)


def resume_command(run: Path) -> str:
    """The shell command that resumes `run` (a run folder in place, or a checkpoint into a new run
    folder), quoted for Hydra's override grammar where the path needs it (a sweep run's folder,
    `model=dirac`, holds an `=`) and then for the shell."""
    value = str(run)
    if not re.fullmatch(r"[\w/.+:@-]+", value):
        # Hydra's quoted value: backslashes are doubled only before a quote (and the closing one).
        value = "'" + re.sub(r"(\\*)('|$)", lambda m: m[1] * 2 + ("\\'" if m[2] else ""), value) + "'"
    override = f"resume={value}"
    if shlex.quote(override) != override:
        override = f'"{override}"' if not re.search(r'["$`\\!]', override) else shlex.quote(override)
    return f"python -m sn.run {override}"


def recorded_choices(run: Path) -> dict[str, str] | None:
    """The config-group choices that Hydra recorded when the run started (`hydra.runtime.choices` of
    .hydra/hydra.yaml), or None where the run folder holds no readable record of them."""
    try:
        choices = yaml.safe_load((run / HYDRA_RECORD).read_text())["hydra"]["runtime"]["choices"]
    except (OSError, UnicodeDecodeError, yaml.YAMLError, KeyError, TypeError):
        return None
    return {str(k): str(v) for k, v in choices.items()} if isinstance(choices, dict) else None


def _typed_keys(overrides: list[str]) -> list[str]:
    """The key or config group of each command-line override, by Hydra's own parser."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    return [o.key_or_group for o in OverridesParser.create().parse_overrides(list(overrides))]


def _plain(value):
    return OmegaConf.to_container(value, resolve=True) if OmegaConf.is_config(value) else value


def resume_config(run: Path, composed: DictConfig, typed: list[str], choices: dict[str, str]) -> DictConfig:
    """The config of a resume in place of `run`: the run's own, with the typed overrides of
    RESUME_MAY_CHANGE taken from `composed` (what Hydra composed of the command line `typed`, whose
    config-group choices are `choices`). ConfigError naming each typed override that would change
    anything else."""
    path = run / RUN_CONFIG

    def users_own(name: str, entry: str, value) -> bool:  # given again on this command line
        given = OmegaConf.select(composed, f"{name}.{entry}")
        return given is not None and key_typed(f"{name}.{entry}") and _plain(given) == value

    def key_typed(key: str) -> bool:
        return any(key == k or key.startswith(f"{k}.") for k in keys)

    keys = _typed_keys(typed)
    cfg = OmegaConf.create(read_run_config(run, keep_training_nodes=True, users_own=users_own))
    recorded = recorded_choices(run)
    differ = []
    for key in keys:
        if may_change(key):
            continue
        if key in choices:  # a config group: as the run chose it, or refused
            was = "not recorded" if recorded is None else recorded.get(key)
            if was != choices[key]:
                differ.append(f"{key} ({was} -> {choices[key]})")
        elif _plain(OmegaConf.select(cfg, key)) != _plain(OmegaConf.select(composed, key)):
            differ.append(
                f"{key} ({_plain(OmegaConf.select(cfg, key))!r} -> {_plain(OmegaConf.select(composed, key))!r})"
            )
    if differ:
        raise ConfigError(
            f"resume={run} continues that run in place, with its own config ({path}); the command line "
            f"differs in {', '.join(differ)}. Only {', '.join(RESUME_MAY_CHANGE[:-1])} may change (the command "
            f"that the run printed, {resume_command(run)}, needs nothing else); to train on with other "
            f"settings, start a new run folder from its checkpoint: {resume_command(run / 'checkpoints' / 'last.ckpt')}"
        )
    if OmegaConf.select(cfg, PRECISE_BATCHNORM) is None and OmegaConf.select(composed, PRECISE_BATCHNORM) is not None:
        # A run from before precise BatchNorm goes on with sn's own, and the protocol keys it reads.
        keys.append(PRECISE_BATCHNORM)
        for key in STATISTICS_KEYS:
            if key not in cfg:
                cfg[key] = composed.get(key)
    for key in keys:
        if may_change(key):
            given = OmegaConf.select(composed, key)
            if given is None:  # removed on the command line (~key)
                parent, _, last = key.rpartition(".")
                node = OmegaConf.select(cfg, parent) if parent else cfg
                if node is not None and last in node:
                    del node[last]
            else:
                OmegaConf.update(cfg, key, given, merge=False)
    cache = OmegaConf.select(cfg, "data.cache_dir")
    if cache is not None and not is_data_cache(cache):  # its owner's machine's: this one's default serves
        OmegaConf.update(cfg, "data.cache_dir", None, merge=False)
    resolved = OmegaConf.create(without_users_own(OmegaConf.to_container(cfg, resolve=False), users_own))
    resolved_checked(resolved, path)
    return cfg


def resumed_run_dir(resume: str | None) -> Path | None:
    """The run folder that `resume` names (a run folder holding checkpoints/last.ckpt), or None
    for a checkpoint file or no resume; a folder without a checkpoint is an error, and so is one
    holding a symbolic link: training writes into the folder, and must not write through a link."""
    if resume is None or not Path(resume).is_dir():
        return None
    if not (Path(resume) / CHECKPOINT).is_file():
        raise ConfigError(
            f"resume={resume}: the folder holds no {CHECKPOINT}; give a run folder that has "
            "saved a checkpoint, or a checkpoint file"
        )
    links = links_in(Path(resume))
    if links:
        raise ConfigError(
            f"resume={resume}: {links[0]}{f' (and {len(links) - 1} more)' if len(links) > 1 else ''} is a "
            "symbolic link, and a resume in place writes into the run folder; remove the links, or start "
            f"a new run folder from its checkpoint: resume={Path(resume) / CHECKPOINT}"
        )
    if not os.access(resume, os.W_OK):  # a shared, mounted result: say so before Hydra's run.log fails
        raise ConfigError(
            f"resume={resume}: the run folder is read-only, and a resume in place writes its checkpoints "
            f"and logs there; copy the run folder somewhere writable, or start a new run folder from its "
            f"checkpoint: resume={Path(resume) / CHECKPOINT}"
        )
    return Path(resume).resolve()


def resumable_folder(resume: str | None) -> Path | None:
    """resumed_run_dir without its error: Hydra's resolvers must not raise (their errors surface as
    Hydra's own), so a folder without a checkpoint is reported by train() instead."""
    try:
        return resumed_run_dir(resume)
    except ConfigError:
        return None


def resume_subdir(resume: str | None) -> str:
    """Where Hydra writes this run's config: `.hydra`, or for a resume in place
    `.hydra/resume-<n>`, the next free n, so that the run's first config and every resume's stay."""
    run = resumable_folder(resume)
    if run is None:
        return ".hydra"
    return f".hydra/resume-{len(list((run / '.hydra').glob('resume-*'))) + 1}"


def _flat(node, prefix: str = "") -> dict:
    if not isinstance(node, dict):
        return {prefix[:-1]: node}
    return {k: v for key, value in node.items() for k, v in _flat(value, f"{prefix}{key}.").items()}


def check_same_config(run: Path, cfg: DictConfig) -> None:
    """ConfigError unless `cfg` is the run's own config (.hydra/config.yaml, where Hydra made the
    run) but for RESUME_MAY_CHANGE: resuming in place must not rewrite what produced the checkpoint."""
    saved = run / ".hydra" / "config.yaml"
    if not saved.is_file():  # a folder that train() wrote without Hydra: check_resumable checks its model
        return
    # Unresolved, so that values that follow an allowed key (schedule.total_steps follows
    # trainer.max_steps) compare as the same interpolation.
    was = OmegaConf.to_container(OmegaConf.load(saved), resolve=False)
    if isinstance(was.get("model"), dict):  # a run from before the models were configs
        was["model"] = with_declared_pattern(was["model"])
    was = _flat(was)
    now = _flat(OmegaConf.to_container(cfg, resolve=False))
    # A run from before the protocol keys (STATISTICS_KEYS) takes them (sn.resume).
    differ = sorted(
        k
        for k in set(was) | set(now)
        if was.get(k) != now.get(k) and not may_change(k) and not (k in STATISTICS_KEYS and k not in was)
    )
    if differ:
        shown = ", ".join(f"{k} ({was.get(k)!r} -> {now.get(k)!r})" for k in differ[:8])
        raise ConfigError(
            f"resume={run} continues that run in place, with its own config; this one differs in "
            f"{shown}{' ...' if len(differ) > 8 else ''}. Only {', '.join(RESUME_MAY_CHANGE[:-1])} may "
            f"change; to train on with other settings, start a new run folder from its checkpoint: "
            f"resume={run / CHECKPOINT}"
        )
