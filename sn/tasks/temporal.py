"""Temporal prediction of falling patches (Sec. 6.2, Table 1)."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np
from matplotlib.image import imsave
import torch
from torch.nn import functional as F

from sn.batch import MeshBatch
from sn.geometry.fields import mesh_fields
from sn.data.temporal import TemporalBatch, TemporalSequences, collate_temporal
from sn.errors import ConfigError
from sn.geometry.mesh import mean_edge_length, write_mesh
from sn.geometry.rigid import rigid_fits
from sn.geometry.simulate import FallParams
from sn.nn import model_label
from sn.render import ERROR_COLOURS, error_per_frame, prediction_columns, prediction_strip
from sn.tasks.base import Task, TaskData, sample_statistics
from sn.tasks.capabilities import Benchmarked, Column, Diagnoses, Exports, NoLearning, PARAMETERS, Reported

# Fig. 6 shows these predicted frames (1-based).
PICTURED_FRAMES = (1, 10, 20, 30, 40)
# Pictures and exported meshes colour a vertex full red at this fraction of the patch's
# bounding-box diagonal.
ERROR_SCALE = 0.1
# Positions are clamped to z >= 0 at contact, so a touching vertex sits at exactly 0.
CONTACT_HEIGHT = 1e-6


def error_scale(V: np.ndarray) -> float:
    """The error shown full red on a patch of vertices V: ERROR_SCALE of its diagonal."""
    return ERROR_SCALE * float(np.linalg.norm(np.ptp(V, axis=0)))


def pictured_frames(last: np.ndarray, offsets: np.ndarray) -> tuple[np.ndarray, list[str]]:
    """The frames of PICTURED_FRAMES among `offsets` (n, predicted frames · 3) from the last
    conditioning frame `last` (n, 3): (frames, n, 3) and their labels."""
    offsets = offsets.reshape(len(last), -1, 3)
    frames = [f for f in PICTURED_FRAMES if f <= offsets.shape[1]]
    return (last[:, None] + offsets[:, [f - 1 for f in frames]]).transpose(1, 0, 2), [f"frame +{f}" for f in frames]


def smooth_l1(x: np.ndarray) -> np.ndarray:
    """torch's smooth L1 with beta = 1, elementwise."""
    a = np.abs(x)
    return np.where(a < 1.0, 0.5 * x * x, a - 0.5)


def falls_to_the_ground(
    last: np.ndarray, previous: np.ndarray, predict: int, frame_time: float, gravity: float
) -> dict:
    """Two free falls from the last conditioning frame, (predict, n, 3) each: every point keeps its
    velocity under gravity along -z (the velocity at the last frame: the last step's mean velocity
    less half a step of gravity), and
      - vertex_fall: each vertex stops where it reaches the ground, so it needs only its own inputs;
      - patch_fall: the patch falls as one, with its mean velocity, until its lowest vertex reaches
        the ground, and then rests: it needs where the patch's lowest vertex is, a global quantity."""
    velocity = (last - previous) / frame_time
    velocity[:, 2] -= 0.5 * gravity * frame_time
    t = frame_time * np.arange(1, predict + 1)[:, None, None]
    fall = np.array([0.0, 0.0, -0.5 * gravity])

    def landing(z, vz):
        """When a point at height z rising at vz reaches the ground: the positive root of z(t) = 0."""
        return (vz + np.sqrt(vz * vz + 2 * gravity * np.maximum(z, 0.0))) / gravity

    def flight(v, until):
        return last + v * until + fall * until * until

    z = last[:, 2]
    vertex_fall = flight(velocity, np.minimum(t, landing(z, velocity[:, 2])[:, None]))
    mean_velocity = velocity.mean(0)
    patch_fall = flight(mean_velocity, np.minimum(t, landing(z.min(), mean_velocity[2])))
    return {"vertex_fall": vertex_fall, "patch_fall": patch_fall}


