"""A run folder as untrusted input: run folders are shared between people, so nothing read from one
may make sn call code outside the project, and nothing sn writes into one may land outside it.

- `run_config(run)` reads `.hydra/config.yaml`: a damaged file is one clear error, and every
  `_target_` that the reading commands (sn.evaluate, sn.predict, sn.report, sn.stability) could build
  must be one that the project's own conf/ names (`project_targets`), checked as text before
  anything is imported.
- `claim_folder` and `write_json` write into a run folder only through real folders inside it
  (no symbolic link followed), a new folder made exclusively, and a file by a rename.
"""

from __future__ import annotations

import contextlib
import functools
import importlib.resources
import json
import os
import shutil
import tempfile
from pathlib import Path

import yaml
from omegaconf import DictConfig, OmegaConf

from sn.data.cache import MANIFEST, umask
from sn.errors import ConfigError

CONFIG_MODULE = "sn.conf"  # the top-level conf/ folder, installed as this package
RUN_CONFIG = Path(".hydra") / "config.yaml"
# Built by training alone, never by a command that reads a run folder: a user's own callback or
# logger (the README's `+callbacks.<name>={_target_: ...}`) stays theirs to run, and these nodes are
# dropped from a run's config when it is read.
TRAINING_ONLY_NODES = ("callbacks", "logger")


class RunFolderError(ConfigError):
    """A run folder whose files sn refuses to read or to write through."""


def _targets(node, where: str = ""):
    """(config key, `_target_` value) for every `_target_` at or below `node`."""
    if isinstance(node, dict):
        for key, value in node.items():
            here = f"{where}.{key}" if where else str(key)
            if key == "_target_":
                yield where or "<top>", value
            else:
                yield from _targets(value, here)
    elif isinstance(node, list):
        for index, value in enumerate(node):
            yield from _targets(value, f"{where}[{index}]")


@functools.cache
def project_targets() -> frozenset[str]:
    """Every `_target_` that the project's own config groups (conf/**.yaml) name: the registered
    tasks, data modules, models, optimisers, schedules, perturbations, trainer and callbacks."""
    found = set()
    pending = [importlib.resources.files(CONFIG_MODULE)]
    while pending:
        folder = pending.pop()
        for entry in folder.iterdir():
            if entry.is_dir():
                pending.append(entry)
            elif entry.name.endswith(".yaml"):
                found |= {str(target) for _, target in _targets(yaml.safe_load(entry.read_text()))}
    return frozenset(found)


def check_targets(node: dict, source: Path) -> None:
    """RunFolderError naming the key and the target, for any `_target_` in `node` that is not one of
    the project's own. As text, before anything is imported: importing a module runs it."""
    allowed = project_targets()
    for key, target in _targets(node):
        if not isinstance(target, str) or target not in allowed:
            raise RunFolderError(
                f"{source}: {key}._target_ is {target!r}, which is not one of sn's own classes, so sn does "
                "not build it from a run folder (a shared folder must not make sn call other code); "
                "a task, data module, model, optimiser or schedule is added to sn's conf/ first"
            )


def run_config(run: Path) -> DictConfig:
    """The config of a run folder (`.hydra/config.yaml`), checked (check_targets), without the nodes
    that only training builds (TRAINING_ONLY_NODES), and with its data.cache_dir kept only where that
    folder already is a data cache of sn (else this machine's default: the cache is keyed by content,
    so any cache serves, and a shared run must not choose where sn writes its stores)."""
    path = Path(run) / RUN_CONFIG
    if not path.is_file():
        raise RunFolderError(f"{run} is not a run folder: it has no {RUN_CONFIG}")
    problem = None
    try:
        node = yaml.safe_load(path.read_text())
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as err:
        problem = f"cannot be read as YAML ({type(err).__name__}: {str(err).splitlines()[0]})"
        node = None
    if problem is None and not isinstance(node, dict):
        problem = "is empty" if node is None else f"holds a {type(node).__name__}, not a config"
    if problem is None and not isinstance(node.get("task"), dict):
        problem = "has no task group"
    if problem is not None:
        raise RunFolderError(
            f"{path} {problem}; a run folder's config is the one Hydra wrote when the run started "
            "(train the run again, or restore the file from its owner)"
        )
    for name in TRAINING_ONLY_NODES:
        node.pop(name, None)
    check_targets(node, path)
    data = node.get("data")
    if isinstance(data, dict) and data.get("cache_dir") is not None and not is_data_cache(data["cache_dir"]):
        data["cache_dir"] = None
    try:
        cfg = OmegaConf.create(node)
        OmegaConf.to_container(cfg, resolve=True)  # a broken interpolation, now rather than later
    except Exception as err:  # noqa: BLE001 - OmegaConf raises several kinds; each is a damaged file here
        raise RunFolderError(f"{path}: not a valid config ({type(err).__name__}: {str(err).splitlines()[0]})") from None
    return cfg


