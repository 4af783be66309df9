"""The PointCloud network's operator: average pooling over the mesh (set2set's context)."""

from sn.nn.operators.base import Operator, PerMesh


class Average(Operator):
    """x -> [x, mean over the mesh of x], the mean kept per mesh (PerMesh) and broadcast only
    after its projection."""

    name, pools_globally = "average", True

    def mix(self, x, meshes):
        return [x, PerMesh(meshes.vertex_mean(x), meshes)]
