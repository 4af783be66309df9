"""Shape classification: a Surface Network over the whole mesh, mean-pooled over its real vertices,
then a linear head over the classes; trained on the cross-entropy, tested by accuracy."""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np
import torch
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from torch import nn
from torch.nn import functional as F

from sn.batch import MeshBatch
from sn.data.classification import ClassificationBatch, LabelledShapes, collate_shapes
from sn.geometry.fields import mesh_fields
from sn.data.shapes import ShapeStore, shape_sample
from sn.errors import ConfigError
from sn.geometry.correspondence import benchmark_shapes
from sn.geometry.mesh import mean_edge_length, normalise, write_mesh
from sn.nn import model_label
from sn.nn.fused import widened_linear
from sn.render import ERROR_COLOURS
from sn.tasks.base import Task, TaskData
from sn.tasks.capabilities import Benchmarked, Column, Diagnoses, Exports, NoLearning, PARAMETERS, Reported, term

# Bins of the no-learning descriptor: the histogram of vertex distances to the centroid, over
# their mean (a shape's D1 distribution, Osada et al. 2002, made scale-free).
DESCRIPTOR_BINS = 32
DESCRIPTOR_RANGE = 3.0


def distance_histogram(V: np.ndarray) -> np.ndarray:
    """The scale-free D1 descriptor of a shape: the histogram of its vertices' distances to their
    centroid, over the mean distance, normalised to sum 1. It is invariant to rigid motions and
    uniform scale, and needs no learning."""
    distance = np.linalg.norm(V - V.mean(0), axis=1)
    counts, _ = np.histogram(distance / distance.mean(), bins=DESCRIPTOR_BINS, range=(0, DESCRIPTOR_RANGE))
    return counts / max(counts.sum(), 1)


def nearest_descriptor_labels(train: list[np.ndarray], train_labels: np.ndarray, test: list[np.ndarray]) -> np.ndarray:
    """Each test shape's label: that of the training shape nearest in D1 descriptor (L1)."""
    A, B = np.stack([distance_histogram(V) for V in train]), np.stack([distance_histogram(V) for V in test])
    return train_labels[np.abs(B[:, None] - A[None]).sum(2).argmin(1)]


def confusion_matrix(truth: np.ndarray, guess: np.ndarray, classes: int) -> np.ndarray:
    """(classes, classes) counts: row the true class, column the predicted one."""
    return np.bincount(truth * classes + guess, minlength=classes * classes).reshape(classes, classes)


def confusion_figure(matrices: dict[str, np.ndarray], class_names: list[str], title: str) -> np.ndarray:
    """One confusion matrix per model side by side (each row normalised to the fraction of that
    class's test shapes), with each panel's accuracy, as RGB (H, W, 3) uint8."""
    count = len(matrices)
    fig = Figure(figsize=(2.2 + 2.6 * count, 3.4), dpi=100)
    canvas = FigureCanvasAgg(fig)
    for k, (label, matrix) in enumerate(matrices.items()):
        ax = fig.add_subplot(1, count, k + 1)
        rates = matrix / np.maximum(matrix.sum(1, keepdims=True), 1)
        image = ax.imshow(rates, vmin=0, vmax=1, cmap="Blues")
        accuracy = np.trace(matrix) / max(matrix.sum(), 1)
        ax.set_title(f"{label}\naccuracy {accuracy:.2f}", fontsize=8)
        ticks = np.arange(len(class_names))
        ax.set_xticks(ticks, class_names, rotation=90, fontsize=6)
        ax.set_yticks(ticks, class_names if k == 0 else [""] * len(ticks), fontsize=6)
        ax.set_xlabel("predicted", fontsize=7)
        if k == 0:
            ax.set_ylabel("true", fontsize=7)
        for (row, column), shapes in np.ndenumerate(matrix):
            if shapes:
                ax.text(
                    column,
                    row,
                    str(shapes),
                    ha="center",
                    va="center",
                    fontsize=5,
                    color="white" if rates[row, column] > 0.5 else "black",
                )
    fig.subplots_adjust(top=0.8, bottom=0.24, left=0.12, right=0.9, wspace=0.15)
    fig.colorbar(image, ax=fig.axes, fraction=0.02, pad=0.02).ax.tick_params(labelsize=6)
    fig.suptitle(title, fontsize=9)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()


