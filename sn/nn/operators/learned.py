"""A learned operator, as the paper's conclusion (Sec. 7) proposes: Dirac's wiring, with each face
corner's coefficient computed from that corner's geometry by a small network of the block's own
(the message-passing form of Gilmer et al. 2017, one message per face corner)."""

import torch
from torch import nn

from sn.batch import SparseMatrix, quiet_sparse_csr_warnings
from sn.nn.fused import elu
from sn.nn.operators.base import QuaternionOperator
from sn.nn.sparse import sparse_matmul

# Left multiplication by a quaternion q = (a, b, c, d) as a 4x4 block: entry (r, s) is
# SIGN[r, s] * q[COMPONENT[r, s]] (as sn.geometry.differential lays out D); as a linear map of q,
# the 16 entries are q @ LEFT_MULTIPLICATION (a 4 x 16 matrix of signed ones), a small GEMM whose
# backward is one too (indexing q would scatter its gradient).
COMPONENT = torch.tensor([[0, 1, 2, 3], [1, 0, 3, 2], [2, 3, 0, 1], [3, 2, 1, 0]])
SIGN = torch.tensor([[1, -1, -1, -1], [1, 1, -1, 1], [1, 1, 1, -1], [1, -1, 1, 1]], dtype=torch.float32)
LEFT_MULTIPLICATION = torch.zeros(4, 16).index_put_((COMPONENT.flatten(), torch.arange(16)), SIGN.flatten())


def left_multiplication(q: torch.Tensor) -> torch.Tensor:
    """(..., 4) quaternions -> (..., 4, 4) real matrices of q ⊗ ·."""
    return (q @ LEFT_MULTIPLICATION.to(q.device, q.dtype)).unflatten(-1, (4, 4))


class CornerCoefficients(nn.Module):
    """One quaternion per face corner from the corner's geometry: Linear -> ELU -> Linear."""

    def __init__(self, features: int, hidden: int):
        super().__init__()
        self.hidden = nn.Linear(features, hidden)
        self.out = nn.Linear(hidden, 4)

    def forward(self, geometry: torch.Tensor) -> torch.Tensor:
        return self.out(elu(self.hidden(geometry)))


class Learned(QuaternionOperator):
    """vertex -> face -> vertex, as Dirac's block (first half writes faces, second half vertices),
    with learned quaternion coefficients q_fj and p_fj for corner j of face f:

        faces:    y_f = A_f^(-1/2) Σ_j q_fj ⊗ x_{v(f,j)}
        vertices: x_v = Σ_{(f,j): v(f,j) = v} (A_f^(1/2) / m_v) p_fj ⊗ y_f

    where A_f is the face's area and m_v the vertex's barycentric mass. The coefficients come from
    CornerCoefficients fed with the corner's three edges scaled to the face (ê = e / A_f^(1/2); its
    opposite edge first, then the next two ccw) and the face's unit normal, in world coordinates.

    What it can represent: q = −ê_j / 2 and p = ê_j / 2 (pure imaginary) give exactly D and its
    adjoint D_adj = M_V⁻¹ Dᵀ M_F (sn.geometry.dirac), so a block of it can be a Dirac block; the two
    stages compose to D_adj D, whose real part is the cotangent Laplacian Δ (tests/test_learned.py).
    The mass weights are our choice: they make the second stage the first's adjoint in the meshes'
    inner products whenever p is q's conjugate, as D_adj is D's; the network learns the rest.

    Invariances: translation (it reads edges, not positions), and scale as a first-order operator
    (ê and the normal are scale-free, so the output scales as A^(-1/2), as D's does). Not rotation:
    the edges and normals are in world coordinates, as D's entries are; a rotation-invariant variant
    would read lengths and angles only, and could then not represent D."""

    name, rings, carries_faces = "learned", 1, True
    fields = ("corner_edges", "face_normals", "face_areas", "vertex_areas", "corner_incidence")
    # Hidden units of each corner network: few, as D's coefficient is a linear map of one edge.
    hidden = 16

    def __init__(self, width: int):
        super().__init__(width)
        self.to_faces = CornerCoefficients(12, self.hidden)
        self.to_vertices = CornerCoefficients(12, self.hidden)

    def first(self, a, faces, meshes):
        return [self.vertices_to_faces(a, meshes), faces.activated]

    def second(self, b, a, meshes):
        return [self.faces_to_vertices(b, meshes), a]

    @staticmethod
    def corner_geometry(meshes, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor, SparseMatrix]:
        """Per corner its 12 input features (m, 3, 12) and per face A_f^(1/2) (m, 1, 1), in `dtype`
        (the stream's), and the incidence weighted by 1 / m_v (vertices x corners, float32, as the
        sparse products take it): computed once per batch (MeshBatch.derived)."""

        def compute():
            root_area = meshes.field("face_areas").sqrt()
            edges = meshes.field("corner_edges").view(-1, 3, 3) / root_area[:, :, None]
            following = torch.stack([edges, edges.roll(-1, dims=1), edges.roll(-2, dims=1)], dim=2).flatten(2)
            normals = meshes.field("face_normals")[:, None, :].expand(-1, 3, -1)
            features = torch.cat([following, normals], dim=2)
            incidence, inverse_mass = meshes.field("corner_incidence"), meshes.field("vertex_areas")[:, 0] ** -1
            by_vertex, by_corner = incidence.matrix, incidence.transpose
            rows = inverse_mass.repeat_interleave(by_vertex.crow_indices().diff(), output_size=by_corner.shape[0])
            with quiet_sparse_csr_warnings():  # the incidence's own layout, with other values
                weighted = SparseMatrix(
                    torch.sparse_csr_tensor(
                        by_vertex.crow_indices(), by_vertex.col_indices(), rows, by_vertex.shape, check_invariants=False
                    ),
                    torch.sparse_csr_tensor(
                        by_corner.crow_indices(),
                        by_corner.col_indices(),
                        inverse_mass[by_corner.col_indices().long()],
                        by_corner.shape,
                        check_invariants=False,
                    ),
                )
            return features.to(dtype), root_area[:, :, None].to(dtype), weighted

        return meshes.derived(("learned", dtype), compute)

    def vertices_to_faces(self, x: torch.Tensor, meshes) -> torch.Tensor:
        features, root_area, _ = self.corner_geometry(meshes, x.dtype)
        incidence = meshes.field("corner_incidence")
        # Each corner's vertex features (3m, C), gathered by the incidence's transpose.
        corners = sparse_matmul(SparseMatrix(incidence.transpose, incidence.matrix), x)
        q = left_multiplication(self.to_faces(features) / root_area)  # (m, 3, 4, 4), A_f^(-1/2) folded in
        y = torch.einsum("mjab,mjbk->mak", q, corners.view(-1, 3, 4, x.shape[1] // 4))
        return y.reshape(-1, x.shape[1])

    def faces_to_vertices(self, y: torch.Tensor, meshes) -> torch.Tensor:
        features, root_area, weighted_incidence = self.corner_geometry(meshes, y.dtype)
        p = left_multiplication(self.to_vertices(features) * root_area)  # (m, 3, 4, 4), A_f^(1/2) folded in
        messages = torch.einsum("mjab,mbk->mjak", p, y.view(-1, 4, y.shape[1] // 4))
        return sparse_matmul(weighted_incidence, messages.reshape(-1, y.shape[1]))
