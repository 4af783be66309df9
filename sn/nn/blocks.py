"""One ResNet-v2 block family (Fig. 5 of the paper), parameterised by operator.

A block has two pre-activation halves, each ELU -> [stream, operator(stream)] ->
BatchNorm (or model.norm's, sn.nn.norms) -> 1x1 linear, and a residual connection. The operator
(sn.nn.operators, one module per block) decides what the two halves concatenate and which stream (vertices or
faces) each half writes:

    identity (MLP)  x -> x                  (no concatenation)
    laplace         x -> [x, Δx]            (Eq. 1)
    average         x -> [x, mean_mesh(x)]  (PointCloud / set2set pooling)
    dirac           vertices -> faces -> vertices with D then D* (Eqs. 3-4)
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import torch
from torch import nn

from sn.batch import MeshBatch, Segments, SparseMatrix
from sn.errors import ConfigError
from sn.geometry.fields import mesh_fields
from sn.geometry.mesh import MeshError
from sn.nn.fused import elu, folded_norm_linear, graph_norm_linear, widened
from sn.nn.norms import check_norm, row_norm
from sn.nn.operators import OPERATORS, FaceStream, PerMesh


class NormLinear(nn.Module):
    """Norm -> 1x1 linear over the concatenation of `parts`, without materialising the
    concatenation (sn.nn.norms: `norm` is batch, graph or layer).

    BatchNorm and GraphNorm are per channel, so each part is normalised with its slice of the
    statistics and affine parameters, and W·[p1, p2] = W1·p1 + W2·p2; both are fused with the GEMMs
    of dense parts (sn.nn.fused: BatchNorm folded into the weights, GraphNorm's rows written once
    before them). LayerNorm reads a row's every channel, so its parts are concatenated.
    tests/test_nn.py (BatchNorm) and tests/test_norms.py check each against its norm + Linear on the
    concatenation.
    """

    def __init__(self, in_channels: int, out_channels: int, norm: str = "batch"):
        super().__init__()
        self.kind = check_norm(norm)
        self.norm = row_norm(norm, in_channels)
        self.linear = nn.Linear(in_channels, out_channels)

    def forward(
        self,
        parts: list[torch.Tensor | PerMesh],
        residual: torch.Tensor | None = None,
        rows: Segments | None = None,
    ) -> torch.Tensor:
        """residual + Linear(Norm([parts])); the residual (same shape as the output) is folded into
        the GEMMs' accumulator. `rows` says which rows are whose mesh (GraphNorm needs it)."""
        channels = sum(part.shape[1] for part in parts)
        if channels != self.linear.in_features:
            # A missing or extra part would silently use a slice of the weight.
            raise ValueError(
                f"NormLinear parts have {channels} channels in all, its weight takes {self.linear.in_features}"
            )
        if self.kind == "batch":
            return self._batch_norm_linear(parts, residual)
        if self.kind == "graph":
            if rows is None:
                raise ValueError("GraphNorm normalises over each mesh's rows: pass `rows` (MeshBatch.segments)")
            return self._graph_norm_linear(parts, residual, rows)
        return self._layer_norm_linear(parts, residual)

    def _batch_norm_linear(self, parts, residual):
        norm = self.norm
        factor = 0.0
        if norm.training:
            norm.num_batches_tracked.add_(1)
            factor = norm.momentum if norm.momentum is not None else 1.0 / float(norm.num_batches_tracked)
        dense, spans, per_mesh, meshes, start = [], [], None, None, 0
        for part in parts:
            stop = start + part.shape[1]
            if isinstance(part, PerMesh):
                normed = self._per_mesh_batch_norm(part, slice(start, stop), factor)
                projected = normed @ self.linear.weight[:, start:stop].t()
                per_mesh = projected if per_mesh is None else per_mesh + projected
                meshes = part.meshes
            else:
                dense.append(part)
                spans.append((start, stop))
            start = stop
        out = folded_norm_linear(dense, spans, norm, self.linear, factor, residual)
        # In place: the folded product's output is not saved for its backward.
        return out if per_mesh is None else out.add_(meshes.broadcast(per_mesh))

    def _graph_norm_linear(self, parts, residual, rows):
        """GraphNorm fused with the GEMMs for the dense parts (sn.nn.fused); a per-mesh part is
        normalised on its few rows (GraphNorm.per_mesh) and its projection broadcast."""
        dense, spans, per_mesh, meshes, start = [], [], None, None, 0
        for part in parts:
            channels = slice(start, start + part.shape[1])
            start = channels.stop
            if isinstance(part, PerMesh):
                projected = self.norm.per_mesh(part.values, channels) @ self.linear.weight[:, channels].t()
                per_mesh = projected if per_mesh is None else per_mesh + projected
                meshes = part.meshes
            else:
                dense.append(part)
                spans.append((channels.start, channels.stop))
        out = graph_norm_linear(dense, spans, rows.counts, self.norm, self.linear, residual)
        return out if per_mesh is None else out.add_(meshes.broadcast(per_mesh).to(out.dtype))

    def _layer_norm_linear(self, parts, residual):
        """LayerNorm, then the linear layer: the norm in float32 over every channel of a row (per-mesh
        parts broadcast onto their rows first), the GEMM in the rows' dtype (bfloat16 under mixed
        precision, as the fused paths')."""
        dense = [part for part in parts if not isinstance(part, PerMesh)]
        compute = dense[0].dtype
        weight, bias = self.linear.weight, self.linear.bias
        full = torch.cat([p.meshes.broadcast(p.values) if isinstance(p, PerMesh) else p for p in parts], 1)
        out = torch.addmm(bias.to(compute), self.norm(full).to(compute), weight.t().to(compute))
        return out if residual is None else out + residual

    def _per_mesh_batch_norm(self, part: PerMesh, channels: slice, factor: float) -> torch.Tensor:
        """BatchNorm of the broadcast rows, computed on the per-mesh rows."""
        # In float32 under mixed precision too: a few rows, and BatchNorm's statistics.
        norm, values = self.norm, widened(part.values)
        if norm.training:
            counts = part.meshes.vertex_count_tensor.to(values.dtype).unsqueeze(1)
            rows = counts.sum()
            mean = (counts * values).sum(0) / rows
            var = (counts * (values - mean).square()).sum(0) / rows
            # Through .data, like BatchNorm's own update: the running statistics are
            # constants of the graph, not results of it.
            norm.running_mean.data[channels].lerp_(mean.detach(), factor)
            norm.running_var.data[channels].lerp_((var * rows / (rows - 1)).detach(), factor)
        else:
            mean, var = norm.running_mean[channels], norm.running_var[channels]
        return (values - mean) * torch.rsqrt(var + norm.eps) * norm.weight[channels] + norm.bias[channels]


