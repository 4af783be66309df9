"""Mesh fields: the per-mesh quantities that operators read from a batch (`Operator.fields`), by
name. A field is a sparse matrix, packed block-diagonally, or a dense array with one row per face
or per vertex, packed by concatenation. "Operator" means the Modules of sn.nn.operators only.

Fields computed together form a family, `FieldFamily(names, compute)`. A file of this package
that calls `register_fields` adds its family: importing the package imports every file (as
sn.nn.operators does for operators), so an operator's new fields are one file here and no edit
elsewhere. Torch-free, so that the processes that compute fields start quickly."""

from __future__ import annotations

import importlib
import pkgutil
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

# A field of one mesh: a sparse matrix, or a dense (faces or vertices, k) array.
MeshField = sp.spmatrix | np.ndarray


@dataclass(frozen=True)
class FieldFamily:
    """Fields computed together: `compute(V, F)` returns one per name, in order (a single field
    alone for a family of one), in float64; they are stored in float32."""

    names: tuple[str, ...]
    compute: Callable[[np.ndarray, np.ndarray], tuple[MeshField, ...] | MeshField]

    def of(self, V: np.ndarray, F: np.ndarray) -> dict[str, MeshField]:
        values = self.compute(V, F)
        values = values if isinstance(values, tuple) else (values,)
        if len(values) != len(self.names):
            raise ValueError(f"the family of {self.names} computed {len(values)} fields")
        return dict(zip(self.names, values))


# Field name -> the family that computes it.
FIELD_FAMILIES: dict[str, FieldFamily] = {}


def register_fields(family: FieldFamily) -> FieldFamily:
    """Add `family` under each of its names; a TypeError when another family has one of them."""
    for name in family.names:
        if FIELD_FAMILIES.get(name, family) != family:
            raise TypeError(f"two field families define {name!r}: {FIELD_FAMILIES[name]} and {family}")
    FIELD_FAMILIES.update(dict.fromkeys(family.names, family))
    return family


def check_field_names(names: Sequence[str]) -> None:
    """ValueError unless every name is a registered field."""
    unknown = set(names) - set(FIELD_FAMILIES)
    if unknown:
        raise ValueError(f"unknown mesh fields {sorted(unknown)}; sn.geometry.fields has {sorted(FIELD_FAMILIES)}")


def mesh_fields(V: np.ndarray, F: np.ndarray, names: Sequence[str]) -> dict[str, MeshField]:
    """The named fields of one mesh, computed in float64 (each family once) and stored float32:
    sparse ones as CSR."""
    check_field_names(names)
    computed = {}
    for family in dict.fromkeys(FIELD_FAMILIES[name] for name in names):
        computed.update(family.of(V, F))
    return {
        name: value.astype(np.float32) if isinstance(value, np.ndarray) else sp.csr_matrix(value, dtype=np.float32)
        for name, value in ((name, computed[name]) for name in names)
    }


def field_families() -> tuple[FieldFamily, ...]:
    """Every registered family once, in registration order."""
    return tuple(dict.fromkeys(FIELD_FAMILIES.values()))


for _module in pkgutil.iter_modules(__path__):
    importlib.import_module(f"{__name__}.{_module.name}")

__all__ = [
    "FIELD_FAMILIES",
    "FieldFamily",
    "MeshField",
    "check_field_names",
    "field_families",
    "mesh_fields",
    "register_fields",
]
