"""The Laplace network's operator (Eq. 1)."""

from sn.nn.operators.base import Operator
from sn.nn.sparse import sparse_matmul


class Laplace(Operator):
    """x -> [x, Δx], with Δ = M⁻¹L the cotangent Laplacian (sn.geometry.laplacian); Δ reaches the
    one-ring, and a block applies it twice."""

    name, rings, fields = "laplace", 2, ("laplacian",)

    def mix(self, x, meshes):
        return [x, sparse_matmul(meshes.field("laplacian"), x)]
