"""A run folder as untrusted input: run folders are shared between people, so nothing read from one
may make sn call code outside the project, and nothing sn writes into one may land outside it.

- `run_config(run)` reads `.hydra/config.yaml`: a damaged file is one clear error, and every
  `_target_` that the reading commands (sn.evaluate, sn.predict, sn.report, sn.stability, sn.probe)
  could build must be one that the project's own conf/ names (`project_targets`), checked as text
  before anything is imported, and again on the resolved config (`resolved_checked`), after
  refusing every resolver that sn's own configs do not use (`project_resolvers`): a resolver such
  as `oc.create` makes a `_target_` that no text check sees.
- `write_file` (and `write_json`) is the one way the commands write a file: atomically (a temporary
  file renamed over the target), through real folders only, refusing a symbolic link at the target
  or on its way, and naming a read-only folder as such. `check_destination` refuses a link on the
  path of a folder that the user names (`--out`, an archive's DEST).
- `claim_folder` makes an output folder by this process alone, under a lock that ends with the
  process, so that a folder whose command was killed is reclaimed by the next one, not refused.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import functools
import importlib.resources
import json
import os
import shutil
import sys
import tempfile
from pathlib import Path

import yaml
from omegaconf import DictConfig, OmegaConf

from sn.data.cache import MANIFEST, umask
from sn.errors import ConfigError
from sn.nn import with_declared_pattern

CONFIG_MODULE = "sn.conf"  # the top-level conf/ folder, installed as this package
RUN_CONFIG = Path(".hydra") / "config.yaml"
# Built by training alone, never by a command that reads a run folder: a user's own callback or
# logger (the README's `+callbacks.<name>={_target_: ...}`) stays theirs to run, and these nodes are
# dropped from a run's config when it is read.
TRAINING_ONLY_NODES = ("callbacks", "logger")
# Hydra's own node of conf/config.yaml: its resolvers name the run folder, and a run's saved config
# never holds it.
HYDRA_NODE = "hydra"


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


def _strings(node, where: str = ""):
    """(config key, value) for every string value at or below `node`."""
    if isinstance(node, dict):
        for key, value in node.items():
            yield from _strings(value, f"{where}.{key}" if where else str(key))
    elif isinstance(node, list):
        for index, value in enumerate(node):
            yield from _strings(value, f"{where}[{index}]")
    elif isinstance(node, str):
        yield where or "<top>", node


def resolvers_in(text: str) -> list[str]:
    """The resolvers that an OmegaConf string calls (`${oc.create:...}` calls oc.create; a plain
    `${model.depth}` calls none), by OmegaConf's own grammar; ValueError for a string it cannot parse."""
    if "${" not in text:
        return []
    from omegaconf import grammar_parser
    from omegaconf.grammar.gen.OmegaConfGrammarParser import OmegaConfGrammarParser

    try:
        tree = grammar_parser.parse(text)
    except Exception as err:  # noqa: BLE001 - the grammar raises its own kinds for a malformed string
        raise ValueError(f"not a valid interpolation ({type(err).__name__})") from None
    found, pending = [], [tree]
    while pending:
        node = pending.pop()
        if isinstance(node, OmegaConfGrammarParser.InterpolationResolverContext):
            found.append(node.resolverName().getText())
        pending += [node.getChild(i) for i in range(node.getChildCount()) if hasattr(node.getChild(i), "getChildCount")]
    return found


def _project_yaml():
    """Every conf/**.yaml of the project, parsed."""
    pending = [importlib.resources.files(CONFIG_MODULE)]
    while pending:
        folder = pending.pop()
        for entry in folder.iterdir():
            if entry.is_dir():
                pending.append(entry)
            elif entry.name.endswith(".yaml"):
                yield yaml.safe_load(entry.read_text())


@functools.cache
def project_targets() -> frozenset[str]:
    """Every `_target_` that the project's own config groups (conf/**.yaml) name: the registered
    tasks, data modules, models, optimisers, schedules, perturbations, trainer and callbacks."""
    return frozenset(str(target) for node in _project_yaml() for _, target in _targets(node))


@functools.cache
def project_resolvers() -> frozenset[str]:
    """Every resolver that the project's own config groups use outside Hydra's node (which never
    reaches a run's saved config): today none, as sn's configs interpolate plain keys only."""
    found = set()
    for node in _project_yaml():
        if isinstance(node, dict):
            node = {key: value for key, value in node.items() if key != HYDRA_NODE}
        for _, text in _strings(node):
            found |= set(resolvers_in(text))
    return frozenset(found)


