"""Cotangent Laplacian and quaternionic Dirac operator of a triangle mesh (Sec. 3, Appendix A).

Quaternions q = a + bi + cj + dk are stored as the 4 reals (a, b, c, d); a quaternion matrix
is stored as a real matrix whose 4x4 blocks are the left-multiplication matrices of its
entries, so that `D @ x.reshape(-1)` applies D to a signal x of shape (|V|, 4).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from sn.geometry.mesh import check_face_areas, check_vertices_referenced, cross_rows, face_areas

# Left multiplication by q = (a, b, c, d) as a real 4x4 block: entry (r, c) is
# _BLOCK_SIGN[r, c] * q[_BLOCK_COMPONENT[r, c]] (Appendix A).
_BLOCK_COMPONENT = np.array([[0, 1, 2, 3], [1, 0, 3, 2], [2, 3, 0, 1], [3, 2, 1, 0]])
_BLOCK_SIGN = np.array([[1, -1, -1, -1], [1, 1, -1, 1], [1, 1, 1, -1], [1, -1, 1, 1]], dtype=np.float64)

# D's entries are imaginary, so the block diagonals (the real part a) are zero and are not stored.
# Each face then owns 4 rows of 3 corners x 3 off-diagonal entries; these are its 36 entries in
# CSR order (block row, corner, entry): the block column, the corner, and the source component.
_D_BLOCK_ROW = np.repeat(np.arange(4), 9)
_D_CORNER = np.tile(np.repeat(np.arange(3), 3), 4)
_OFF_DIAGONAL_COLUMNS = np.array([[c for c in range(4) if c != r] for r in range(4)])
_D_BLOCK_COLUMN = _OFF_DIAGONAL_COLUMNS[_D_BLOCK_ROW, np.tile(np.arange(3), 12)]
_D_SIGN = _BLOCK_SIGN[_D_BLOCK_ROW, _D_BLOCK_COLUMN]
# Index into the face's 3 corners x 3 imaginary components (b, c, d) of its quaternions.
_D_SOURCE = 3 * _D_CORNER + _BLOCK_COMPONENT[_D_BLOCK_ROW, _D_BLOCK_COLUMN] - 1


def _opposite_edges(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """(m, 3, 3): for corner j of each face, the counter-clockwise edge opposite j (from j+1 to j+2)."""
    V = np.asarray(V, dtype=np.float64)  # float64 even for float32 input
    # One contiguous (m, 3) gather per corner: np.take is several times faster than V[F].
    p0, p1, p2 = (np.take(V, F[:, j], axis=0) for j in range(3))
    return np.stack([p2 - p1, p0 - p2, p1 - p0], axis=1)


def _areas_from_edges(edges: np.ndarray) -> np.ndarray:
    normal = cross_rows(edges[:, 0], edges[:, 1])  # two consecutive edges span twice the face area
    return 0.5 * np.sqrt(np.einsum("ij,ij->i", normal, normal))


def _barycentric_masses(F: np.ndarray, areas: np.ndarray, n_vertices: int) -> np.ndarray:
    return np.bincount(F.ravel(), weights=np.repeat(areas / 3.0, 3), minlength=n_vertices)


def index_dtype(count: int) -> type:
    # scipy copies int64 indices down to int32 whenever they fit; building them as int32 saves that pass.
    return np.int32 if count < np.iinfo(np.int32).max else np.int64


def vertex_areas(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Barycentric vertex mass: one third of the total area of the incident triangles, (n,) float64."""
    return _barycentric_masses(F, face_areas(V, F), len(V))


