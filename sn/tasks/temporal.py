"""Temporal prediction of falling patches (Sec. 6.2, Table 1)."""
from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F

from sn.batch import MeshBatch
from sn.data.collate import mesh_operators
from sn.data.temporal import TemporalBatch, collate_temporal
from sn.errors import ConfigError
from sn.geometry.mesh import mean_edge_length, write_mesh
from sn.render import ERROR_COLOURS, prediction_strip
from sn.tasks.base import Task

# Fig. 6 shows these predicted frames (1-based).
PICTURED_FRAMES = (1, 10, 20, 30, 40)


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
                 schedule: Mapping, pictured_sequences: int):
        super().__init__(model, optimizer, schedule)
        if condition_frames < 1 or predict_frames < 1:
            raise ConfigError(f"task.condition_frames and task.predict_frames must be positive, got "
                              f"{condition_frames} and {predict_frames}")
        if pictured_sequences < 0:
            raise ConfigError(f"task.pictured_sequences must be >= 0, got {pictured_sequences}")
        self.backbone = self.build_backbone(3 * condition_frames, 3 * predict_frames)

    def forward(self, batch: TemporalBatch) -> torch.Tensor:
        return self.backbone(batch.inputs, batch.meshes)

    def loss(self, batch: TemporalBatch) -> torch.Tensor:
        return per_sequence_smooth_l1(self(batch), batch)

    def random_batch(self, meshes: MeshBatch) -> TemporalBatch:
        n, hparams = meshes.num_vertices, self.hparams
        return TemporalBatch(meshes=meshes, inputs=torch.randn(n, 3 * hparams.condition_frames),
                             targets=torch.randn(n, 3 * hparams.predict_frames), last_frame=torch.zeros(n, 3))

    def sample_from_meshes(self, meshes, operators) -> dict:
        """The conditioning frames from mesh files of one connectivity: task.condition_frames of
        them, or one (a patch at rest, every conditioning frame the same)."""
        condition = self.hparams.condition_frames
        if len(meshes) not in (1, condition):
            raise ConfigError(f"the temporal task takes 1 or task.condition_frames={condition} mesh files, "
                              f"got {len(meshes)}")
        frames = [meshes[0]] * condition if len(meshes) == 1 else meshes
        faces = frames[0][1]
        if any(len(V) != len(frames[0][0]) or not np.array_equal(F, faces) for V, F in frames):
            raise ConfigError("the conditioning meshes must share one connectivity (the frames of one patch)")
        last = frames[-1][0]
        return {"inputs": np.concatenate([V for V, _ in frames], axis=1).astype(np.float32),
                "targets": None, "last_frame": last.astype(np.float32), "faces": faces,
                "operators": mesh_operators(last, faces, operators)}

    def input_measures(self, sample: dict) -> dict[str, float]:
        """The mean edge length of the last conditioning frame: the offsets are learnt in the
        training patches' units, so a mesh at another scale gets offsets of the wrong size."""
        return {"mean edge length": mean_edge_length(sample["last_frame"], sample["faces"])}

    def export(self, sample: dict, folder: Path, datamodule=None) -> list[Path]:
        """A PLY per predicted frame; with ground truth, vertices coloured by their error (full
        red at 10 % of the patch's bounding-box diagonal) and the true frames beside them."""
        truth = sample["targets"] is not None
        predict = self.hparams.predict_frames
        if not truth:
            sample = {**sample, "targets": np.zeros((len(sample["inputs"]), 3 * predict), np.float32)}
        batch = collate_temporal([sample]).to(self.device)
        with torch.no_grad():
            offsets = self(batch).cpu().numpy().reshape(-1, predict, 3)
        last, faces = sample["last_frame"][:, None], sample["faces"]
        predicted = last + offsets
        true = last + sample["targets"].reshape(-1, predict, 3)
        scale = 0.1 * float(np.linalg.norm(np.ptp(sample["last_frame"], axis=0)))
        paths = []
        for f in range(predict):
            colours = ERROR_COLOURS(np.linalg.norm(predicted[:, f] - true[:, f], axis=1) / scale) if truth else None
            paths.append(write_mesh(folder / f"predicted_frame_{f + 1:02d}.ply", predicted[:, f], faces, colours))
            if truth:
                paths.append(write_mesh(folder / f"true_frame_{f + 1:02d}.ply", true[:, f], faces))
        return paths

    def validation_images(self) -> dict[str, np.ndarray]:
        """Fixed test sequences (spread over the test set), truth above prediction at Fig. 6's
        predicted frames, the prediction coloured by vertex error (full red at 10 % of the
        patch's bounding-box diagonal)."""
        dataset, indices = self.pictured_test_samples(self.hparams.pictured_sequences)
        if not len(indices):
            return {}
        batch = collate_temporal([dataset[i] for i in indices]).to(self.device)
        with torch.no_grad():
            predicted = self(batch)
        frames = [f for f in PICTURED_FRAMES if f <= self.hparams.predict_frames]
        columns = [3 * (f - 1) + axis for f in frames for axis in range(3)]
        images = {}
        for index, (rows, faces) in zip(indices, batch.meshes.mesh_parts()):
            last = batch.last_frame[rows].cpu().numpy()[:, None]
            truth = last + batch.targets[rows][:, columns].cpu().numpy().reshape(-1, len(frames), 3)
            guess = last + predicted[rows][:, columns].cpu().numpy().reshape(-1, len(frames), 3)
            diagonal = float(np.linalg.norm(np.ptp(last[:, 0], axis=0)))
            images[f"test_sequence_{index}"] = prediction_strip(
                truth.transpose(1, 0, 2), guess.transpose(1, 0, 2), faces.cpu().numpy(),
                [f"frame +{f}" for f in frames], error_scale=0.1 * diagonal, title=f"test sequence {index}, step {self.global_step}")
        return images
