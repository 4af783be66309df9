"""Packing per-mesh numpy/scipy data into a MeshBatch (runs in DataLoader workers)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import scipy.sparse as sp
import torch

from sn.batch import MeshBatch, SparseMatrix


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


def block_matrix(blocks: Sequence[sp.spmatrix]) -> SparseMatrix:
    return SparseMatrix.of(block_diagonal(blocks))


def _packed(parts: Sequence[sp.spmatrix | np.ndarray]) -> SparseMatrix | torch.Tensor:
    if isinstance(parts[0], np.ndarray):
        return torch.from_numpy(np.concatenate(parts).astype(np.float32, copy=False))
    return block_matrix(parts)


def pack_meshes(
    faces: Sequence[np.ndarray],
    vertex_counts: Sequence[int],
    fields: Sequence[dict[str, sp.spmatrix | np.ndarray]] = (),
) -> MeshBatch:
    """Concatenate meshes: faces are offset into the packed vertex range, every sparse field
    becomes block-diagonal in the meshes' order, and every dense per-face or per-vertex array is
    concatenated in that order (the packed faces' or vertices' rows)."""
    vertex_counts = np.asarray(vertex_counts, dtype=np.int64)
    face_counts = np.array([len(f) for f in faces], dtype=np.int64)
    offsets = np.concatenate([[0], np.cumsum(vertex_counts)[:-1]])
    packed_faces = np.concatenate([f + o for f, o in zip(faces, offsets)])
    names = fields[0].keys() if len(fields) else ()
    ops = {name: _packed([per_mesh[name] for per_mesh in fields]) for name in names}
    return MeshBatch(
        vertex_counts=tuple(int(n) for n in vertex_counts),
        face_counts=tuple(int(n) for n in face_counts),
        faces=torch.from_numpy(packed_faces.astype(np.int64)),
        vertex_count_tensor=torch.from_numpy(vertex_counts),
        fields=ops,
    )
