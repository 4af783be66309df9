"""The learned operator's fields (sn.nn.operators.learned): each face corner's geometry, from which
it computes its coefficients, and the incidence that scatters corners onto vertices."""

import numpy as np
import scipy.sparse as sp

from sn.geometry.differential import checked_geometry, index_dtype
from sn.geometry.fields import FieldFamily, register_fields
from sn.geometry.mesh import cross_rows


def corner_geometry(
    V: np.ndarray, F: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, sp.csr_matrix]:
    """What the learned operator reads, per face corner and per vertex (float64):

    corner_edges      (m, 9): for corner j of each face, its ccw opposite edge (from j+1 to j+2),
                      3 components per corner, so that D_fj = −corner_edges_fj / (2 face_areas_f);
    face_normals      (m, 3): unit normals, oriented by the faces' ccw order;
    face_areas        (m, 1);
    vertex_areas      (n, 1): barycentric masses, the M_V of D_adj = M_V⁻¹ Dᵀ M_F;
    corner_incidence  (n, 3m) CSR: 1 where vertex i is corner j of face f (column 3f + j), so
                      that it sums per-corner rows onto vertices, and its transpose gathers.
    """
    edges, areas, masses = checked_geometry(V, F)
    normals = cross_rows(edges[:, 0], edges[:, 1]) / (2 * areas)[:, None]
    corners = 3 * len(F)
    indices = index_dtype(corners)
    incidence = sp.csr_matrix(
        (np.ones(corners), (F.ravel().astype(indices), np.arange(corners, dtype=indices))),
        shape=(len(V), corners),
    )
    return edges.reshape(len(F), 9), normals, areas[:, None], masses[:, None], incidence


register_fields(
    FieldFamily(("corner_edges", "face_normals", "face_areas", "vertex_areas", "corner_incidence"), corner_geometry)
)