@runtime_checkable
class LabelledShapeData(TaskData, Protocol):
    """What the classification task reads of its data module."""

    datasets: dict[str, LabelledShapes]
    store: ShapeStore
    class_names: list[str]  # the label of class k is class_names[k]


class ShapeClassifier(Task, Exports, NoLearning, Reported, Diagnoses, Benchmarked):
    """Per vertex, a backbone over the positions (the paper's input); its features averaged over
    each mesh's real vertices; a linear map to one logit per class."""

    data_interface = LabelledShapeData

    name = "classification"
    metric = "cross-entropy per shape (nats)"
    report_columns = (
        PARAMETERS,
        Column("Accuracy", term("correct"), 3),
        Column("Cross-entropy (nats)", lambda r: r["test"]["mean"], 3),
    )
    no_learning = {
        "chance": ("Chance", "a uniformly random class: accuracy 1 / classes, cross-entropy log(classes)"),
        "nearest_descriptor": (
            "Nearest D1 descriptor",
            "the class of the training shape nearest in the histogram of vertex distances to the centroid (scale-free)",
        ),
    }
    bench_batch = (8, 1000)

    def __init__(self, classes: Sequence[str], features: int, model: Mapping, optimizer: Mapping, schedule: Mapping):
        super().__init__(model, optimizer, schedule)
        if len(classes) < 2 or features < 1:
            raise ConfigError(
                f"task.classes={list(classes)} must name at least 2 classes and task.features={features} "
                "must be positive"
            )
        self.class_names = list(classes)
        self.backbone = self.build_backbone(3, features)
        self.head = nn.Linear(features, len(classes))

    def forward(self, batch: ClassificationBatch) -> torch.Tensor:
        """Logits (shapes, classes), in float32 under mixed precision too (the cross-entropy's log-sum-exp)."""
        return widened_linear(self.head, batch.meshes.vertex_mean(self.backbone(batch.positions, batch.meshes)))

    def loss(self, batch: ClassificationBatch) -> torch.Tensor:
        return F.cross_entropy(self(batch), batch.labels, reduction="none")

    def evaluate(self, batch: ClassificationBatch) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        logits = self(batch)
        correct = (logits.argmax(1) == batch.labels).double()
        return F.cross_entropy(logits, batch.labels, reduction="none"), {"correct": correct}

    def random_batch(self, meshes: MeshBatch) -> ClassificationBatch:
        return ClassificationBatch(
            meshes=meshes,
            positions=torch.randn(meshes.num_vertices, 3),
            labels=torch.randint(len(self.class_names), (meshes.num_meshes,)),
            shapes=tuple(range(meshes.num_meshes)),
        )

    def test_guesses(self, datamodule) -> tuple[np.ndarray, np.ndarray]:
        """(true labels, predicted labels) of the data module's test shapes (after setup)."""
        dataset = datamodule.datasets["test"]
        guesses = []
        with torch.no_grad():
            for start in range(0, len(dataset), 16):
                batch = collate_shapes([dataset[i] for i in range(start, min(start + 16, len(dataset)))])
                guesses.append(self(batch.to(self.device)).argmax(1).cpu().numpy())
        return dataset.labels(), np.concatenate(guesses)

    def validation_images(self) -> dict[str, np.ndarray]:
        """The confusion matrix on the test shapes."""
        datamodule = self.trainer.datamodule
        truth, guess = self.test_guesses(datamodule)
        matrix = confusion_matrix(truth, guess, len(self.class_names))
        return {
            "test_confusion": confusion_figure(
                {model_label(self.hparams.model["name"]): matrix},
                self.class_names,
                f"test shapes, step {self.global_step}",
            )
        }

    def validation_meshes(self) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """The first test shape, coloured by the probability the model gives its true class
        (green 1, red 0)."""
        pictured = self.first_pictured_test_sample(1)
        if pictured is None:
            return {}
        index, sample = pictured
        with torch.no_grad():
            probability = torch.softmax(self(collate_shapes([sample]).to(self.device)), 1)[0, sample["label"]].item()
        colours = np.repeat(np.asarray(ERROR_COLOURS(1 - probability))[None, :3], len(sample["positions"]), axis=0)
        return {f"test_shape_{index}": (sample["positions"], sample["faces"], colours)}

    def sample_from_meshes(self, meshes, fields) -> dict:
        """A user's mesh, centred and scaled to the unit bounding-box diagonal as the sources are."""
        if len(meshes) != 1:
            raise ConfigError(f"the classification task takes one mesh file, got {len(meshes)}")
        V, faces = meshes[0]
        V = normalise(np.asarray(V, dtype=np.float64), faces)
        return {**shape_sample(V, faces, mesh_fields(V, faces, fields)), "label": -1, "shape": -1}

    def input_measures(self, sample: dict) -> dict[str, float]:
        """The mean edge length at unit diagonal: |Δ| grows as 1/h² and |D| as 1/h, so a mesh much
        finer or coarser than the training shapes feeds the fields values they never saw."""
        return {"mean edge length (unit diagonal)": mean_edge_length(sample["positions"], sample["faces"])}

    def export(self, sample: dict, folder: Path, datamodule) -> list[Path]:
        """`prediction.json`: the classes by probability; the mesh as given."""
        with torch.no_grad():
            probabilities = torch.softmax(self(collate_shapes([sample]).to(self.device)), 1)[0].cpu().numpy()
        names = self.class_names
        order = np.argsort(-probabilities)
        prediction = {
            "class": names[order[0]],
            "probability": float(probabilities[order[0]]),
            "probabilities": {names[k]: round(float(probabilities[k]), 6) for k in order},
        }
        if sample["label"] >= 0:
            prediction["true_class"] = names[sample["label"]]
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "prediction.json").write_text(json.dumps(prediction, indent=1) + "\n")
        return [folder / "prediction.json", write_mesh(folder / "mesh.ply", sample["positions"], sample["faces"])]

    @classmethod
    def no_learning_results(cls, datamodule) -> dict[str, dict]:
        classes = len(datamodule.class_names)
        train, test = datamodule.datasets["train"], datamodule.datasets["test"]
        store = datamodule.store
        guess = nearest_descriptor_labels(
            [store.mesh(int(k))[0] for k in train.shapes], train.labels(), [store.mesh(int(k))[0] for k in test.shapes]
        )
        chance = {"mean": math.log(classes), "terms": {"correct": {"mean": 1 / classes}}}
        return {
            "chance": {"params": 0, "test": chance},
            "nearest_descriptor": {
                "params": 0,
                "test": {"mean": "-", "terms": {"correct": {"mean": float((guess == test.labels()).mean())}}},
            },
        }

    @classmethod
    def report_figure(cls, runs) -> np.ndarray | None:
        """The test confusion matrix of each model's first seed, side by side."""
        matrices, names = {}, None
        for model, task, datamodule in runs.models():
            truth, guess = task.eval().test_guesses(datamodule)
            matrices[model_label(model)] = confusion_matrix(truth, guess, len(datamodule.class_names))
            names = datamodule.class_names
        if not matrices:
            return None
        return confusion_figure(matrices, names, "test shapes: true class (rows) against predicted")

    @classmethod
    def diagnose(cls, datamodule, checkpoints: list[str], figure: str | None) -> dict:
        """The classifiers that need no learning, on the configured test shapes."""
        if checkpoints or figure:
            raise ConfigError(
                "sn.diagnose task=classification takes no --checkpoint or --figure: evaluate a run "
                "with python -m sn.predict <run> --test"
            )
        datamodule.prepare_data()
        datamodule.setup()
        found = cls.no_learning_results(datamodule)
        return {
            "classes": len(datamodule.class_names),
            "test_shapes": len(datamodule.datasets["test"]),
            **{f"{name}_accuracy": results["test"]["terms"]["correct"]["mean"] for name, results in found.items()},
        }

    @classmethod
    def bench_meshes(cls, count: int, vertices: int) -> list[tuple[np.ndarray, np.ndarray]]:
        return benchmark_shapes(count, vertices)