def no_learning_frames(
    frames: np.ndarray, condition: int, predict: int, frame_time: float, gravity: float
) -> dict[str, np.ndarray]:
    """Each no-learning prediction's smooth-L1 sum per predicted frame, (predict,), of one stored
    sequence (T, n, 3) (float64):
      - zero: no motion after the last conditioning frame;
      - constant_velocity: the last conditioning step's motion, repeated;
      - vertex_fall and patch_fall: the free falls of falls_to_the_ground, from the simulation's
        frame time and gravity."""
    last, previous = frames[condition - 1], frames[condition - 2] if condition > 1 else frames[condition - 1]
    future = frames[condition : condition + predict]
    steps = np.arange(1, predict + 1)[:, None, None]
    predictions = {
        "zero": np.broadcast_to(last, future.shape),
        "constant_velocity": last + steps * (last - previous),
        **falls_to_the_ground(last, previous, predict, frame_time, gravity),
    }
    return {name: smooth_l1(prediction - future).sum((1, 2)) for name, prediction in predictions.items()}


def sequence_statistics(frames: np.ndarray, condition: int, predict: int, frame_time: float, gravity: float) -> dict:
    """The no-learning predictions (no_learning_frames, summed over the frames, Table 1's metric),
    the rigid bound and the contact frame of one stored sequence (n, T, 3); the rigid bound is the
    best rigid motion of the last frame onto each true frame (Kabsch), an oracle that bounds what a
    model that gets only the rigid motion right reaches. "frames" holds the per-frame sums."""
    frames = frames.astype(np.float64).transpose(1, 0, 2)  # (T, n, 3)
    last = frames[condition - 1]
    future = frames[condition : condition + predict]
    rigid = rigid_fits(last, future)
    touching = np.flatnonzero(frames[:, :, 2].min(1) <= CONTACT_HEIGHT)
    per_frame = no_learning_frames(frames, condition, predict, frame_time, gravity)
    return {
        **{name: errors.sum() for name, errors in per_frame.items()},
        "frames": per_frame,
        "rigid": smooth_l1(rigid - future).sum(),
        "target_energy": np.square(future - last).sum(),
        "non_rigid_energy": np.square(future - rigid).sum(),
        "contact_frame": int(touching[0]) if len(touching) else -1,
    }


def per_sequence_smooth_l1(pred: torch.Tensor, batch: TemporalBatch) -> torch.Tensor:
    """Table 1's metric for each sequence: smooth-L1 summed over its vertices and
    all predicted coordinates, shape (num_meshes,)."""
    per_vertex = F.smooth_l1_loss(pred, batch.targets, reduction="none").sum(dim=1, keepdim=True)
    return batch.meshes.vertex_sum(per_vertex).squeeze(1)


@runtime_checkable
class FallData(TaskData, Protocol):
    """What the temporal task reads of its data module."""

    datasets: dict[str, TemporalSequences]
    condition: int  # frames in
    predict: int  # frames out
    params: FallParams  # the falls' simulation, for the no-learning rows