FACE_UPDATES = ("replace", "residual")

# A closed octahedron, ccw from outside: the mesh on which a block tries its operator's halves when
# it is built (every field is defined on it, and it is small enough to cost nothing).
OCTAHEDRON = (
    np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], dtype=np.float64),
    np.array([[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]]),
)


def trial_mesh(fields: tuple[str, ...]) -> MeshBatch:
    """The octahedron as a batch of one mesh carrying `fields`."""
    V, F = OCTAHEDRON
    packed = {
        name: SparseMatrix.of(value) if sp.issparse(value) else torch.from_numpy(value)
        for name, value in mesh_fields(V, F, fields).items()
    }
    return MeshBatch((len(V),), (len(F),), torch.from_numpy(F), torch.tensor([len(V)]), packed)


class SurfaceBlock(nn.Module):
    """ResNet-v2 block of `width` features with the given operator.

    The vertex stream is residual. A face-carrying block's new face features are its first
    half's output, y^{k+1} = C·D x + E·y (Eq. 3, as in the authors' code) with
    face_update="replace" (the default); face_update="residual" adds them to the incoming
    faces instead.
    """

    def __init__(self, width: int, operator: str, face_update: str = "replace", norm: str = "batch"):
        super().__init__()
        if face_update not in FACE_UPDATES:
            raise ConfigError(f"model.face_update={face_update!r}: choose one of {FACE_UPDATES}")
        if operator not in OPERATORS:
            raise ConfigError(f"unknown operator {operator!r}; sn.nn.operators has {sorted(OPERATORS)}")
        OPERATORS[operator].check_width(width)
        self.operator = OPERATORS[operator](width)
        self.face_update = face_update
        self.half1 = NormLinear(self.operator.widen * width, width, norm)
        self.half2 = NormLinear(self.operator.widen * width, width, norm)
        # The stream whose rows the first half's parts are: faces where the operator writes them.
        self.first_rows = "faces" if self.operator.carries_faces else "vertices"
        # Checked on the trial mesh now, or at the first batch for an operator whose fields the
        # octahedron cannot carry (a spectral field needs more eigenpairs than its 6 vertices give).
        self.channels_unchecked = not self._check_channels_on_trial_mesh(width)

    def forward(self, x: torch.Tensor, faces: FaceStream | None, meshes: MeshBatch):
        a = elu(x)
        per_mesh = self.half1.kind == "graph"  # only GraphNorm reads whose rows are whose
        first_rows = meshes.segments(self.first_rows) if per_mesh else None
        h = self.half1(self._checked(self.operator.first(a, faces, meshes), "first"), rows=first_rows)
        activated = elu(h)
        rows = meshes.segments("vertices") if per_mesh else None
        x = self.half2(self._checked(self.operator.second(activated, a, meshes), "second"), residual=x, rows=rows)
        if self.operator.carries_faces:
            faces = FaceStream(h, activated) if self.face_update == "replace" else FaceStream.of(faces.values + h)
        return x, faces

    def _check_channels_on_trial_mesh(self, width: int) -> bool:
        """Both halves tried once on the trial mesh, in eval mode and without gradients (nothing
        that the operator keeps changes): False where its fields cannot be computed there."""
        try:
            meshes = trial_mesh(self.operator.fields)
        except MeshError:
            return False
        a = torch.zeros(meshes.num_vertices, width)
        first_rows = meshes.num_faces if self.operator.carries_faces else meshes.num_vertices
        faces = FaceStream.of(torch.zeros(meshes.num_faces, width)) if self.operator.carries_faces else None
        training = self.operator.training
        self.operator.eval()
        with torch.no_grad():
            self._check_parts(self.operator.first(a, faces, meshes), "first")
            self._check_parts(self.operator.second(torch.zeros(first_rows, width), a, meshes), "second")
        self.operator.train(training)
        return True

    def _checked(self, parts: list, half: str) -> list:
        """`parts`, checked at the first batch where the trial mesh could not check them."""
        if self.channels_unchecked:
            self._check_parts(parts, half)
            self.channels_unchecked = half == "first"
        return parts

    def _check_parts(self, parts: list, half: str) -> None:
        """A ConfigError unless the half's parts add up to the operator's `widen` × width (Operator's contract)."""
        width = self.half1.linear.out_features
        channels = [part.shape[1] for part in parts]
        if sum(channels) != self.operator.widen * width:
            raise ConfigError(
                f"operator {self.operator.name!r}: its {half} half returns parts of {channels} channels, "
                f"{sum(channels)} in all, where its widen ({self.operator.widen}) × width ({width}) is "
                f"{self.operator.widen * width}: return parts that add up to it, or set the operator's widen"
            )

    def extra_repr(self) -> str:
        faces = f", face_update={self.face_update}" if self.operator.carries_faces else ""
        return f"operator={self.operator.name}{faces}, norm={self.half1.kind}"
