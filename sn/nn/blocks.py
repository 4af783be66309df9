"""One ResNet-v2 block family (Fig. 5 of the paper), parameterised by operator.

A block has two pre-activation halves, each ELU -> [stream, operator(stream)] ->
BatchNorm -> 1x1 linear, and a residual connection. The operator decides what the
two halves concatenate and which stream (vertices or faces) each half writes:

    identity (MLP)  x -> x                  (no concatenation)
    laplace         x -> [x, Δx]            (Eq. 1)
    average         x -> [x, mean_mesh(x)]  (PointCloud / set2set pooling)
    dirac           vertices -> faces -> vertices with D then D* (Eqs. 3-4)
"""
from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from sn.data.batch import MeshBatch
from sn.nn.sparse import apply_operator, apply_quaternion_operator


class Operator:
    """How a block's two halves mix information over the mesh."""

    name: str
    widen: int = 2         # channel multiplier of each half's input
    rings: int = 0         # mesh rings one block reaches
    needs: tuple[str, ...] = ()
    carries_faces: bool = False

    def first(self, a: torch.Tensor, faces: torch.Tensor | None, meshes: MeshBatch) -> torch.Tensor:
        return self.mix(a, meshes)

    def second(self, b: torch.Tensor, a: torch.Tensor, meshes: MeshBatch) -> torch.Tensor:
        return self.mix(b, meshes)

    def mix(self, x: torch.Tensor, meshes: MeshBatch) -> torch.Tensor:
        raise NotImplementedError


class Identity(Operator):
    name, widen = "identity", 1

    def mix(self, x, meshes):
        return x


class Laplace(Operator):
    name, rings, needs = "laplace", 2, ("laplacian",)

    def mix(self, x, meshes):
        return torch.cat([x, apply_operator(meshes.laplacian, x)], dim=1)


class Average(Operator):
    name = "average"

    def mix(self, x, meshes):
        return torch.cat([x, meshes.broadcast(meshes.vertex_mean(x))], dim=1)


class Dirac(Operator):
    """First half writes faces, y' = C·D x + E·y (Eq. 3); the second writes vertices,
    x' = A·D* y' + B·x (Eq. 4). One block is vertex -> face -> vertex: one ring."""

    name, rings, needs, carries_faces = "dirac", 1, ("dirac", "dirac_adj"), True

    def first(self, a, faces, meshes):
        return torch.cat([apply_quaternion_operator(meshes.dirac, a), F.elu(faces)], dim=1)

    def second(self, b, a, meshes):
        return torch.cat([apply_quaternion_operator(meshes.dirac_adj, b), a], dim=1)


OPERATORS = {op.name: op for op in (Identity(), Laplace(), Average(), Dirac())}


class SurfaceBlock(nn.Module):
    """ResNet-v2 block of `width` features with the given operator."""

    def __init__(self, width: int, operator: Operator):
        super().__init__()
        self.operator = operator
        self.norm1 = nn.BatchNorm1d(operator.widen * width)
        self.linear1 = nn.Linear(operator.widen * width, width)
        self.norm2 = nn.BatchNorm1d(operator.widen * width)
        self.linear2 = nn.Linear(operator.widen * width, width)

    def forward(self, x: torch.Tensor, faces: torch.Tensor | None, meshes: MeshBatch):
        a = F.elu(x)
        h = self.linear1(self.norm1(self.operator.first(a, faces, meshes)))
        x = x + self.linear2(self.norm2(self.operator.second(F.elu(h), a, meshes)))
        if self.operator.carries_faces:
            faces = faces + h
        return x, faces

    def extra_repr(self) -> str:
        return f"operator={self.operator.name}"
