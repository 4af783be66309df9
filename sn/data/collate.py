"""Packing per-mesh numpy/scipy data into a MeshBatch (runs in DataLoader workers)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import scipy.sparse as sp
import torch

from sn.batch import MeshBatch, SparseOperator, quiet_sparse_csr_warnings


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


def block_diagonal(blocks: Sequence[sp.spmatrix]) -> sp.csr_matrix:
    """The block-diagonal CSR matrix of `blocks`, their CSR arrays laid back to back with their
    offsets (scipy's block_diag goes through COO, several times slower: docs/results/performance.md)."""
    blocks = [b if sp.isspmatrix_csr(b) else sp.csr_matrix(b) for b in blocks]
    rows = np.cumsum([0] + [b.shape[0] for b in blocks])
    columns = np.cumsum([0] + [b.shape[1] for b in blocks])
    entries = np.cumsum([0] + [b.nnz for b in blocks])
    index = np.int32 if entries[-1] < 2**31 and max(rows[-1], columns[-1]) < 2**31 else np.int64
    indptr = np.concatenate([np.zeros(1, index)] + [b.indptr[1:].astype(index) + e for b, e in zip(blocks, entries)])
    indices = np.concatenate([b.indices.astype(index) + c for b, c in zip(blocks, columns)])
    data = np.concatenate([b.data for b in blocks])
    packed = sp.csr_matrix((data, indices, indptr), shape=(int(rows[-1]), int(columns[-1])))
    packed.has_sorted_indices = all(b.has_sorted_indices for b in blocks)
    return packed


def block_operator(blocks: Sequence[sp.spmatrix]) -> SparseOperator:
    packed = block_diagonal(blocks)
    return SparseOperator(csr_tensor(packed), csr_tensor(packed.T.tocsr()))


def _packed(parts: Sequence[sp.spmatrix | np.ndarray]) -> SparseOperator | torch.Tensor:
    if isinstance(parts[0], np.ndarray):
        return torch.from_numpy(np.concatenate(parts).astype(np.float32, copy=False))
    return block_operator(parts)


def pack_meshes(
    faces: Sequence[np.ndarray],
    vertex_counts: Sequence[int],
    operators: Sequence[dict[str, sp.spmatrix | np.ndarray]] = (),
) -> MeshBatch:
    """Concatenate meshes: faces are offset into the packed vertex range, every sparse operator
    becomes block-diagonal in the meshes' order, and every dense per-face or per-vertex array is
    concatenated in that order (the packed faces' or vertices' rows)."""
    vertex_counts = np.asarray(vertex_counts, dtype=np.int64)
    face_counts = np.array([len(f) for f in faces], dtype=np.int64)
    offsets = np.concatenate([[0], np.cumsum(vertex_counts)[:-1]])
    packed_faces = np.concatenate([f + o for f, o in zip(faces, offsets)])
    names = operators[0].keys() if len(operators) else ()
    ops = {name: _packed([per_mesh[name] for per_mesh in operators]) for name in names}
    return MeshBatch(
        vertex_counts=tuple(int(n) for n in vertex_counts),
        face_counts=tuple(int(n) for n in face_counts),
        faces=torch.from_numpy(packed_faces.astype(np.int64)),
        vertex_count_tensor=torch.from_numpy(vertex_counts),
        operators=ops,
    )
