"""The backbones of Sec. 6, all built from `SurfaceBlock`: the paper's four, and any pattern of operators."""

from __future__ import annotations

import functools
import importlib.resources
import re
from collections.abc import Sequence

import yaml

import torch
from torch import nn

from sn.batch import MeshBatch
from sn.errors import ConfigError
from sn.nn.blocks import SurfaceBlock
from sn.nn.operators import OPERATORS, FaceStream, PerMesh
from sn.nn.fused import elu, widened
from sn.nn.norms import check_norm, row_norm


# Table 1's rows, in its order: tables and figures list these models first. Each model is its
# conf/model/<name>.yaml, which gives its label and its pattern of operators.
TABLE_1 = ("mlp", "pointcloud", "laplace", "dirac")
MODEL_CONFIGS = ("sn.conf", "model")  # the package folder of the shipped model configs
_MODEL_NAME = re.compile(r"[A-Za-z0-9_-]+")


@functools.cache
def shipped_model(name: str) -> dict | None:
    """conf/model/<name>.yaml as shipped with sn (None for a name it does not ship)."""
    if not isinstance(name, str) or not _MODEL_NAME.fullmatch(name):  # a run folder's name is untrusted
        return None
    path = importlib.resources.files(MODEL_CONFIGS[0]).joinpath(MODEL_CONFIGS[1], f"{name}.yaml")
    return yaml.safe_load(path.read_text()) if path.is_file() else None


def model_label(name: str) -> str:
    """A model's label in tables and figures: its shipped config's `label`, else the name."""
    return (shipped_model(name) or {}).get("label", name)


def paper_rank(name: str) -> int:
    """A model's place in Table 1's order (TABLE_1); other models after them."""
    return TABLE_1.index(name) if name in TABLE_1 else len(TABLE_1)


def with_declared_pattern(model: dict) -> dict:
    """A model config as sn reads it now: one from before the models were configs (its name, no
    `pattern`) takes its shipped config's pattern and label, which built the same network."""
    shipped = shipped_model(model.get("name"))
    if "pattern" in model or shipped is None:
        return model
    return {**model, "pattern": shipped["pattern"], "label": shipped["label"]}


class SurfaceNetwork(nn.Module):
    """Linear(in -> width), `depth` ResNet-v2 blocks, then ELU -> norm -> Linear(width -> out).

    At depth 15, width 128, 6 inputs and 120 outputs this has Table 1's parameter
    counts: 519,672 (mlp) and 1,018,872 (pointcloud, laplace, dirac), with norm="batch" (the
    paper's) or "layer"; "graph" adds one parameter a normalised channel (sn.nn.norms).
    """

    def __init__(
        self,
        name: str,
        in_channels: int,
        out_channels: int,
        depth: int = 15,
        width: int = 128,
        face_update: str = "replace",
        pattern: Sequence[str] | None = None,
        norm: str = "batch",
        label: str | None = None,
    ):
        super().__init__()
        if pattern is None:
            raise ConfigError(
                f"model {name!r} has no model.pattern: give its operators (of {sorted(OPERATORS)}), repeated "
                "over the depth, as conf/model/*.yaml do"
            )
        if depth < 1 or width < 1:
            raise ConfigError(f"model.depth and model.width must be positive, got depth={depth}, width={width}")
        pattern = tuple(pattern)
        unknown = sorted(set(pattern) - set(OPERATORS))
        if not pattern or unknown:
            raise ConfigError(f"model.pattern={list(pattern)}: name operators of {sorted(OPERATORS)}")
        operators = [OPERATORS[pattern[i % len(pattern)]] for i in range(depth)]
        self.name, self.label = name, label or name
        self.width = width
        self.input = nn.Linear(in_channels, width)
        self.norm = check_norm(norm)
        self.blocks = nn.ModuleList(SurfaceBlock(width, op.name, face_update, norm) for op in operators)
        self.head_norm = row_norm(norm, width)
        self.head = nn.Linear(width, out_channels)
        self.required_fields = tuple(sorted({field for op in operators for field in op.fields}))
        self.carries_faces = any(op.carries_faces for op in operators)

    @property
    def depth(self) -> int:
        return len(self.blocks)

    @property
    def receptive_field(self) -> int | None:
        """Table 1's receptive field: rings reached by the local operators, 1 for the
        per-vertex MLP, None ('-') for a model whose context is global pooling only (PointCloud)."""
        operators = [block.operator for block in self.blocks]
        rings = sum(op.rings for op in operators)
        if not rings and any(op.pools_globally for op in operators):
            return None
        return max(1, rings)

    def forward(self, inputs: torch.Tensor | list[torch.Tensor | PerMesh], meshes: MeshBatch) -> torch.Tensor:
        """Per-vertex outputs for per-vertex `inputs` (N, in), or for a list of parts read as their
        concatenation, where a PerMesh part (e.g. the VAE decoder's latent) is projected on its
        per-mesh rows and broadcast instead of being broadcast and then projected."""
        x = self.input(inputs) if isinstance(inputs, torch.Tensor) else self._project_parts(inputs)
        # Eq. 3 needs face features before the first Dirac layer; the paper is
        # silent, so they start at zero and each Dirac block writes new ones.
        # ELU(0) = 0, so the zeros are their own activation.
        faces = None
        if self.carries_faces:
            zeros = x.new_zeros(meshes.num_faces, self.width)
            faces = FaceStream(zeros, zeros)
        for block in self.blocks:
            x, faces = block(x, faces, meshes)
        # Under mixed precision the outputs leave in float32, so that every loss computes in it.
        return widened(self.head(self.head_norm(elu(x), meshes.segments("vertices"))))

    def _project_parts(self, parts: list[torch.Tensor | PerMesh]) -> torch.Tensor:
        weight, out, per_mesh, meshes, start = self.input.weight, None, None, None, 0
        for part in parts:
            w = weight[:, start : start + part.shape[1]].t()
            start += part.shape[1]
            if isinstance(part, PerMesh):
                per_mesh = part.values @ w if per_mesh is None else per_mesh + part.values @ w
                meshes = part.meshes
            else:
                out = torch.addmm(self.input.bias, part, w) if out is None else out.addmm(part, w)
        if start != self.input.in_features:
            raise ValueError(
                f"the input parts have {start} channels together; the backbone takes {self.input.in_features}"
            )
        if per_mesh is None:
            return out
        per_mesh = meshes.broadcast(per_mesh)
        return per_mesh + self.input.bias if out is None else out + per_mesh


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters() if p.requires_grad)
