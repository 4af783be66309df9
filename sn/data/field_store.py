"""Stores of the mesh fields (sn.geometry.fields) of fixed meshes: computed once per mesh, into the
cache, and read back at every draw. Kept free of torch so the spawned processes that compute
fields start quickly."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from sn.data.cache import CacheError, content_key, read_store, write_store
from sn.data.generation import GenerationPool
from sn.data.ragged import Ragged
from sn.geometry.fields import MeshField, check_field_names, mesh_fields

# Bump when a field's definition or the stored layout changes (part of every store's key).
FIELD_STORE_VERSION = 1
# Meshes of fewer vertices in all than this are computed in this process: spawning a pool costs
# seconds, about what computing 200,000 vertices' fields costs (docs/results/performance.md).
POOL_FROM_VERTICES = 200_000


def _fields_of(task):
    V, F, names = task
    return mesh_fields(V, F, names)


@dataclass(frozen=True)
class FixedMeshList:
    """Meshes that are the same at every draw: `key` names them (parts for content_key: the
    content key of the store they come from and the settings that make them), `build()` makes
    the `count` meshes [(V, F)], only when their fields are not stored yet."""

    key: tuple
    count: int
    build: Callable[[], list[tuple[np.ndarray, np.ndarray]]]


class FixedMeshes:
    """A dataset whose meshes, or some of them, are the same at every draw: their fields are
    computed once, into the cache, and read back (MeshDataModule.store_fixed_fields)."""

    def fixed_meshes(self) -> dict[str, FixedMeshList]:
        """{kind: its fixed meshes}, in the order the dataset indexes them; none when every draw
        makes a new mesh, or when the dataset was not given the key of its store."""
        return {}

    def use_stored_fields(self, kind: str, fields: "StoredFields") -> None:
        """Read the fields of the meshes of `kind` from `fields` (in fixed_meshes' order)."""
        raise NotImplementedError


class StoredFields:
    """The quantities of a list of fixed meshes as a store keeps them: per sparse one, the CSR arrays
    of every mesh back to back; per dense one, every mesh's rows back to back. Item k is mesh k's
    {name: csr_matrix or array}."""

    def __init__(self, arrays: dict[str, np.ndarray], names: Sequence[str]):
        self.names = tuple(names)
        self._sparse = {
            name: (
                Ragged.of(arrays, f"{name}_data", f"{name}_entry_offsets"),
                Ragged.of(arrays, f"{name}_indices", f"{name}_entry_offsets"),
                Ragged.of(arrays, f"{name}_indptr", f"{name}_row_offsets"),
                arrays[f"{name}_shape"],
            )
            for name in self.names
            if f"{name}_shape" in arrays
        }
        self._dense = {
            name: Ragged.of(arrays, f"{name}_rows", f"{name}_row_offsets")
            for name in self.names
            if name not in self._sparse
        }

    def __len__(self) -> int:
        first = self.names[0]
        return len(self._sparse[first][3]) if first in self._sparse else len(self._dense[first])

    def __getitem__(self, k: int) -> dict[str, MeshField]:
        ops = {}
        for name in self.names:
            if name in self._dense:
                ops[name] = self._dense[name][k]
                continue
            data, indices, indptr, shapes = self._sparse[name]
            ops[name] = sp.csr_matrix((data[k], indices[k], indptr[k]), shape=tuple(int(s) for s in shapes[k]))
        return ops

    @staticmethod
    def arrays(per_mesh: Sequence[dict[str, MeshField]], names: Sequence[str]) -> dict[str, np.ndarray]:
        arrays = {}
        for name in names:
            if isinstance(per_mesh[0][name], np.ndarray):
                rows = Ragged.pack([ops[name] for ops in per_mesh], np.float32)
                arrays.update(rows.store_arrays(f"{name}_rows", f"{name}_row_offsets"))
                continue
            matrices = [ops[name] for ops in per_mesh]
            arrays.update(
                Ragged.pack([m.data for m in matrices], np.float32).store_arrays(
                    f"{name}_data", f"{name}_entry_offsets"
                )
            )
            arrays[f"{name}_indices"] = Ragged.pack([m.indices for m in matrices], np.int32).values
            arrays.update(
                Ragged.pack([m.indptr for m in matrices], np.int64).store_arrays(
                    f"{name}_indptr", f"{name}_row_offsets"
                )
            )
            arrays[f"{name}_shape"] = np.array([m.shape for m in matrices], dtype=np.int64).reshape(-1, 2)
        return arrays


def field_store_path(cache_dir: Path, meshes: FixedMeshList, names: Sequence[str]) -> Path:
    """Where the fields `names` of `meshes` are stored under `cache_dir`: keyed by the meshes' key,
    their count, the names and FIELD_STORE_VERSION. The folder and the key's parts still say
    "operators", the data layer's word for fields when stores were first written: renaming them
    would orphan every store already computed (tests/test_field_store.py pins one path)."""
    meta = {"format_version": FIELD_STORE_VERSION, "operators": list(names), "meshes": meshes.count}
    return Path(cache_dir) / "operators" / f"operators-{content_key(meta, *meshes.key)}"


def fixed_mesh_fields(
    path: Path, meshes: FixedMeshList, names: Sequence[str], what: str, workers: int | None = None, verify: bool = True
) -> StoredFields | None:
    """The fields `names` of every mesh of `meshes` from the store at `path`
    (field_store_path), computed into it first if it is not there. None when no field is
    asked for."""
    if not names:
        return None
    check_field_names(names)
    names = tuple(names)
    if not path.exists():
        built = meshes.build()
        if len(built) != meshes.count:
            raise ValueError(f"{what}: built {len(built)} meshes, expected {meshes.count}")
        tasks = [(V, F, names) for V, F in built]
        if sum(len(V) for V, _ in built) < POOL_FROM_VERTICES:
            per_mesh = [_fields_of(task) for task in tasks]
        else:
            with GenerationPool(workers) as pool:
                per_mesh = pool.map(_fields_of, tasks, desc=f"fields of {what}", unit="mesh")
        meta = {"format_version": FIELD_STORE_VERSION, "fields": list(names), "meshes": meshes.count}
        write_store(path, StoredFields.arrays(per_mesh, names), {**meta, "first_written_for": what})
    stored = StoredFields(read_store(path, FIELD_STORE_VERSION, verify)[0], names)
    if len(stored) != meshes.count:
        raise CacheError(
            f"cache {path} holds the fields of {len(stored)} meshes, its key says {meshes.count}; "
            f"delete {path} to compute them again"
        )
    return stored