def check_targets(node: dict, source: Path, resolved: bool = False) -> None:
    """RunFolderError naming the key and the target, for any `_target_` in `node` that is not one of
    the project's own. As text, before anything is imported: importing a module runs it."""
    allowed = project_targets()
    for key, target in _targets(node):
        if not isinstance(target, str) or target not in allowed:
            raise RunFolderError(
                f"{source}: {key}._target_ is {target!r}{' once resolved' if resolved else ''}, which is not one "
                "of sn's own classes, so sn does not build it from a run folder (a shared folder must not make sn "
                "call other code); a task, data module, model, optimiser or schedule is added to sn's conf/ first"
            )


def check_resolvers(node, source: Path) -> None:
    """RunFolderError naming the key, for a value that calls a resolver that sn's own configs do not
    use (project_resolvers): `oc.create` and `oc.decode` build nodes, `_target_`s among them, that
    no check of the text sees, and an unknown resolver is nobody's to run."""
    allowed = project_resolvers()
    for key, text in _strings(node):
        try:
            called = resolvers_in(text)
        except ValueError as err:
            raise RunFolderError(f"{source}: {key} is {err}; restore the file from its owner") from None
        refused = [name for name in called if name not in allowed]
        if refused:
            raise RunFolderError(
                f"{source}: {key} calls the resolver {refused[0]!r}, which sn's own configs never use, so sn "
                "does not resolve it from a run folder (it could build code that the config's text does not "
                "show); a run's config holds values and plain ${key} interpolations only"
            )


def resolved_checked(cfg: DictConfig, source: Path) -> dict:
    """`cfg` resolved to plain containers, every `_target_` of the result checked (check_targets)
    before anything is built from it, and no string of it the text of an interpolation: what the
    commands build is what was checked."""
    try:
        resolved = OmegaConf.to_container(cfg, resolve=True)
    except Exception as err:  # noqa: BLE001 - OmegaConf raises several kinds; each is a damaged file here
        raise RunFolderError(
            f"{source}: not a valid config ({type(err).__name__}: {str(err).splitlines()[0]})"
        ) from None
    for key, value in _strings(resolved):
        # An escaped \${...}, or two strings joined into one, resolves to the text of an
        # interpolation, which becomes one again where Hydra builds the node: sn's configs make none.
        if "${" in value:
            raise RunFolderError(
                f"{source}: {key} is {value!r} once resolved, an interpolation made by resolution "
                "(an escaped or joined ${...}) that building the node would resolve again; sn's own "
                "configs make none: take the run from its author, or remove the key"
            )
    check_targets(resolved, source, resolved=True)
    return resolved


def read_run_config(run: Path, keep_training_nodes: bool = False, users_own=None) -> dict:
    """A run folder's `.hydra/config.yaml` as a plain dict, checked as text: readable YAML of a config
    with a task group, every `_target_` one of sn's own, and no resolver that sn's configs do not use.
    With `keep_training_nodes` the nodes that only training builds stay, checked alike but for their
    entries that `users_own(node name, entry name, value)` says the user gave again themselves."""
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
    if not keep_training_nodes:
        for name in TRAINING_ONLY_NODES:
            node.pop(name, None)
    if isinstance(node.get("model"), dict):
        node["model"] = with_declared_pattern(node["model"])
    check_targets(without_users_own(node, users_own), path)
    check_resolvers(node, path)
    return node


def without_users_own(node: dict, users_own=None) -> dict:
    """`node` (a plain config) without the training-only entries that `users_own` names."""
    if users_own is None:
        return node
    kept = dict(node)
    for name in TRAINING_ONLY_NODES:
        if isinstance(node.get(name), dict):
            kept[name] = {k: v for k, v in node[name].items() if not users_own(name, k, v)}
    return kept


def run_config(run: Path) -> DictConfig:
    """The config of a run folder (`.hydra/config.yaml`), checked (read_run_config, then every
    `_target_` again once resolved), without the nodes that only training builds
    (TRAINING_ONLY_NODES), and with its data.cache_dir kept only where that folder already is a data
    cache of sn (else this machine's default: the cache is keyed by content, so any cache serves,
    and a shared run must not choose where sn writes its stores)."""
    node = read_run_config(run)
    path = Path(run) / RUN_CONFIG
    data = node.get("data")
    if isinstance(data, dict) and data.get("cache_dir") is not None and not is_data_cache(data["cache_dir"]):
        data["cache_dir"] = None
    try:
        cfg = OmegaConf.create(node)
    except Exception as err:  # noqa: BLE001 - OmegaConf raises several kinds; each is a damaged file here
        raise RunFolderError(f"{path}: not a valid config ({type(err).__name__}: {str(err).splitlines()[0]})") from None
    resolved_checked(cfg, path)
    return cfg


