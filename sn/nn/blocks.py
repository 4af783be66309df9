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
    """How a block's two halves mix information over the mesh. `first`/`second`
    return the parts of each half's input, which the block treats as concatenated."""

    name: str
    widen: int = 2         # channel multiplier of each half's input
    rings: int = 0         # mesh rings one block reaches
    needs: tuple[str, ...] = ()
    carries_faces: bool = False

    def first(self, a: torch.Tensor, faces: torch.Tensor | None, meshes: MeshBatch) -> list[torch.Tensor]:
        return self.mix(a, meshes)

    def second(self, b: torch.Tensor, a: torch.Tensor, meshes: MeshBatch) -> list[torch.Tensor]:
        return self.mix(b, meshes)

    def mix(self, x: torch.Tensor, meshes: MeshBatch) -> list[torch.Tensor]:
        raise NotImplementedError


class Identity(Operator):
    name, widen = "identity", 1

    def mix(self, x, meshes):
        return [x]


class Laplace(Operator):
    name, rings, needs = "laplace", 2, ("laplacian",)

    def mix(self, x, meshes):
        return [x, apply_operator(meshes.laplacian, x)]


class Average(Operator):
    name = "average"

    def mix(self, x, meshes):
        return [x, meshes.broadcast(meshes.vertex_mean(x))]


class Dirac(Operator):
    """First half writes faces, y' = C·D x + E·y (Eq. 3); the second writes vertices,
    x' = A·D* y' + B·x (Eq. 4). One block is vertex -> face -> vertex: one ring."""

    name, rings, needs, carries_faces = "dirac", 1, ("dirac", "dirac_adj"), True

    def first(self, a, faces, meshes):
        return [apply_quaternion_operator(meshes.dirac, a), F.elu(faces)]

    def second(self, b, a, meshes):
        return [apply_quaternion_operator(meshes.dirac_adj, b), a]


class NormLinear(nn.Module):
    """BatchNorm -> 1x1 linear over the concatenation of `parts`, without
    materialising the concatenation.

    BatchNorm is per channel, so each part is normalised with its slice of the
    statistics and affine parameters, and W·[p1, p2] = W1·p1 + W2·p2. Measured
    side by side on CPU (15 blocks of 128, batch 32 of ~500 vertices), a training
    step is 4-10 % faster than concatenating (no copy forward, no split backward);
    tests/test_nn.py checks it against the concatenated reference.
    """

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.norm = nn.BatchNorm1d(in_channels)
        self.linear = nn.Linear(in_channels, out_channels)

    def forward(self, parts: list[torch.Tensor]) -> torch.Tensor:
        norm, linear = self.norm, self.linear
        if norm.training:
            norm.num_batches_tracked.add_(1)
        out, start = linear.bias, 0
        for part in parts:
            stop = start + part.shape[1]
            normed = F.batch_norm(part, norm.running_mean[start:stop], norm.running_var[start:stop],
                                  norm.weight[start:stop], norm.bias[start:stop], norm.training,
                                  norm.momentum, norm.eps)
            out = torch.addmm(out, normed, linear.weight[:, start:stop].t())
            start = stop
        return out


OPERATORS = {op.name: op for op in (Identity(), Laplace(), Average(), Dirac())}


class SurfaceBlock(nn.Module):
    """ResNet-v2 block of `width` features with the given operator."""

    def __init__(self, width: int, operator: Operator):
        super().__init__()
        self.operator = operator
        self.half1 = NormLinear(operator.widen * width, width)
        self.half2 = NormLinear(operator.widen * width, width)

    def forward(self, x: torch.Tensor, faces: torch.Tensor | None, meshes: MeshBatch):
        a = F.elu(x)
        h = self.half1(self.operator.first(a, faces, meshes))
        x = x + self.half2(self.operator.second(F.elu(h), a, meshes))
        if self.operator.carries_faces:
            faces = faces + h
        return x, faces

    def extra_repr(self) -> str:
        return f"operator={self.operator.name}"
