"""MNIST-format (IDX) image and label files, gzipped or not, read and checked in full."""

from __future__ import annotations

import gzip
import zlib
from pathlib import Path

import numpy as np

from sn.errors import UserError

# Debian's dataset-fashion-mnist: Fashion-MNIST in MNIST's file format and layout.
FASHION_MNIST = "/usr/share/datasets/fashion-mnist"
SPLIT_FILES = {
    "train": ("train-images-idx3-ubyte", "train-labels-idx1-ubyte"),
    "test": ("t10k-images-idx3-ubyte", "t10k-labels-idx1-ubyte"),
}
_UNSIGNED_BYTE = 0x08


class IdxError(UserError, ValueError):
    """An IDX folder or file that cannot be read; the message names it and the fix."""


def read_idx(path: Path, ndim: int) -> np.ndarray:
    """The uint8 array of an IDX file with `ndim` dimensions, (.gz read transparently)."""
    path = Path(path)
    opener = gzip.open if path.suffix == ".gz" else open
    try:
        with opener(path, "rb") as fh:
            data = fh.read()
    except (OSError, EOFError, zlib.error) as err:  # gzip's errors for a corrupt or truncated archive
        raise IdxError(f"IDX file {path} could not be read: {err}") from err
    if len(data) < 4 or data[0] != 0 or data[1] != 0:
        raise IdxError(f"IDX file {path} does not start with an IDX magic number; is it an MNIST-format file?")
    if data[2] != _UNSIGNED_BYTE or data[3] != ndim:
        raise IdxError(
            f"IDX file {path} holds type 0x{data[2]:02x} in {data[3]} dimensions, expected unsigned "
            f"bytes (0x08) in {ndim}"
        )
    header = 4 + 4 * ndim
    if len(data) < header:
        raise IdxError(f"IDX file {path} is truncated inside its header")
    shape = tuple(int(n) for n in np.frombuffer(data, ">u4", ndim, offset=4))
    expected = header + int(np.prod(shape))
    if len(data) != expected:
        raise IdxError(
            f"IDX file {path} has {len(data)} bytes, its header {shape} needs {expected}; "
            "the file is truncated or corrupt"
        )
    return np.frombuffer(data, np.uint8, offset=header).reshape(shape)


def _find(folder: Path, stem: str, key: str) -> Path:
    for name in (stem, stem + ".gz"):
        if (folder / name).is_file():
            return folder / name
    raise IdxError(f"{key}={folder} has no {stem} (or {stem}.gz); point {key} at a folder of MNIST-format files")


def load_idx_split(folder: str | Path, split: str, key: str = "data.images") -> tuple[np.ndarray, np.ndarray]:
    """(images (n, H, W) uint8, labels (n,) int64) of a split ("train" or "test") of an
    MNIST-format folder. `key` is the config key that named the folder, for the messages."""
    folder = Path(folder).expanduser()
    if not folder.is_dir():
        hint = (
            "install Debian's dataset-fashion-mnist (make install does)"
            if str(folder) == FASHION_MNIST
            else "check the path"
        )
        raise IdxError(
            f"{key}={folder} is not a folder; {hint}, or point {key} at a folder holding "
            "train-images-idx3-ubyte[.gz] and the other MNIST-format files"
        )
    images_stem, labels_stem = SPLIT_FILES[split]
    images_path, labels_path = _find(folder, images_stem, key), _find(folder, labels_stem, key)
    images, labels = read_idx(images_path, 3), read_idx(labels_path, 1)
    if len(images) != len(labels):
        raise IdxError(f"{images_path} holds {len(images)} images but {labels_path} {len(labels)} labels")
    return images, labels.astype(np.int64)
