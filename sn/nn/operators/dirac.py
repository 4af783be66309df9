"""The Dirac network's operator (Eqs. 3-4)."""

from sn.nn.operators.base import QuaternionOperator
from sn.nn.sparse import quaternion_matmul


class Dirac(QuaternionOperator):
    """The first half writes faces, y' = C·D x + E·y (Eq. 3); the second writes vertices,
    x' = A·D* y' + B·x (Eq. 4), with D the quaternion Dirac operator (sn.geometry.dirac) and D*
    its adjoint. One block is vertex -> face -> vertex: one ring."""

    name, rings, fields, carries_faces = "dirac", 1, ("dirac", "dirac_adj"), True

    def first(self, a, faces, meshes):
        return [quaternion_matmul(meshes.field("dirac"), a), faces.activated]

    def second(self, b, a, meshes):
        return [quaternion_matmul(meshes.field("dirac_adj"), b), a]