def is_data_cache(folder) -> bool:
    """Whether `folder` already holds a store of sn's data cache (`<kind>/<store>/manifest.json`)."""
    try:
        return Path(str(folder)).is_dir() and next(Path(str(folder)).glob(f"*/*/{MANIFEST}"), None) is not None
    except OSError:
        return False


def _read_only(err: OSError) -> bool:
    return err.errno in (errno.EROFS, errno.EACCES, errno.EPERM)


def read_only_error(folder: Path) -> RunFolderError:
    return RunFolderError(
        f"{folder} is read-only (a shared or mounted result?), so sn cannot write there; copy the run "
        "folder somewhere writable, or give an output folder elsewhere where the command has one"
    )


def check_destination(path: Path, flag: str) -> Path:
    """`path`, a folder that the user names for a command's output (`--out`, an archive's DEST),
    refused if it or a folder on its way is a symbolic link: such a link sends the files elsewhere
    than the path says (the folders above a relative path's start, the current folder, are not
    checked). Nothing is made here."""
    path = Path(path)
    here = Path(path.anchor) if path.is_absolute() else Path()
    for part in path.parts[1:] if path.is_absolute() else path.parts:
        here = here / part
        if here.is_symlink():
            raise RunFolderError(
                f"{flag} {path}: {here} is a symbolic link, and sn writes only through real folders (a link "
                f"sends the files elsewhere than the path says); give the folder it points to, {here.resolve()}, "
                "or another path"
            )
    return path


def _real_folders(top: Path, relative: Path) -> Path:
    """`top`/`relative`, refused if any part of it below `top` that exists is a symbolic link or not
    a folder; the parts that do not exist yet are made."""
    here = Path(top)
    if here.exists() and not here.is_dir():
        raise RunFolderError(f"{here} is a file, not a folder; give a folder to write into")
    try:
        here.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        if _read_only(err):
            raise read_only_error(here) from None
        raise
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
        except OSError as err:
            if _read_only(err):
                raise read_only_error(here.parent) from None
            raise
        if here.is_symlink():
            raise RunFolderError(f"{here} became a symbolic link while sn made it; remove the link")
    return here


def write_file(top: Path, relative: Path | str, content: bytes | str) -> Path:
    """`top`/`relative` with `content`, written to a temporary file beside it and renamed over it (no
    reader sees half a file), through real folders below `top` only (_real_folders). A symbolic link
    at the target is refused, never followed nor replaced: whoever planted it meant a write to land
    elsewhere. A read-only folder is named as such (read_only_error)."""
    relative = Path(relative)
    folder = _real_folders(top, relative.parent)
    path = folder / relative.name
    if path.is_symlink():
        raise RunFolderError(
            f"{path} is a symbolic link; sn never writes through one (it would land elsewhere than the "
            "folder it writes into); remove the link and run the command again"
        )
    if path.exists() and not path.is_file():
        raise RunFolderError(f"{path} is not a regular file; move it away, or write elsewhere")
    data = content.encode() if isinstance(content, str) else content
    try:
        descriptor, tmp = tempfile.mkstemp(dir=folder, prefix=f".{path.name}.")
    except OSError as err:
        if _read_only(err):
            raise read_only_error(folder) from None
        raise
    try:
        with os.fdopen(descriptor, "wb") as fh:
            fh.write(data)
        os.chmod(tmp, 0o666 & ~umask())  # as a plain open() would have made it
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def write_json(values: dict, path: Path) -> Path:
    """`path`, strict JSON (a NaN is an error, not a token), by write_file into its folder."""
    path = Path(path)
    return write_file(path.parent, path.name, json.dumps(values, indent=2, allow_nan=False) + "\n")


def png_bytes(image) -> bytes:
    """An image array (H, W, 3 or 4) as PNG bytes, for write_file."""
    import io

    from matplotlib.image import imsave

    buffer = io.BytesIO()
    imsave(buffer, image, format="png")
    return buffer.getvalue()


# Output folders that this process claimed, each with its lock file held open: flock's lock ends
# with the process, however it ends, so a killed command's folder is free for the next to reclaim.
_HELD: dict[Path, int] = {}
LOCK = ".lock"  # in each claimed folder: made with it, so that the folder and its lock are one


