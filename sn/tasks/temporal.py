"""Temporal prediction of falling patches (Sec. 6.2, Table 1)."""
from __future__ import annotations

from collections.abc import Mapping

import torch
from torch.nn import functional as F

from sn.batch import MeshBatch
from sn.data.temporal import TemporalBatch
from sn.tasks.base import Task


def per_sequence_smooth_l1(pred: torch.Tensor, batch: TemporalBatch) -> torch.Tensor:
    """Table 1's metric for each sequence: smooth-L1 summed over its vertices and
    all predicted coordinates, shape (num_meshes,)."""
    per_vertex = F.smooth_l1_loss(pred, batch.targets, reduction="none").sum(dim=1, keepdim=True)
    return batch.meshes.vertex_sum(per_vertex).squeeze(1)


class TemporalPredictor(Task):
    """Condition on the first frames' coordinates, predict the next frames as offsets
    from the last conditioning frame, trained with the smooth-L1 loss (mean over
    sequences of the per-sequence sum, the quantity Table 1 reports)."""

    name = "temporal"
    metric = "smooth L1, mean per sequence"

    def __init__(self, condition_frames: int, predict_frames: int, model: Mapping, optimizer: Mapping,
                 schedule: Mapping):
        super().__init__(model, optimizer, schedule)
        if condition_frames < 1 or predict_frames < 1:
            raise ValueError(f"task.condition_frames and task.predict_frames must be positive, got "
                             f"{condition_frames} and {predict_frames}")
        self.backbone = self.build_backbone(3 * condition_frames, 3 * predict_frames)

    def forward(self, batch: TemporalBatch) -> torch.Tensor:
        return self.backbone(batch.inputs, batch.meshes)

    def loss(self, batch: TemporalBatch) -> torch.Tensor:
        return per_sequence_smooth_l1(self(batch), batch)

    def random_batch(self, meshes: MeshBatch) -> TemporalBatch:
        n, hparams = meshes.num_vertices, self.hparams
        return TemporalBatch(meshes=meshes, inputs=torch.randn(n, 3 * hparams.condition_frames),
                             targets=torch.randn(n, 3 * hparams.predict_frames), last_frame=torch.zeros(n, 3))