class TemporalPredictor(Task, Exports, NoLearning, Reported, Diagnoses, Benchmarked):
    """Condition on the first frames' coordinates, predict the next frames as offsets
    from the last conditioning frame, trained with the smooth-L1 loss (mean over
    sequences of the per-sequence sum, the quantity Table 1 reports)."""

    data_interface = FallData

    name = "temporal"
    metric = "smooth L1, mean per sequence"
    # Table 1's columns.
    report_columns = (
        Column(
            "Receptive field", lambda r: "-" if r["receptive_field"] is None else r["receptive_field"], spread=False
        ),
        PARAMETERS,
        Column("Smooth L1 (mean per sequence (std))", lambda r: r["test"]["mean"]),
        # Table 1's mean can rest on one test sequence that a model blows up; the median cannot.
        Column("Median per sequence", lambda r: r["test"]["median"]),
    )
    no_learning = {
        "zero": ("Zero motion", "no motion after the last conditioning frame"),
        "constant_velocity": ("Constant velocity", "the last conditioning step's motion, repeated"),
        # Physics, no learning: what a per-vertex model could reach from its own inputs alone, and what
        # knowing the patch's lowest vertex adds (docs/results/temporal-diagnosis.md, issue 47 §3).
        "vertex_fall": (
            "Free fall, each vertex stops at the ground",
            "each vertex falls on its own and stops at the ground",
        ),
        "patch_fall": (
            "Free fall, the patch rests when it lands",
            "the patch falls as one and rests once its lowest vertex lands",
        ),
    }

    def __init__(
        self,
        condition_frames: int,
        predict_frames: int,
        model: Mapping,
        optimizer: Mapping,
        schedule: Mapping,
        pictured_sequences: int,
    ):
        super().__init__(model, optimizer, schedule)
        if condition_frames < 1 or predict_frames < 1:
            raise ConfigError(
                f"task.condition_frames and task.predict_frames must be positive, got "
                f"{condition_frames} and {predict_frames}"
            )
        if pictured_sequences < 0:
            raise ConfigError(f"task.pictured_sequences must be >= 0, got {pictured_sequences}")
        self.backbone = self.build_backbone(3 * condition_frames, 3 * predict_frames)

    def forward(self, batch: TemporalBatch) -> torch.Tensor:
        return self.backbone(batch.inputs, batch.meshes)

    def loss(self, batch: TemporalBatch) -> torch.Tensor:
        return per_sequence_smooth_l1(self(batch), batch)

    def random_batch(self, meshes: MeshBatch) -> TemporalBatch:
        n, hparams = meshes.num_vertices, self.hparams
        return TemporalBatch(
            meshes=meshes,
            inputs=torch.randn(n, 3 * hparams.condition_frames),
            targets=torch.randn(n, 3 * hparams.predict_frames),
            last_frame=torch.zeros(n, 3),
        )

    def sample_from_meshes(self, meshes, fields) -> dict:
        """The conditioning frames from mesh files of one connectivity: task.condition_frames of
        them, or one (a patch at rest, every conditioning frame the same)."""
        condition = self.hparams.condition_frames
        if len(meshes) not in (1, condition):
            raise ConfigError(
                f"the temporal task takes 1 or task.condition_frames={condition} mesh files, got {len(meshes)}"
            )
        frames = [meshes[0]] * condition if len(meshes) == 1 else meshes
        faces = frames[0][1]
        if any(len(V) != len(frames[0][0]) or not np.array_equal(F, faces) for V, F in frames):
            raise ConfigError("the conditioning meshes must share one connectivity (the frames of one patch)")
        last = frames[-1][0]
        return {
            "inputs": np.concatenate([V for V, _ in frames], axis=1).astype(np.float32),
            "targets": None,
            "last_frame": last.astype(np.float32),
            "faces": faces,
            "fields": mesh_fields(last, faces, fields),
        }

    def input_measures(self, sample: dict) -> dict[str, float]:
        """The mean edge length of the last conditioning frame: the offsets are learnt in the
        training patches' units, so a mesh at another scale gets offsets of the wrong size."""
        return {"mean edge length": mean_edge_length(sample["last_frame"], sample["faces"])}

    def export(self, sample: dict, folder: Path, datamodule=None) -> list[Path]:
        """A PLY per predicted frame; with ground truth, vertices coloured by their error (full
        red at error_scale) and the true frames beside them."""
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
        scale = error_scale(sample["last_frame"])
        paths = []
        for f in range(predict):
            colours = ERROR_COLOURS(np.linalg.norm(predicted[:, f] - true[:, f], axis=1) / scale) if truth else None
            paths.append(write_mesh(folder / f"predicted_frame_{f + 1:02d}.ply", predicted[:, f], faces, colours))
            if truth:
                paths.append(write_mesh(folder / f"true_frame_{f + 1:02d}.ply", true[:, f], faces))
        return paths

    def validation_images(self) -> dict[str, np.ndarray]:
        """Fixed test sequences (spread over the test set), truth above prediction at Fig. 6's
        predicted frames, the prediction coloured by vertex error (full red at error_scale)."""
        dataset, indices = self.pictured_test_samples(self.hparams.pictured_sequences)
        if not len(indices):
            return {}
        batch = collate_temporal([dataset[i] for i in indices]).to(self.device)
        with torch.no_grad():
            predicted = self(batch).cpu().numpy()
        images = {}
        for index, (rows, faces) in zip(indices, batch.meshes.mesh_parts()):
            last = batch.last_frame[rows].cpu().numpy()
            truth, labels = pictured_frames(last, batch.targets[rows].cpu().numpy())
            guess, _ = pictured_frames(last, predicted[rows])
            images[f"test_sequence_{index}"] = prediction_strip(
                truth,
                guess,
                faces.cpu().numpy(),
                labels,
                error_scale=error_scale(last),
                title=f"test sequence {index}, step {self.global_step}",
            )
        return images

    def validation_meshes(self) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """The first pictured test sequence's last predicted frame, coloured by vertex error."""
        pictured = self.first_pictured_test_sample(self.hparams.pictured_sequences)
        if pictured is None:
            return {}
        index, sample = pictured
        with torch.no_grad():
            offsets = self(collate_temporal([sample]).to(self.device)).cpu().numpy()
        last = sample["last_frame"]
        predicted = last + offsets[:, -3:]
        error = np.linalg.norm(predicted - last - sample["targets"][:, -3:], axis=1) / error_scale(last)
        return {f"test_sequence_{index}_last_frame": (predicted, sample["faces"], ERROR_COLOURS(error)[:, :3])}

    @classmethod
    def no_learning_results(cls, datamodule) -> dict[str, dict]:
        stats = test_statistics(datamodule)
        return {
            # The statistics of a trained run's test (sample_statistics), so that both rows' medians agree.
            name: {
                "params": 0,
                "receptive_field": None,
                "test": sample_statistics(torch.tensor([s[name] for s in stats])),
            }
            for name in cls.no_learning
        }

    @classmethod
    def report_figure(cls, runs, index: int = 0) -> np.ndarray | None:
        """Fig. 6: one test sequence, a column for the ground truth and one for each model's
        prediction, a row for each of PICTURED_FRAMES, coloured by error (full red at error_scale)."""
        rows, truth = [], None
        for model, task, datamodule in runs.models():
            sample = datamodule.datasets["test"][index]
            with torch.no_grad():
                offsets = task(collate_temporal([sample])).numpy()
            if truth is None:
                truth, labels = pictured_frames(sample["last_frame"], sample["targets"])
                faces = sample["faces"]
                rows.append(("Ground Truth", truth))
            rows.append((model_label(model), pictured_frames(sample["last_frame"], offsets)[0]))
        if not rows:
            return None
        return prediction_columns(rows, truth, faces, labels, error_scale(truth[0]), f"test sequence {index}")

    @classmethod
    def diagnose(cls, datamodule, checkpoints: list[str], figure: str | None) -> dict:
        """On the test split, as means over sequences of the per-sequence smooth-L1 sum: the
        no-learning predictions and the rigid bound (sequence_statistics), the share of the
        target's energy (squared offsets) that no rigid motion explains, the first frame in contact
        with the ground; and, for each checkpoint, its error on the predicted frames before and
        after first contact. `figure` draws every one's error per predicted frame over when the
        sequences first touch the ground (sn.render.error_per_frame)."""
        stats = test_statistics(datamodule)
        condition, predict = datamodule.condition, datamodule.predict
        column = lambda key: np.array([s[key] for s in stats], dtype=np.float64)  # noqa: E731
        contact = column("contact_frame")
        report = {
            "sequences": len(stats),
            "zero": column("zero").mean(),
            "constant_velocity": column("constant_velocity").mean(),
            "vertex_fall": column("vertex_fall").mean(),
            "patch_fall": column("patch_fall").mean(),
            "rigid_bound": column("rigid").mean(),
            "non_rigid_share": column("non_rigid_energy").sum() / column("target_energy").sum(),
            "non_rigid_share_median": float(np.median(column("non_rigid_energy") / column("target_energy"))),
            "contact_frame_median": float(np.median(contact[contact >= 0])) if (contact >= 0).any() else None,
            "no_contact": int((contact < 0).sum()),
            "models": {},
        }
        # Predicted frame k (0-based) is stored frame condition + k.
        after = np.arange(predict)[None, :] + condition >= np.where(contact < 0, np.inf, contact)[:, None]
        curves = {
            f"{label}, no learning": np.mean([s["frames"][name] for s in stats], axis=0)
            for name, (label, _) in cls.no_learning.items()
        }
        dashed = set(curves)
        for path in checkpoints:
            task = cls.load_from_checkpoint(path, map_location="cpu", weights_only=True)
            window = (task.hparams.condition_frames, task.hparams.predict_frames)
            if window != (condition, predict):
                raise ConfigError(
                    f"{path} was trained on {window[0]} frames in, {window[1]} out; pass "
                    f"task.condition_frames={window[0]} task.predict_frames={window[1]} to diagnose it"
                )
            errors = per_frame_errors(task, datamodule.datasets["test"].with_fields(task.required_fields))
            curves[f"{model_label(task.hparams.model['name'])} ({Path(path).parent.parent.name})"] = errors.mean(0)
            report["models"][path] = {
                "model": task.hparams.model["name"],
                "mean": errors.sum(1).mean(),
                "per_frame_before_contact": errors[~after].mean() if (~after).any() else None,
                "per_frame_after_contact": errors[after].mean() if after.any() else None,
            }
        if figure is not None:
            # Predicted frame k (1-based) is stored frame condition + k - 1.
            title = f"{len(stats)} test sequences: error per predicted frame"
            imsave(figure, error_per_frame(curves, contact - condition + 1, title, dashed))
        return report

    @classmethod
    def diagnosis_text(cls, report: dict) -> str:
        lines = [super().diagnosis_text({k: v for k, v in report.items() if k != "models"})]
        number = lambda value: "-" if value is None else f"{value:.4g}"  # noqa: E731
        for path, errors in report["models"].items():
            lines.append(
                f"{errors['model']:<11} test mean {number(errors['mean'])}; per frame before contact "
                f"{number(errors['per_frame_before_contact'])}, after "
                f"{number(errors['per_frame_after_contact'])}  ({path})"
            )
        return "\n".join(lines)


def test_statistics(datamodule) -> list[dict[str, float]]:
    """sequence_statistics of every test sequence of the data module (prepared and set up here)."""
    datamodule.prepare_data()
    datamodule.setup()
    dataset, params = datamodule.datasets["test"], datamodule.params
    return [
        sequence_statistics(
            dataset.stored_frames(i), datamodule.condition, datamodule.predict, params.h, params.gravity
        )
        for i in range(len(dataset))
    ]


def per_frame_errors(task: TemporalPredictor, dataset, batch_size: int = 16) -> np.ndarray:
    """(sequences, predicted frames): the smooth-L1 sum over each sequence's vertices and
    coordinates, frame by frame, of the task's predictions in eval mode."""
    task.eval()
    rows = []
    with torch.no_grad():
        for start in range(0, len(dataset), batch_size):
            batch = collate_temporal([dataset[i] for i in range(start, min(start + batch_size, len(dataset)))])
            error = F.smooth_l1_loss(task(batch), batch.targets, reduction="none")
            per_frame = error.reshape(len(error), -1, 3).sum(2)  # (vertices, frames)
            rows.append(batch.meshes.vertex_sum(per_frame).numpy())
    return np.concatenate(rows)