def is_data_cache(folder) -> bool:
    """Whether `folder` already holds a store of sn's data cache (`<kind>/<store>/manifest.json`)."""
    try:
        return Path(str(folder)).is_dir() and next(Path(str(folder)).glob(f"*/*/{MANIFEST}"), None) is not None
    except OSError:
        return False


def _real_folders(top: Path, relative: Path) -> Path:
    """`top`/`relative`, refused if any part of it below `top` that exists is a symbolic link or not
    a folder; the parts that do not exist yet are made."""
    here = Path(top)
    if here.exists() and not here.is_dir():
        raise RunFolderError(f"{here} is a file, not a folder; give a folder to write into")
    here.mkdir(parents=True, exist_ok=True)
    for part in Path(relative).parts:
        if part in (".", "..") or os.sep in part:
            raise RunFolderError(f"{top / relative}: leaves {top}")
        here = here / part
        if here.is_symlink():
            raise RunFolderError(
                f"{here} is a symbolic link; sn writes into a run folder only through real folders inside "
                "it (a shared run folder must not redirect writes elsewhere); remove the link"
            )
        if here.exists() and not here.is_dir():
            raise RunFolderError(f"{here} is a file, not a folder; move it away, or write elsewhere")
        try:
            here.mkdir(exist_ok=True)
        except FileExistsError:  # a file made meanwhile
            raise RunFolderError(f"{here} is a file, not a folder; move it away, or write elsewhere") from None
        if here.is_symlink():
            raise RunFolderError(f"{here} became a symbolic link while sn made it; remove the link")
    return here


def claim_folder(top: Path, relative: Path, force: bool, what: str, elsewhere: str = "") -> Path:
    """`top`/`relative`, made now and by this process alone (so that of two commands writing the same
    folder at once, one is refused), through real folders only. An earlier folder is refused unless
    `force`, which removes it (links inside it removed, never followed) and makes it anew."""
    relative = Path(relative)
    folder = _real_folders(top, relative.parent) / relative.name
    if folder.is_symlink():
        raise RunFolderError(f"{folder} is a symbolic link; sn writes only into real folders; remove the link")
    if folder.exists():
        if not force:
            raise RunFolderError(
                f"{folder} already holds {what}; pass --force to overwrite it{elsewhere} (or, if another "
                "command is writing it now, wait for that one)"
            )
        if not folder.is_dir():
            raise RunFolderError(f"{folder} is a file, not a folder; move it away")
        shutil.rmtree(folder)
    try:
        folder.mkdir()
    except FileExistsError:
        raise RunFolderError(
            f"{folder} was made by another command at the same moment; wait for it to finish, or pass --force"
        ) from None
    return folder


@contextlib.contextmanager
def claimed(top: Path, relative: Path, force: bool, what: str, elsewhere: str = ""):
    """claim_folder as a context: the folder is removed again if the work inside fails, so that a
    failed command leaves no half-written folder that the next one would have to --force."""
    folder = claim_folder(top, relative, force, what, elsewhere)
    try:
        yield folder
    except BaseException:
        shutil.rmtree(folder, ignore_errors=True)
        raise


def write_json(values: dict, path: Path) -> Path:
    """`path`, strict JSON (a NaN is an error, not a token), written to a temporary file beside it and
    renamed over it: a link at `path` is replaced, never followed, and no reader sees half a file."""
    text = json.dumps(values, indent=2, allow_nan=False) + "\n"
    descriptor, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(descriptor, "w") as fh:
            fh.write(text)
        os.chmod(tmp, 0o666 & ~umask())  # as a plain open() would have made it
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def links_in(run: Path) -> list[Path]:
    """The symbolic links at or below a run folder, in path order (none are followed)."""
    found = []
    for folder, folders, files in os.walk(run, followlinks=False):
        found += [Path(folder) / name for name in folders + files if (Path(folder) / name).is_symlink()]
    return sorted(found)