def checked_geometry(V: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Opposite edges (m, 3, 3: _opposite_edges), face areas (m,) and vertex masses (n,), float64;
    MeshError where Δ or D would be inf/NaN."""
    edges = _opposite_edges(V, F)
    areas = _areas_from_edges(edges)
    check_face_areas(V, areas)
    masses = _barycentric_masses(F, areas, len(V))
    check_vertices_referenced(masses)  # the areas are positive, so zero mass means no face
    return edges, areas, masses


def laplacian(V: np.ndarray, F: np.ndarray) -> sp.csr_matrix:
    """Cotangent Laplace-Beltrami operator Δ = M⁻¹(U − W), (n, n) CSR float64.

    W_ij = ½(cot α_ij + cot β_ij), U = diag(W·1), M = diag(vertex_areas); Δ is positive
    semi-definite in the M inner product and equals −M⁻¹ igl.cotmatrix(V, F).
    """
    edges, areas, masses = checked_geometry(V, F)
    # Edge (v_j, v_{j+1}) lies opposite corner j+2, whose angle is spanned by −e_j and e_{j+1}
    # (e_j: the ccw edge opposite v_j), so its weight is ½cot = −(e_j·e_{j+1}) / (4 area).
    half_cot = np.einsum("mjk,mjk->mj", edges, edges[:, [1, 2, 0]])
    half_cot *= (-0.25 / areas)[:, None]
    half_cot = half_cot.ravel()
    F = F.astype(index_dtype(6 * len(F) + len(V)))
    tails, heads = F.ravel(), F[:, [1, 2, 0]].ravel()
    degrees = np.bincount(tails, half_cot, len(V)) + np.bincount(heads, half_cot, len(V))  # U = diag(W·1)
    diagonal = np.arange(len(V), dtype=F.dtype)
    rows = np.concatenate([tails, heads, diagonal])
    cols = np.concatenate([heads, tails, diagonal])
    vals = np.concatenate([-half_cot, -half_cot, degrees])
    # Dividing each triplet by its row's mass applies M⁻¹; csr_matrix sums the two faces of each edge.
    return sp.csr_matrix((vals / masses[rows], (rows, cols)), shape=(len(V), len(V)))


def dirac(V: np.ndarray, F: np.ndarray) -> tuple[sp.csr_matrix, sp.csr_matrix]:
    """Quaternionic Dirac operator D (4|F|, 4|V|) and its adjoint D_adj = M_V⁻¹ Dᵀ M_F (4|V|, 4|F|).

    D_fj = −e_j / (2|A_f|), with e_j the counter-clockwise edge of face f opposite vertex j,
    written as real 4x4 left-multiplication blocks; Re(D_adj D) is the cotangent Laplacian.
    """
    # Listing each face's corners in increasing vertex order gives sorted column indices (canonical
    # CSR); where that reordering is an odd permutation it reverses the face, so its edges flip sign.
    lowest = np.minimum(np.minimum(F[:, 0], F[:, 1]), F[:, 2])
    highest = np.maximum(np.maximum(F[:, 0], F[:, 1]), F[:, 2])
    reversed_faces = (F[:, 0] > F[:, 1]) ^ (F[:, 0] > F[:, 2]) ^ (F[:, 1] > F[:, 2])
    F = np.stack([lowest, F.sum(axis=1) - lowest - highest, highest], axis=1)
    edges, areas, masses = checked_geometry(V, F)
    imaginary_parts = (edges * (np.where(reversed_faces, 0.5, -0.5) / areas)[:, None, None]).reshape(len(F), 9)
    values = np.take(imaginary_parts, _D_SOURCE, axis=1)  # (m, 36), already in CSR order
    values *= _D_SIGN
    indices = index_dtype(max(values.size, 4 * len(V)))
    # (block row, corner, entry) = 4·vertex of the corner + the entry's block column; repeat and
    # tile lay the corners out in that order faster than a fancy take or a 4-D broadcast.
    columns = np.tile(np.repeat(4 * F.astype(indices), 3, axis=1), 4)
    columns += _D_BLOCK_COLUMN.astype(indices)
    row_starts = np.arange(0, values.size + 1, 9, dtype=indices)
    shape = (4 * len(F), 4 * len(V))
    D = sp.csr_matrix((values.ravel(), columns.ravel(), row_starts), shape=shape)
    D.has_sorted_indices = True
    # The same layout read column-wise is Dᵀ; scaling by A_f / m_j applies M_F on the right, M_V⁻¹ on the left.
    # Entries are ordered (block row, corner, entry): broadcast each corner's A_f / m_j over them.
    adjoint_values = (values.reshape(-1, 4, 3, 3) * (areas[:, None] / masses[F])[:, None, :, None]).reshape(-1, 36)
    D_adj = sp.csc_matrix((adjoint_values.ravel(), columns.ravel(), row_starts), shape=shape[::-1]).tocsr()
    return D, D_adj
