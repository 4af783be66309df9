"""Temporal prediction of falling patches (Sec. 6.2) as a LightningModule."""
from __future__ import annotations

from collections.abc import Callable

import lightning as L
import torch
from torch import nn
from torch.nn import functional as F

from sn.data.batch import TemporalBatch


def per_sequence_smooth_l1(pred: torch.Tensor, batch: TemporalBatch) -> torch.Tensor:
    """Table 1's metric for each sequence: smooth-L1 summed over its vertices and
    all predicted coordinates, shape (num_meshes,)."""
    per_vertex = F.smooth_l1_loss(pred, batch.targets, reduction="none").sum(dim=1, keepdim=True)
    return batch.meshes.vertex_sum(per_vertex).squeeze(1)


class TemporalPredictor(L.LightningModule):
    """Condition on the first frames' coordinates, predict the next frames as offsets
    from the last conditioning frame, trained with the smooth-L1 loss (mean over
    sequences of the per-sequence sum, the quantity Table 1 reports)."""

    def __init__(self, backbone: nn.Module, optimizer: Callable, schedule: Callable):
        super().__init__()
        self.backbone = backbone
        self.optimizer_factory = optimizer
        self.schedule_factory = schedule
        self._test_losses: list[torch.Tensor] = []

    def forward(self, batch: TemporalBatch) -> torch.Tensor:
        return self.backbone(batch.inputs, batch.meshes)

    def _loss(self, batch: TemporalBatch) -> torch.Tensor:
        return per_sequence_smooth_l1(self(batch), batch)

    def training_step(self, batch: TemporalBatch, batch_idx: int) -> torch.Tensor:
        loss = self._loss(batch).mean()
        if not torch.isfinite(loss):
            raise FloatingPointError(f"training loss became {loss.item()} at step {self.global_step}; "
                                     "lower optimizer.lr or check the data")
        self.log("train/loss", loss, prog_bar=True, batch_size=len(batch))
        return loss

    def validation_step(self, batch: TemporalBatch, batch_idx: int) -> None:
        self.log("val/loss", self._loss(batch).mean(), prog_bar=True, batch_size=len(batch), sync_dist=True)

    def on_test_epoch_start(self) -> None:
        self._test_losses = []

    def test_step(self, batch: TemporalBatch, batch_idx: int) -> None:
        self._test_losses.append(self._loss(batch).detach())

    def on_test_epoch_end(self) -> None:
        losses = torch.cat(self._test_losses)
        losses = self.all_gather(losses).reshape(-1)
        # The median and 90th percentile show how heavy the tail of hard sequences is.
        self.test_metric = {"mean": losses.mean().item(), "std": losses.std().item(),
                            "median": losses.median().item(), "p90": losses.quantile(0.9).item(),
                            "sequences": losses.numel()}
        self.log("test/smooth_l1_mean", self.test_metric["mean"], rank_zero_only=True)
        self.log("test/smooth_l1_std", self.test_metric["std"], rank_zero_only=True)

    def configure_optimizers(self):
        optimizer = self.optimizer_factory(self.parameters())
        return {"optimizer": optimizer,
                "lr_scheduler": {"scheduler": self.schedule_factory(optimizer), "interval": "step"}}
