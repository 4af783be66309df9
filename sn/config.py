"""Configs to objects: composing a config as `python -m sn.run` does (its resolvers and config
groups), checking its keys and each `_target_`'s arguments, and building the task and its data."""

from __future__ import annotations

import secrets
from collections.abc import Sequence

from hydra import compose, initialize_config_module
from hydra.errors import InstantiationException
from hydra.utils import instantiate as hydra_instantiate
from omegaconf import DictConfig, OmegaConf

from sn.data.module import MeshDataModule
from sn.errors import ConfigError
from sn.names import safe_path_part, sweep_run_name
from sn.resume import resumable_folder, resume_subdir
from sn.runs import CONFIG_MODULE
from sn.tasks.base import Task
from sn.tasks.statistics import STATISTICS_KEYS, check_protocol

# The precisions that sn trains and tests in (Lightning's names): the float32 reference, and bf16
# autocast with the sparse products' float32 islands. Lightning's others fail here: 64-true after training
# starts, bf16-true in a sparse kernel that torch lacks, 16-mixed untested.
PRECISIONS = ("32-true", "bf16-mixed")


def check_precision(precision) -> None:
    """ConfigError before anything runs, for a trainer.precision that sn does not run in."""
    if str(precision) not in PRECISIONS:
        raise ConfigError(
            f"trainer.precision={precision}: sn trains in {' or '.join(PRECISIONS)} (float32, or bfloat16 "
            "autocast where the CPU or GPU has bfloat16 units; see the README's Mixed precision)"
        )


def register_resolvers() -> None:
    """The resolvers that conf/config.yaml's run folders use; sn.run and load_config call this
    before Hydra composes a config (once per process: run_id's cache must stay)."""
    if OmegaConf.has_resolver("run_id"):
        return
    # `${run_id:}` in a run folder's name: random, drawn once per process, so that two runs
    # started in the same second (the time stamp's resolution) never share a folder.
    OmegaConf.register_new_resolver("run_id", lambda: secrets.token_hex(3), use_cache=True, replace=True)
    OmegaConf.register_new_resolver("path_part", safe_path_part, replace=True)
    # Hydra's run folder: the resumed run's own when resume= names one, so that it continues in place.
    OmegaConf.register_new_resolver("run_dir", lambda resume, new: str(resumable_folder(resume) or new), replace=True)
    # Cached: Hydra resolves its output folder more than once, and the first resume-<n> must stay.
    OmegaConf.register_new_resolver("resume_subdir", resume_subdir, use_cache=True, replace=True)
    OmegaConf.register_new_resolver("sweep_run_name", sweep_run_name, replace=True)


def load_config(overrides: Sequence[str] = ()) -> DictConfig:
    """The composed config for command-line style overrides, as `python -m sn.run` sees it
    (without the hydra node)."""
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    register_resolvers()
    with initialize_config_module(CONFIG_MODULE, version_base="1.3"):
        try:
            return compose("config", overrides=list(overrides))
        except (HydraException, OmegaConfBaseException) as err:
            # Hydra's own message names the override and the fix; its traceback would bury it.
            raise ConfigError(" ".join(str(err).split())) from None


def config_group(group: str) -> list[str]:
    """The option names of one config group (conf/<group>/): its files' names, sorted."""
    import importlib.resources

    folder = importlib.resources.files(CONFIG_MODULE).joinpath(group)
    return sorted(entry.name.removesuffix(".yaml") for entry in folder.iterdir() if entry.name.endswith(".yaml"))


def model_names() -> list[str]:
    """What `model=<name>` can pick: the files of conf/model, the paper's four first, in its order."""
    from sn.nn import paper_rank

    return sorted(config_group("model"), key=lambda name: (paper_rank(name), name))


def task_names() -> list[str]:
    """What `task=<name>` can pick: the files of conf/task."""
    return config_group("task")


def backbone_constructor(model: str):
    """conf/model/<model>.yaml's backbone constructor: called with in_channels and out_channels,
    and any of the model's keys to override."""
    return instantiate(load_config([f"model={model}"]).model, "model")


_SIMPLE_TYPES = (bool, int, float, str)


def _simple_types(hint) -> tuple[type, ...] | None:
    """The plain types a type hint allows (float takes int), None where it allows more than those."""
    import types
    import typing

    options = typing.get_args(hint) if typing.get_origin(hint) in (typing.Union, types.UnionType) else (hint,)
    options = tuple(o for o in options if o is not type(None))
    if not options or not all(o in _SIMPLE_TYPES for o in options):
        return None
    return options + ((int,) if float in options else ())


