"""Packed mesh batches: meshes concatenated along the vertex/face axis, sparse mesh fields
block-diagonal, no padding. Torch, and scipy for the matrices it converts; `sn.nn` and `sn.data` both
build on it."""

from __future__ import annotations

import warnings
from collections.abc import Callable, Iterator
from contextlib import contextmanager
import dataclasses
from dataclasses import dataclass, replace

import numpy as np
import scipy.sparse as sp
import torch


@contextmanager
def quiet_sparse_csr_warnings() -> Iterator[None]:
    """Silence torch's beta and invariant-check warnings about the CSR tensors that packing
    builds (once per process, so once in every DataLoader worker): the matrices are valid
    CSR by construction."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta")
        warnings.filterwarnings("ignore", message="Sparse invariant checks are implicitly disabled")
        yield


def quiet_sparse_csr_transport_warnings() -> None:
    """The same two warnings where torch raises them in this process when it rebuilds the CSR
    tensors that DataLoader workers send (torch.multiprocessing.reductions), outside any code of
    ours that a context could wrap: filtered by message and that module only (warnings drops a
    duplicate filter, so calling this again adds none)."""
    for message in ("Sparse CSR tensor support is in beta", "Sparse invariant checks are implicitly disabled"):
        warnings.filterwarnings("ignore", message=message, module=r"torch\.multiprocessing\.reductions")


@dataclass
class SparseMatrix:
    """A sparse CSR matrix kept with its transpose, so both the forward product and
    the backward product (gradient w.r.t. the dense input) are plain CSR matmuls."""

    matrix: torch.Tensor
    transpose: torch.Tensor

    @classmethod
    def of(cls, matrix: sp.spmatrix) -> "SparseMatrix":
        """A scipy matrix and its transpose as float32 torch CSR tensors."""
        matrix = sp.csr_matrix(matrix)
        return cls(csr_tensor(matrix), csr_tensor(matrix.T.tocsr()))

    @property
    def shape(self) -> torch.Size:
        return self.matrix.shape

    def to(self, *args, **kwargs) -> "SparseMatrix":
        with quiet_sparse_csr_warnings():
            return SparseMatrix(self.matrix.to(*args, **kwargs), self.transpose.to(*args, **kwargs))

    def pin_memory(self) -> "SparseMatrix":
        # torch has no pin_memory for sparse CSR: pin its three component arrays.
        return SparseMatrix(_pin_csr(self.matrix), _pin_csr(self.transpose))

    def dense(self) -> torch.Tensor:
        return self.matrix.to_dense()


def csr_tensor(matrix: sp.spmatrix) -> torch.Tensor:
    matrix = sp.csr_matrix(matrix)
    matrix.sort_indices()
    # 32-bit indices where they fit: with 64-bit ones, torch's CPU product (MKL's, 32-bit) copies
    # the indices and values on every call (docs/results/performance.md, design measurements).
    index = np.int32 if matrix.nnz < 2**31 and max(matrix.shape) < 2**31 else np.int64
    # scipy already guarantees a valid CSR layout, so torch's checks are skipped.
    with quiet_sparse_csr_warnings():
        return torch.sparse_csr_tensor(
            torch.from_numpy(matrix.indptr.astype(index)),
            torch.from_numpy(matrix.indices.astype(index)),
            torch.from_numpy(matrix.data.astype(np.float32)),
            size=matrix.shape,
            check_invariants=False,
        )


def _pin_csr(m: torch.Tensor) -> torch.Tensor:
    with quiet_sparse_csr_warnings():
        return torch.sparse_csr_tensor(
            m.crow_indices().pin_memory(), m.col_indices().pin_memory(), m.values().pin_memory(), m.shape
        )


class TensorFields:
    """Mixin for batch dataclasses: `to`/`pin_memory` over every tensor-like field
    (Lightning moves any object with a `to` method), nested batches included."""

    def to(self, *args, **kwargs):
        return replace(
            self, **{f.name: _move(getattr(self, f.name), "to", *args, **kwargs) for f in dataclasses.fields(self)}
        )

    def pin_memory(self):
        return replace(self, **{f.name: _move(getattr(self, f.name), "pin_memory") for f in dataclasses.fields(self)})


def _move(value, method, *args, **kwargs):
    if isinstance(value, (torch.Tensor, SparseMatrix, TensorFields)):
        return getattr(value, method)(*args, **kwargs)
    if isinstance(value, dict):
        return {key: _move(item, method, *args, **kwargs) for key, item in value.items()}
    return value


@dataclass(frozen=True)
class Segments:
    """The meshes' row counts in one stream of a packed batch (vertices or faces): mesh k owns the
    k-th contiguous range of `counts` rows. `count_tensor` holds them on the rows' device."""

    counts: tuple[int, ...]
    count_tensor: torch.Tensor

    def mean(self, x: torch.Tensor) -> torch.Tensor:
        """Per-mesh mean of the rows, (num_meshes, C), at least in float32 (see MeshBatch.vertex_mean)."""
        dtype = torch.promote_types(x.dtype, torch.float32)
        return torch.stack([part.mean(0, dtype=dtype) for part in torch.split(x, self.counts)])

    def broadcast(self, per_mesh: torch.Tensor) -> torch.Tensor:
        """Repeat per-mesh rows (num_meshes, C) onto their rows (sum of counts, C)."""
        return torch.repeat_interleave(per_mesh, self.count_tensor, dim=0, output_size=sum(self.counts))


