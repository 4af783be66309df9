"""Content-keyed, atomically written, validated on-disk array stores.

A store is a directory of .npy files plus manifest.json, which records the format
version, the config that produced it, and each array's shape, dtype and checksum (CRC-32).
It is written into a temporary sibling directory and renamed into place, so a
crashed or concurrent writer never leaves a half-written store under the key.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
import zlib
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


def umask() -> int:
    """This process's file-creation mask (read by setting and restoring it)."""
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
    return file_checksums(path, ("sha256",))["sha256"]


def file_checksums(path: Path, kinds: tuple[str, ...] = ("crc32",)) -> dict[str, str]:
    """{kind: hex digest} of the file for each of `kinds` (crc32, sha256), in one pass over it."""
    sha = hashlib.sha256() if "sha256" in kinds else None
    crc = 0
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 22), b""):
            if "crc32" in kinds:
                crc = zlib.crc32(chunk, crc)
            if sha is not None:
                sha.update(chunk)
    digests = {"crc32": f"{crc:08x}"} if "crc32" in kinds else {}
    return {**digests, "sha256": sha.hexdigest()} if sha is not None else digests


# Stores record CRC-32s: they catch corruption (every burst of up to 32 bits, other damage but for
# a 2⁻³² chance) at about the speed of reading the file, where sha256 took 4 times as long on a CPU
# without SHA instructions (docs/results/performance.md). Stores written before record sha256: that is
# verified instead, and their manifest then gains the CRC-32s, so the next read is fast.
CHECKSUM = "crc32"


def write_store(path: Path, arrays: dict[str, np.ndarray], meta: dict) -> None:
    """Write arrays + manifest to `path` atomically. If another process already
    published `path`, keep theirs (same key means same content)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=path.parent))
    # mkdtemp makes the folder private (0700); a published store follows the umask, so that a
    # cache shared between users can be read.
    os.chmod(tmp, 0o777 & ~umask())
    try:
        entries = {}
        for name, array in arrays.items():
            file = tmp / f"{name}.npy"
            np.save(file, np.ascontiguousarray(array))
            entries[name] = {"shape": list(array.shape), "dtype": array.dtype.str, **file_checksums(file)}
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
    arrays, upgraded = {}, False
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
        if verify_hashes:
            kind = CHECKSUM if CHECKSUM in entry else "sha256"
            found = file_checksums(file, tuple(dict.fromkeys((kind, CHECKSUM))))
            if found[kind] != entry[kind]:
                raise CacheError(f"cache {path}: array {name} does not match its checksum (corrupted); {fix}")
            if kind != CHECKSUM:
                entry[CHECKSUM], upgraded = found[CHECKSUM], True
        arrays[name] = array
    if upgraded:
        _rewrite_manifest(path, meta)
    return arrays, meta


def _rewrite_manifest(path: Path, meta: dict) -> None:
    """Replace the store's manifest atomically; a cache the user cannot write keeps the old one."""
    tmp = None
    try:
        descriptor, tmp = tempfile.mkstemp(dir=path, prefix=f".{MANIFEST}.")
        with os.fdopen(descriptor, "w") as fh:
            json.dump(meta, fh, indent=1, sort_keys=True, default=str)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o666 & ~umask())
        os.replace(tmp, path / MANIFEST)
    except OSError:
        if tmp is not None:
            Path(tmp).unlink(missing_ok=True)


def store_key(meta: dict) -> str:
    """A content key of a store from its manifest alone: its settings and each array's shape, dtype
    and checksum (the sha256 where one is recorded, so that a store's key survives its upgrade)."""
    arrays = {
        name: {k: entry[k] for k in ("shape", "dtype")} | {"sum": entry.get("sha256", entry.get(CHECKSUM))}
        for name, entry in meta["arrays"].items()
    }
    return content_key({k: v for k, v in meta.items() if k != "arrays"}, arrays)


def cached_store(
    path: Path, format_version: int, build: Callable[[], dict[str, np.ndarray]], meta: dict, verify_hashes: bool = True
) -> dict[str, np.ndarray]:
    """The arrays stored at `path`, first built with `build()` and published with `meta` (which
    gets the format version) if no store is there yet."""
    path = Path(path)
    if not path.exists():
        write_store(path, build(), {**meta, "format_version": format_version})
    return read_store(path, format_version, verify_hashes)[0]
