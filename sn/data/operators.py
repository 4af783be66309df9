"""The per-mesh quantities a backbone's operators can ask for, in one registry: each one's name,
which is also its key in MeshBatch.operators, and how it is computed; and stores of them for fixed
meshes, computed once per mesh and read back at every draw.

Two kinds: sparse matrices (packed block-diagonally) and dense arrays with one row per face or per
vertex (packed by concatenation, in the packed faces' or vertices' order). An operator that reads
only these needs no edit here.

Kept free of torch so the spawned processes that compute operators start quickly."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from sn.data.cache import CacheError, content_key, read_store, write_store
from sn.data.generation import GenerationPool
from sn.data.ragged import Ragged
from sn.geometry import corner_geometry, dirac, laplacian

# A quantity of one mesh: a sparse matrix, or a dense (faces or vertices, k) array.
MeshQuantity = sp.spmatrix | np.ndarray


@dataclass(frozen=True)
class OperatorFamily:
    """Quantities computed together: `compute(V, F)` returns one per name, in order."""

    names: tuple[str, ...]
    compute: Callable[[np.ndarray, np.ndarray], tuple[MeshQuantity, ...]]


def _laplacian(V: np.ndarray, F: np.ndarray) -> tuple[sp.spmatrix]:
    return (laplacian(V, F),)


FAMILIES = (
    OperatorFamily(("laplacian",), _laplacian),
    OperatorFamily(("dirac", "dirac_adj"), dirac),
    OperatorFamily(("corner_edges", "face_normals", "face_areas", "vertex_areas", "corner_incidence"), corner_geometry),
)
OPERATOR_NAMES = tuple(name for family in FAMILIES for name in family.names)


def check_operator_names(names: Sequence[str]) -> None:
    """ValueError unless every name is one of OPERATOR_NAMES."""
    unknown = set(names) - set(OPERATOR_NAMES)
    if unknown:
        raise ValueError(f"unknown operators {sorted(unknown)}; known: {OPERATOR_NAMES}")


def mesh_operators(V: np.ndarray, F: np.ndarray, names: Sequence[str]) -> dict[str, MeshQuantity]:
    """The named quantities of one mesh, computed in float64 and stored float32: sparse ones as CSR."""
    check_operator_names(names)
    ops = {}
    for family in FAMILIES:
        if set(family.names) & set(names):
            ops.update(zip(family.names, (m.astype(np.float32) for m in family.compute(V, F))))
    return {name: ops[name] if isinstance(ops[name], np.ndarray) else sp.csr_matrix(ops[name]) for name in names}


# Bump when an operator's definition or the stored layout changes (part of every store's key).
OPERATOR_STORE_VERSION = 1
# Meshes of fewer vertices in all than this are computed in this process: spawning a pool costs
# seconds, about what computing 200,000 vertices' operators costs (docs/results/performance.md).
POOL_FROM_VERTICES = 200_000


def _operators_of(task):
    V, F, names = task
    return mesh_operators(V, F, names)


@dataclass(frozen=True)
class FixedMeshList:
    """Meshes that are the same at every draw: `key` names them (parts for content_key: the
    content key of the store they come from and the settings that make them), `build()` makes
    the `count` meshes [(V, F)], only when their operators are not stored yet."""

    key: tuple
    count: int
    build: Callable[[], list[tuple[np.ndarray, np.ndarray]]]


class FixedMeshes:
    """A dataset whose meshes, or some of them, are the same at every draw: their operators are
    computed once, into the cache, and read back (MeshDataModule.store_fixed_operators)."""

    def fixed_meshes(self) -> dict[str, FixedMeshList]:
        """{kind: its fixed meshes}, in the order the dataset indexes them; none when every draw
        makes a new mesh, or when the dataset was not given the key of its store."""
        return {}

    def use_stored_operators(self, kind: str, operators: "StoredOperators") -> None:
        """Read the operators of the meshes of `kind` from `operators` (in fixed_meshes' order)."""
        raise NotImplementedError


class StoredOperators:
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

    def __getitem__(self, k: int) -> dict[str, MeshQuantity]:
        ops = {}
        for name in self.names:
            if name in self._dense:
                ops[name] = self._dense[name][k]
                continue
            data, indices, indptr, shapes = self._sparse[name]
            ops[name] = sp.csr_matrix((data[k], indices[k], indptr[k]), shape=tuple(int(s) for s in shapes[k]))
        return ops

    @staticmethod
    def arrays(per_mesh: Sequence[dict[str, MeshQuantity]], names: Sequence[str]) -> dict[str, np.ndarray]:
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


def operator_store_path(directory: Path, meshes: FixedMeshList, names: Sequence[str]) -> Path:
    """Where the operators `names` of `meshes` are stored: keyed by the meshes' key, their count,
    the names and OPERATOR_STORE_VERSION."""
    return Path(directory) / f"operators-{content_key(_store_meta(meshes, names), *meshes.key)}"


def _store_meta(meshes: FixedMeshList, names: Sequence[str]) -> dict:
    return {"format_version": OPERATOR_STORE_VERSION, "operators": list(names), "meshes": meshes.count}


def fixed_mesh_operators(
    path: Path, meshes: FixedMeshList, names: Sequence[str], what: str, workers: int | None = None, verify: bool = True
) -> StoredOperators | None:
    """The operators `names` of every mesh of `meshes` from the store at `path`
    (operator_store_path), computed into it first if it is not there. None when no operator is
    asked for."""
    if not names:
        return None
    check_operator_names(names)
    names = tuple(names)
    if not path.exists():
        built = meshes.build()
        if len(built) != meshes.count:
            raise ValueError(f"{what}: built {len(built)} meshes, expected {meshes.count}")
        tasks = [(V, F, names) for V, F in built]
        if sum(len(V) for V, _ in built) < POOL_FROM_VERTICES:
            per_mesh = [_operators_of(task) for task in tasks]
        else:
            with GenerationPool(workers) as pool:
                per_mesh = pool.map(_operators_of, tasks, desc=f"operators of {what}", unit="mesh")
        write_store(
            path, StoredOperators.arrays(per_mesh, names), {**_store_meta(meshes, names), "first_written_for": what}
        )
    stored = StoredOperators(read_store(path, OPERATOR_STORE_VERSION, verify)[0], names)
    if len(stored) != meshes.count:
        raise CacheError(
            f"cache {path} holds the operators of {len(stored)} meshes, its key says {meshes.count}; "
            f"delete {path} to compute them again"
        )
    return stored