STREAMS = ("vertices", "faces")


@dataclass
class MeshBatch(TensorFields):
    """Several meshes packed into one graph.

    Mesh k owns a contiguous range of vertices and of faces; the counts are kept
    as Python tuples so pooling needs no device sync, and once more as a tensor that moves with
    the batch (`vertex_count_tensor`), so that broadcasting needs no host-to-device copy, which
    on CUDA waits for the stream, in every block; `faces` index the packed vertices.
    `fields` holds, by name, the mesh fields (sn.geometry.fields) that the model's operators read
    (their `fields`), and only those: sparse ones block-diagonal, dense per-face or per-vertex
    ones with the packed faces' or vertices' rows.
    """

    vertex_counts: tuple[int, ...]
    face_counts: tuple[int, ...]
    faces: torch.Tensor
    vertex_count_tensor: torch.Tensor  # vertex_counts, int64, on the batch's device
    fields: dict[str, SparseMatrix | torch.Tensor] = dataclasses.field(default_factory=dict)

    def field(self, name: str) -> SparseMatrix | torch.Tensor:
        """The packed mesh field `name`, or a KeyError that says which ones the batch carries."""
        if name not in self.fields:
            raise KeyError(
                f"this batch carries no {name!r} field, only {sorted(self.fields)}: the data module "
                "computes what the task's backbones name in their operators' `fields`"
            )
        return self.fields[name]

    def derived(self, key, compute: Callable[[], object]):
        """compute(), once per batch under `key`: what an operator derives from the batch's fields
        alike in every block (scaled geometry, in the stream's dtype), computed at its first block
        and read by the others. A moved batch (`to`) is a new batch, which computes it anew."""
        cache = self.__dict__.setdefault("_derived", {})
        if key not in cache:
            cache[key] = compute()
        return cache[key]

    @property
    def num_meshes(self) -> int:
        return len(self.vertex_counts)

    @property
    def num_vertices(self) -> int:
        return sum(self.vertex_counts)

    @property
    def num_faces(self) -> int:
        return sum(self.face_counts)

    def segments(self, stream: str) -> Segments:
        """Which rows of `stream` ("vertices" or "faces") are whose: the face counts' tensor is made
        once per batch (MeshBatch.derived), so that a per-mesh norm in every block copies it once."""
        if stream == "vertices":
            return Segments(self.vertex_counts, self.vertex_count_tensor)
        if stream != "faces":
            raise ValueError(f"a mesh batch's streams are {STREAMS}, not {stream!r}")
        counts = self.derived("face_count_tensor", lambda: torch.tensor(self.face_counts, device=self.faces.device))
        return Segments(self.face_counts, counts)

    # Per-mesh reductions split the contiguous ranges: faster than index_add_, whose backward
    # contends on few rows (docs/results/performance.md, design measurements).
    def vertex_mean(self, x: torch.Tensor) -> torch.Tensor:
        """Per-mesh mean of vertex features, (num_meshes, C), over real vertices only; at least in
        float32 (bfloat16 features under mixed precision are summed in float32 and stay so: BatchNorm
        of the pooled rows would magnify the rounding of their small differences between meshes)."""
        return self.segments("vertices").mean(x)

    def vertex_sum(self, x: torch.Tensor) -> torch.Tensor:
        """Per-mesh sum of vertex features, (num_meshes, C)."""
        return torch.stack([part.sum(0) for part in torch.split(x, self.vertex_counts)])

    def mesh_parts(self) -> list[tuple[slice, torch.Tensor]]:
        """Per mesh: its rows of the packed vertices, and its faces indexed within those rows."""
        parts, vertex, face = [], 0, 0
        for n, m in zip(self.vertex_counts, self.face_counts):
            parts.append((slice(vertex, vertex + n), self.faces[face : face + m] - vertex))
            vertex, face = vertex + n, face + m
        return parts

    def broadcast(self, per_mesh: torch.Tensor) -> torch.Tensor:
        """Repeat per-mesh rows (num_meshes, C) onto their vertices (num_vertices, C)."""
        return self.segments("vertices").broadcast(per_mesh)
