"""The normalisation before each 1x1 linear layer of the backbone (`model.norm`).

    batch  BatchNorm, the paper's (Sec. 6 builds every block with it): per channel over the rows
           of the whole batch, with running statistics for the test (sn.tasks.statistics says which).
    graph  GraphNorm (Cai et al., ICML 2021): per channel over the rows of each mesh, with a learned
           share α of the mean removed, γ·(x − α·μ_mesh)/σ_mesh + β, σ² the mean of (x − α·μ)² on the
           mesh. No running statistics: a mesh's output does not depend on the batch it is in, in
           training or at test. 3 parameters a channel, where BatchNorm and LayerNorm have 2.
    layer  LayerNorm: per row, over all its channels. No running statistics, 2 parameters a channel.

A block's first half writes faces in the Dirac and learned models, so GraphNorm needs to know which
rows are whose: `Segments` are the meshes' row counts of one stream (MeshBatch.segments).
"""

from __future__ import annotations

import torch
from torch import nn

from sn.batch import Segments
from sn.errors import ConfigError
from sn.nn.fused import widened

NORMS = ("batch", "graph", "layer")


def check_norm(norm: str) -> str:
    if norm not in NORMS:
        raise ConfigError(
            f"model.norm={norm!r}: give batch (BatchNorm, the paper's), graph (GraphNorm, per mesh) "
            "or layer (LayerNorm, per vertex)"
        )
    return norm


class GraphNorm(nn.Module):
    """GraphNorm over the rows of each mesh (see the module's docstring), in float32 under mixed
    precision. Its channels can be normalised in slices (`channels`). In the backbone NormLinear
    fuses it with its GEMMs (sn.nn.fused.graph_norm_linear; docs/results/norms.md times it); this forward is
    GraphNorm on its own, the form the fused one is tested against."""

    def __init__(self, channels: int, eps: float = 1e-5):
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(channels))
        self.bias = nn.Parameter(torch.zeros(channels))
        self.mean_scale = nn.Parameter(torch.ones(channels))

    def forward(self, x: torch.Tensor, rows: Segments, channels: slice = slice(None)) -> torch.Tensor:
        x = widened(x)
        centred = x - rows.broadcast(rows.mean(x) * self.mean_scale[channels])
        scale = torch.rsqrt(rows.mean(centred.square()) + self.eps) * self.weight[channels]
        return torch.addcmul(self.bias[channels], centred, rows.broadcast(scale))

    def per_mesh(self, values: torch.Tensor, channels: slice) -> torch.Tensor:
        """A per-mesh row (PerMesh: one value a mesh, the same on each of its vertices) has no spread
        over its mesh, so GraphNorm would map it to ±γ + β and erase what the pooling found. Our
        choice: it is normalised across its own channels instead, with the same α, γ and β (a
        mesh's output still does not depend on the batch)."""
        values = widened(values)
        centred = values - values.mean(1, keepdim=True) * self.mean_scale[channels]
        scale = torch.rsqrt(centred.square().mean(1, keepdim=True) + self.eps)
        return centred * scale * self.weight[channels] + self.bias[channels]

    def extra_repr(self) -> str:
        return f"{len(self.weight)}, eps={self.eps}"


class RowLayerNorm(nn.LayerNorm):
    """LayerNorm over each row's channels, in float32 under mixed precision; `rows` is unused (a
    row's statistics are its own)."""

    def forward(self, x: torch.Tensor, rows: Segments | None = None) -> torch.Tensor:
        with torch.autocast(x.device.type, enabled=False):
            return super().forward(widened(x))


class RowBatchNorm(nn.BatchNorm1d):
    """BatchNorm1d with the interface of the other norms (`rows` is unused: its statistics are the
    batch's). Its state keeps BatchNorm1d's names, so earlier checkpoints load."""

    def forward(self, x: torch.Tensor, rows: Segments | None = None) -> torch.Tensor:
        return super().forward(x)


def row_norm(norm: str, channels: int) -> nn.Module:
    """The `model.norm` module for rows of `channels` features: forward(x, rows)."""
    return {"batch": RowBatchNorm, "graph": GraphNorm, "layer": RowLayerNorm}[check_norm(norm)](channels)
