"""The MLP's operator: each vertex on its own."""

from sn.nn.operators.base import Operator


class Identity(Operator):
    """x -> x, no concatenation: each half is a per-vertex layer."""

    name, widen = "identity", 1

    def mix(self, x, meshes):
        return [x]
