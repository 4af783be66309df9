"""What every operator is: an `nn.Module` that mixes a block's features over the mesh, and the
streams it mixes. A subclass with a `name` registers itself in OPERATORS."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, NamedTuple

import torch
from torch import nn

from sn.batch import MeshBatch
from sn.errors import ConfigError
from sn.geometry.fields import FIELD_FAMILIES
from sn.nn.fused import elu


@dataclass
class PerMesh:
    """An input part that is constant on each mesh: row k of `values` stands for
    every vertex of mesh k. NormLinear normalises and projects the few per-mesh
    rows, with statistics weighted by vertex counts, and broadcasts the result:
    the same numbers as on the broadcast rows, without their GEMM (the step time saved:
    docs/results/performance.md, design measurements)."""

    values: torch.Tensor
    meshes: MeshBatch

    @property
    def shape(self) -> torch.Size:
        return self.values.shape


class FaceStream(NamedTuple):
    """Face features between face-carrying blocks, with their ELU: the block that writes them
    computes it for its own second half, and the next such block's first half reuses it.

    values     (F, width): the packed faces of the batch (MeshBatch.num_faces rows), before ELU;
    activated  (F, width): elu(values)."""

    values: torch.Tensor
    activated: torch.Tensor

    @classmethod
    def of(cls, values: torch.Tensor) -> "FaceStream":
        return cls(values, elu(values))


class Operator(nn.Module):
    """How a block's two halves mix information over the mesh: `first` and `second` return the
    parts of each half's input, which the block treats as concatenated (by default both halves
    `mix` their own input). Each block builds its own instance for its width, so parameters that
    an operator learns are that block's.

    The contract, with N the batch's packed vertices, F its packed faces and W the width:
      - every tensor a half receives is (rows, W), after ELU;
      - each half returns a list of parts: dense (rows, c) tensors, or PerMesh parts of
        (meshes, c) rows that stand for every vertex of their mesh;
      - the parts' channels c add up to `widen` × W (SurfaceBlock tries both halves on an
        octahedron when it is built, and refuses other sums with a ConfigError naming the
        operator and the half);
      - the first half's rows are F when the operator `carries_faces` (it writes the face
        stream), else N; the second half's rows are always N, the block's output.

    A subclass states everything else about itself as class attributes:
      name           its key in OPERATORS, which a model's `pattern` names;
      fields         the mesh fields it reads from the batch (`meshes.field(name)`): sparse
                     matrices and per-face or per-vertex arrays, computed once per mesh by the
                     data. A field is registered by a file of sn.geometry.fields; an operator that
                     needs a new one adds that file beside its own (docs/architecture.md);
      widen          each half's input channels, as a multiple of the width;
      rings          mesh rings one block reaches (Table 1's receptive field sums them);
      pools_globally it reads every vertex of the mesh (a model with no ring-reaching operator
                     but such a one has no receptive field to speak of: Table 1's '-');
      carries_faces  its blocks read and write a face stream (FaceStream).
    """

    name: ClassVar[str]
    fields: ClassVar[tuple[str, ...]] = ()
    widen: ClassVar[int] = 2
    rings: ClassVar[int] = 0
    pools_globally: ClassVar[bool] = False
    carries_faces: ClassVar[bool] = False

    def __init_subclass__(cls, **kwargs) -> None:
        super().__init_subclass__(**kwargs)
        if "name" in cls.__dict__:
            unknown = set(cls.fields) - set(FIELD_FAMILIES)
            if unknown:
                raise TypeError(
                    f"operator {cls.name!r} reads mesh fields {sorted(unknown)} that no family computes: "
                    f"register them (sn.geometry.fields.register_fields) before defining the operator"
                )
            if cls.name in OPERATORS:
                raise TypeError(f"two operators are named {cls.name!r}: {OPERATORS[cls.name]} and {cls}")
            OPERATORS[cls.name] = cls

    def __init__(self, width: int):
        super().__init__()
        self.width = width

    @classmethod
    def check_width(cls, width: int) -> None:
        """A ConfigError when this operator cannot work at `width` (none by default)."""

    def first(self, a: torch.Tensor, faces: FaceStream | None, meshes: MeshBatch) -> list[torch.Tensor | PerMesh]:
        """The first half's parts, from the block's input `a` (N, W) and, for a face-carrying
        operator, the incoming face stream (None before the first such block): (F, ·) parts when
        the operator carries faces, else (N, ·)."""
        return self.mix(a, meshes)

    def second(self, b: torch.Tensor, a: torch.Tensor, meshes: MeshBatch) -> list[torch.Tensor | PerMesh]:
        """The second half's (N, ·) parts, from the first half's output `b` (after ELU: (F, W) for a
        face-carrying operator, else (N, W)) and the block's input `a` (N, W)."""
        return self.mix(b, meshes)

    def mix(self, x: torch.Tensor, meshes: MeshBatch) -> list[torch.Tensor | PerMesh]:
        """Both halves' parts for an operator that treats them alike: from x (N, W), (N, ·) parts."""
        raise NotImplementedError(f"{type(self).__name__} defines neither mix nor first and second")

    def extra_repr(self) -> str:
        return self.name


class QuaternionOperator(Operator):
    """An operator on quaternion features: a (rows, W) tensor holds W / 4 quaternions per row,
    channel a·(W/4) + k being component a (real, i, j, k) of quaternion k, as
    sn.nn.sparse.quaternion_matmul reads them; so the width is a multiple of 4."""

    @classmethod
    def check_width(cls, width: int) -> None:
        if width % 4:
            raise ConfigError(
                f"model.width={width}: the {cls.__name__} model splits features into quaternions, "
                "so the width must be a multiple of 4 (the paper's Dirac model uses 128)"
            )


OPERATORS: dict[str, type[Operator]] = {}