def check_arguments(node, key: str) -> None:
    """ConfigError naming `key`.<name> for a config entry that its `_target_`'s constructor does
    not take, or whose value is not of the plain type (int, float, str, bool) it declares: these
    would otherwise fail deep inside, with a traceback."""
    import inspect
    import typing

    from hydra.utils import get_object

    target = get_object(node["_target_"])
    parameters, hints, takes_any = {}, {}, False
    # A constructor's **kwargs go on to its base's (a data module's loading arguments): follow them.
    for function in (
        [c.__init__ for c in target.__mro__ if "__init__" in vars(c)] if inspect.isclass(target) else [target]
    ):
        own = inspect.signature(function).parameters
        parameters.update({n: p for n, p in own.items() if p.kind is not inspect.Parameter.VAR_KEYWORD})
        try:
            hints = {**typing.get_type_hints(function), **hints}
        except Exception:  # noqa: BLE001 - a hint that cannot be evaluated: check the names only
            pass
        takes_any = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in own.values())
        if not takes_any:
            break
    for name, value in node.items():
        if str(name).startswith("_"):
            continue
        if name not in parameters and not takes_any:
            known = ", ".join(
                p
                for p, parameter in parameters.items()
                if p != "self" and parameter.kind is not inspect.Parameter.VAR_POSITIONAL
            )
            raise ConfigError(f"{key}.{name} is not a setting of {key} ({node['_target_']}); its settings are: {known}")
        allowed = _simple_types(hints.get(name))
        if (
            allowed
            and value is not None
            and not isinstance(value, allowed)
            or allowed
            and isinstance(value, bool)
            and bool not in allowed
        ):
            raise ConfigError(f"{key}.{name}={value!r} is not of type {' or '.join(t.__name__ for t in allowed)}")


def instantiate(node, key: str | None = None, **kwargs):
    """hydra.utils.instantiate, re-raising a constructor's own error (which names the
    config key and the fix) instead of Hydra's wrapper around it, and a SIGTERM that arrived
    while it ran (sn.signals.sigterm_raises) as the command's own. With `key`, the config node's
    name, its entries are checked against the constructor first (check_arguments)."""
    if key is not None and "_target_" in node:
        check_arguments(node, key)
    try:
        return hydra_instantiate(node, **kwargs)
    except InstantiationException as err:
        cause = err.__cause__
        if isinstance(cause, (ValueError, TypeError, OSError)) or getattr(cause, "from_sigterm", False):
            raise cause from None
        raise


def build_task(cfg: DictConfig) -> Task:
    """The task of cfg.task, given the model, optimiser and schedule groups as plain dicts."""
    plain = lambda node: OmegaConf.to_container(node, resolve=True)  # noqa: E731
    return instantiate(
        cfg.task,
        "task",
        model=plain(cfg.model),
        optimizer=plain(cfg.optimizer),
        schedule=plain(cfg.schedule),
        _recursive_=False,
        _convert_="all",
    )


def build_data(cfg: DictConfig, task: Task) -> MeshDataModule:
    """The data module of cfg.data, computing the mesh fields that the task's backbones read and the
    input features that the task reads."""
    datamodule = instantiate(cfg.data, "data")
    task.check_data(datamodule)
    datamodule.request_fields(task.required_fields)
    datamodule.request_inputs(task.required_inputs)
    return datamodule


# Lightning's seed_everything takes seeds of this range and silently uses 0 for any other.
MAX_SEED = 2**32 - 1


def _whole(value, least: int) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= least


def check_run_keys(cfg: DictConfig) -> None:
    """ConfigError naming the key, for a top-level run key or a schedule setting of the wrong type
    or range (they would fail deep inside Lightning or torch, or be replaced silently)."""
    for key, value, least, what in (
        ("seed", cfg.seed, 0, f"a whole number from 0 to {MAX_SEED}"),
        ("checkpoint_every_n_steps", cfg.checkpoint_every_n_steps, 1, "a positive whole number of steps"),
        (
            "trainer.max_steps",
            cfg.trainer.max_steps,
            1,
            "a positive whole number of steps (the experiment's preset sets it)",
        ),
    ):
        if not _whole(value, least) or key == "seed" and value > MAX_SEED:
            raise ConfigError(f"{key}={value}: give {what}")  # as typed on the command line
    if cfg.threads is not None and not _whole(cfg.threads, 1):
        raise ConfigError(f"threads={cfg.threads}: give a positive number of CPU threads, or null for torch's default")
    if cfg.resume is not None and not isinstance(cfg.resume, str):
        raise ConfigError(f"resume={cfg.resume}: give a run folder or a checkpoint file")
    if "_target_" in (cfg.get("schedule") or {}):
        check_arguments(cfg.schedule, "schedule")
    for key in STATISTICS_KEYS:
        if key in cfg:
            check_protocol(key, cfg[key])
