"""Variable-length arrays stored back to back, with offsets: how every store here keeps its meshes,
sequences and mesh fields without padding."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np


def part_offsets(lengths: Sequence[int]) -> np.ndarray:
    """(count + 1,) int64 starts of parts of these lengths laid back to back, and the end."""
    return np.concatenate([[0], np.cumsum(np.asarray(lengths, dtype=np.int64))]).astype(np.int64)


@dataclass(frozen=True)
class Ragged:
    """Row k is values[offsets[k]:offsets[k + 1]] (along the first axis). `values` may be a
    memory-mapped store array; several Ragged may share one offsets array (a shape's vertices and
    its vertices' locations)."""

    values: np.ndarray
    offsets: np.ndarray

    @classmethod
    def pack(cls, parts: Sequence[np.ndarray], dtype=None) -> "Ragged":
        """The parts laid back to back (cast to `dtype` if given)."""
        values = np.concatenate(parts) if len(parts) else np.zeros((0,), dtype=dtype or np.float64)
        return cls(values if dtype is None else values.astype(dtype, copy=False), part_offsets([len(p) for p in parts]))

    @classmethod
    def of(cls, arrays: Mapping[str, np.ndarray], values: str, offsets: str) -> "Ragged":
        """The ragged array that a store keeps as `arrays[values]` cut at `arrays[offsets]`."""
        return cls(arrays[values], arrays[offsets])

    def __len__(self) -> int:
        return len(self.offsets) - 1

    def __getitem__(self, k: int) -> np.ndarray:
        if not -len(self) <= k < len(self):
            raise IndexError(f"row {k} of a ragged array of {len(self)} rows")
        k = k % len(self)
        return np.asarray(self.values[self.offsets[k] : self.offsets[k + 1]])

    def lengths(self) -> np.ndarray:
        return np.diff(self.offsets)

    def store_arrays(self, values: str, offsets: str) -> dict[str, np.ndarray]:
        """The two arrays a store writes, under these names."""
        return {values: self.values, offsets: self.offsets}