def _locked(path: Path) -> int | None:
    """A held flock on the file `path` (made if absent), or None while another process holds it."""
    try:
        descriptor = os.open(path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o666 & ~umask())
    except OSError as err:
        if err.errno == errno.ELOOP:
            raise RunFolderError(f"{path} is a symbolic link; sn follows none; remove it") from None
        if _read_only(err):
            raise read_only_error(path.parent) from None
        raise
    try:
        fcntl.flock(descriptor, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(descriptor)
        return None
    return descriptor


def _new_locked_folder(parent: Path, name: str) -> tuple[Path, int]:
    """A fresh folder in `parent` under a temporary name, holding its LOCK, locked."""
    try:
        made = Path(tempfile.mkdtemp(dir=parent, prefix=f".{name}.claim-"))
    except OSError as err:
        if _read_only(err):
            raise read_only_error(parent) from None
        raise
    return made, _locked(made / LOCK)


def release(folder: Path, finished: bool = False) -> None:
    """Let go of a folder that claim_folder made (its lock); the folder stays, and once `finished`
    without its lock file (a command that opened it meanwhile is refused, or takes a lock of its own
    and finds the folder finished)."""
    descriptor = _HELD.pop(Path(folder), None)
    if descriptor is not None:
        if finished:
            (Path(folder) / LOCK).unlink(missing_ok=True)
        os.close(descriptor)


def claim_folder(
    top: Path, relative: Path, force: bool, what: str, elsewhere: str = "", complete: str | None = None
) -> Path:
    """`top`/`relative`, made now and held by this process alone (its LOCK, until release() or the
    process ends), through real folders only. The folder is made under a temporary name with its
    lock and renamed into place, so that no other command ever sees it without its lock. Of two
    commands writing the same folder at once, the second is refused. An earlier folder is refused
    unless `force`, which replaces it (links inside it removed, never followed); with `complete`,
    the file that a finished folder holds (an evaluation's results.json), an earlier folder without
    it, whose command was interrupted, is reclaimed instead, said in one line on stderr."""
    relative = Path(relative)
    parent = _real_folders(top, relative.parent)
    folder = parent / relative.name
    made, descriptor = _new_locked_folder(parent, relative.name)
    try:
        if folder.is_symlink():
            raise RunFolderError(f"{folder} is a symbolic link; sn writes only into real folders; remove the link")
        if folder.exists() and not folder.is_dir():
            raise RunFolderError(f"{folder} is a file, not a folder; move it away")
        if folder.exists():
            _replace_earlier(folder, force, what, elsewhere, complete)
        try:
            os.rename(made, folder)  # fails where another command put its folder there meanwhile
        except OSError:
            raise RunFolderError(
                f"{folder} was made by another command at the same moment; wait for it to finish"
            ) from None
    except BaseException:
        os.close(descriptor)
        shutil.rmtree(made, ignore_errors=True)
        raise
    _HELD[folder] = descriptor
    return folder


def _replace_earlier(folder: Path, force: bool, what: str, elsewhere: str, complete: str | None) -> None:
    """Move an earlier `folder` out of the way (and remove it) where claim_folder may replace it;
    else RunFolderError saying why not."""
    had_lock = (folder / LOCK).exists()
    earlier = _locked(folder / LOCK)
    if earlier is None:
        raise RunFolderError(
            f"{folder} already holds {what} that another command is making now; wait for that one to "
            "finish (if it was killed, the next command reclaims its folder)"
        )
    try:
        interrupted = complete is not None and not (folder / complete).is_file()
        if not (force or interrupted):
            if not had_lock:  # a finished folder stays as it was
                (folder / LOCK).unlink(missing_ok=True)
            raise RunFolderError(f"{folder} already holds {what}; pass --force to overwrite it{elsewhere}")
        # Renamed while its lock is held, so that no other command takes it meanwhile.
        gone = Path(tempfile.mkdtemp(dir=folder.parent, prefix=f".{folder.name}.removed-"))
        try:
            os.rename(folder, gone / folder.name)
        except FileNotFoundError:
            gone.rmdir()
            raise RunFolderError(f"{folder} was replaced by another command at the same moment; wait for it") from None
    finally:
        os.close(earlier)
    shutil.rmtree(gone)
    if interrupted and not force:
        print(
            f"reclaimed {folder}: it held no {complete}, so the command that made it was interrupted",
            file=sys.stderr,
        )


@contextlib.contextmanager
def claimed(top: Path, relative: Path, force: bool, what: str, elsewhere: str = "", complete: str | None = None):
    """claim_folder as a context: the folder is removed again if the work inside fails, so that a
    failed command leaves no half-written folder, and released at the end either way."""
    folder = claim_folder(top, relative, force, what, elsewhere, complete)
    try:
        yield folder
    except BaseException:
        shutil.rmtree(folder, ignore_errors=True)
        release(folder)
        raise
    release(folder, finished=True)


def links_in(run: Path) -> list[Path]:
    """The symbolic links at or below a run folder, in path order (none are followed)."""
    found = []
    for folder, folders, files in os.walk(run, followlinks=False):
        found += [Path(folder) / name for name in folders + files if (Path(folder) / name).is_symlink()]
    return sorted(found)
