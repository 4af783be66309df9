"""Content-keyed, atomically written, validated on-disk array stores.

A store is a directory of .npy files plus manifest.json, which records the format
version, the config that produced it, and each array's shape, dtype and sha256.
It is written into a temporary sibling directory and renamed into place, so a
crashed or concurrent writer never leaves a half-written store under the key.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np

from sn.errors import UserError

MANIFEST = "manifest.json"


class CacheError(UserError, RuntimeError):
    """A cache entry that exists but cannot be trusted."""


def user_cache_dir() -> Path:
    """The per-user cache folder of the data: $XDG_CACHE_HOME/sn, else ~/.cache/sn (as torch and
    pip place theirs), so that runs from any folder share it."""
    root = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(root).expanduser() / "sn"


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def content_key(*parts) -> str:
    """Stable hex key of JSON-serialisable parts and numpy arrays (their bytes,
    shape and dtype), e.g. (format_version, config, source arrays)."""
    digest = hashlib.sha256()
    for part in parts:
        if isinstance(part, np.ndarray):
            digest.update(f"{part.dtype.str}{part.shape}".encode())
            digest.update(np.ascontiguousarray(part).tobytes())
        else:
            digest.update(json.dumps(part, sort_keys=True, default=str).encode())
    return digest.hexdigest()[:24]


def file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 22), b""):
            digest.update(chunk)
    return digest.hexdigest()


def write_store(path: Path, arrays: dict[str, np.ndarray], meta: dict) -> None:
    """Write arrays + manifest to `path` atomically. If another process already
    published `path`, keep theirs (same key means same content)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=path.parent))
    # mkdtemp makes the folder private (0700); a published store follows the umask, so that a
    # cache shared between users can be read.
    os.chmod(tmp, 0o777 & ~_umask())
    try:
        entries = {}
        for name, array in arrays.items():
            file = tmp / f"{name}.npy"
            np.save(file, np.ascontiguousarray(array))
            entries[name] = {"shape": list(array.shape), "dtype": array.dtype.str, "sha256": file_sha256(file)}
        with open(tmp / MANIFEST, "w") as fh:
            json.dump({**meta, "arrays": entries}, fh, indent=1, sort_keys=True, default=str)
            fh.flush()
            os.fsync(fh.fileno())
        try:
            os.rename(tmp, path)
        except OSError:
            if not (path / MANIFEST).is_file():
                raise
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def read_store(path: Path, format_version: int, verify_hashes: bool = True) -> tuple[dict[str, np.ndarray], dict]:
    """Memory-map a store written by write_store after checking its manifest, shapes,
    dtypes and (optionally) checksums. Raises CacheError naming the fix."""
    path = Path(path)
    fix = f"delete {path} to regenerate it"
    try:
        with open(path / MANIFEST) as fh:
            meta = json.load(fh)
    except (OSError, json.JSONDecodeError) as err:
        raise CacheError(f"cache {path} has no readable {MANIFEST} ({err}); {fix}") from err
    if meta.get("format_version") != format_version:
        raise CacheError(
            f"cache {path} has format version {meta.get('format_version')}, this code writes {format_version}; {fix}"
        )
    arrays = {}
    for name, entry in meta["arrays"].items():
        file = path / f"{name}.npy"
        try:
            array = np.load(file, mmap_mode="r")
        except (OSError, ValueError) as err:
            raise CacheError(f"cache {path}: array {name} is unreadable ({err}); {fix}") from err
        if list(array.shape) != entry["shape"] or array.dtype.str != entry["dtype"]:
            raise CacheError(
                f"cache {path}: array {name} is {array.dtype.str}{list(array.shape)}, manifest says "
                f"{entry['dtype']}{entry['shape']}; {fix}"
            )
        if verify_hashes and file_sha256(file) != entry["sha256"]:
            raise CacheError(f"cache {path}: array {name} does not match its checksum (corrupted); {fix}")
        arrays[name] = array
    return arrays, meta


def cached_store(
    path: Path, format_version: int, build: Callable[[], dict[str, np.ndarray]], meta: dict, verify_hashes: bool = True
) -> dict[str, np.ndarray]:
    """The arrays stored at `path`, first built with `build()` and published with `meta` (which
    gets the format version) if no store is there yet."""
    path = Path(path)
    if not path.exists():
        write_store(path, build(), {**meta, "format_version": format_version})
    return read_store(path, format_version, verify_hashes)[0]
