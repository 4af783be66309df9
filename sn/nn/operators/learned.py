"""A learned operator, as the paper's conclusion (Sec. 7) proposes: Dirac's wiring, with each face
corner's coefficient computed from that corner's geometry by a small network of the block's own
(the message-passing form of Gilmer et al. 2017, one message per face corner)."""

import torch
from torch import nn

from sn.errors import ConfigError
from sn.nn.fused import elu
from sn.nn.operators.base import Operator
from sn.nn.sparse import CornerBlockLayout, corner_block_product

# Left multiplication by a quaternion q = (a, b, c, d) as a 4x4 block: entry (r, s) is
# SIGN[r, s] * q[COMPONENT[r, s]] (as sn.geometry.operators lays out D); as a linear map of q,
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


class Learned(Operator):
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

    @classmethod
    def check_width(cls, width: int) -> None:
        if width % 4:
            raise ConfigError(
                f"model.width={width}: the learned operator acts on quaternion features, "
                "so the width must be a multiple of 4"
            )

    def first(self, a, faces, meshes):
        return [self.vertices_to_faces(a, meshes), faces.activated]

    def second(self, b, a, meshes):
        return [self.faces_to_vertices(b, meshes), a]

    @staticmethod
    def corner_geometry(meshes, dtype: torch.dtype):
        """Per corner its 12 input features (m, 3, 12); per face A_f^(1/2) (m, 1, 1); per corner
        the second stage's weight A_f^(1/2) / m_v (m, 3, 1, 1), all in `dtype` (the stream's); and
        the two stages' block-CSR layout (CornerBlockLayout): computed once per batch
        (MeshBatch.derived)."""
        layout = meshes.derived("corner blocks", lambda: CornerBlockLayout.of(meshes.operator("corner_incidence")))

        def compute():
            root_area = meshes.operator("face_areas").sqrt()
            edges = meshes.operator("corner_edges").view(-1, 3, 3) / root_area[:, :, None]
            following = torch.stack([edges, edges.roll(-1, dims=1), edges.roll(-2, dims=1)], dim=2).flatten(2)
            normals = meshes.operator("face_normals")[:, None, :].expand(-1, 3, -1)
            features = torch.cat([following, normals], dim=2)
            inverse_mass = meshes.operator("vertex_areas")[layout.corner_vertex, 0].view(-1, 3) ** -1
            to_vertices = (root_area * inverse_mass)[:, :, None, None]
            return features.to(dtype), root_area[:, :, None].to(dtype), to_vertices.to(dtype)

        features, root_area, to_vertices = meshes.derived(("learned", dtype), compute)
        return features, root_area, to_vertices, layout

    def vertices_to_faces(self, x: torch.Tensor, meshes) -> torch.Tensor:
        features, root_area, _, layout = self.corner_geometry(meshes, x.dtype)
        q = left_multiplication(self.to_faces(features) / root_area)  # (m, 3, 4, 4), A_f^(-1/2) folded in
        return corner_block_product(x, q.view(-1, 4, 4), layout, to_faces=True)

    def faces_to_vertices(self, y: torch.Tensor, meshes) -> torch.Tensor:
        features, _, to_vertices, layout = self.corner_geometry(meshes, y.dtype)
        p = left_multiplication(self.to_vertices(features)) * to_vertices  # A_f^(1/2) / m_v folded in
        return corner_block_product(y, p.view(-1, 4, 4), layout, to_faces=False)
