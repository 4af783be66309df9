"""Dense shape correspondence with a Siamese Surface Network (the supplement's metric-learning
study): one backbone embeds both shapes, s_ij = softmax_j ⟨E1_i, E2_j⟩, ĵ(i) = argmax_j s_ij;
and the matchers that need no learning, measured the same way."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np
import torch
from matplotlib.image import imsave

from sn.batch import MeshBatch
from sn.geometry.fields import mesh_fields
from sn.data.correspondence import CorrespondenceBatch, ShapePairs, collate_pairs
from sn.data.shapes import PerturbedShapes, ShapeFiles, StoredShapes, shape_sample
from sn.data.module import parameters
from sn.nn.similarity import correspondence_cross_entropy, most_similar
from sn.geometry.correspondence import (
    aligned_nearest_position_map,
    benchmark_shapes,
    nearest_position_map,
    nearest_signature_map,
)
from sn.geometry.mesh import write_mesh
from sn.geometry.remeshed import first_at_each_vertex
from sn.geometry.spectral import HKSParams, heat_kernel_signature
from sn.render import (
    accuracy_curves,
    correspondence_panels,
    geodesic_error_colours,
    position_colours,
    shape_grid,
    true_map_colours,
)
from sn.errors import ConfigError
from sn.nn import model_label
from sn.tasks.base import Task, TaskData
from sn.tasks.capabilities import Benchmarked, Column, Diagnoses, Exports, NoLearning, PARAMETERS, Reported, term

# The curve of correct correspondences against geodesic error / diameter (Kim et al. 2011).
CURVE_THRESHOLDS = np.linspace(0.0, 0.25, 101)
REPORTED_THRESHOLDS = (0.0, 0.025, 0.05, 0.1)
INPUTS = ("positions", "hks", "positions+hks")


# The two ways to put a geodesic error in units of the target's size: its geodesic diameter (the
# paper's and Kim et al.'s curves) and the square root of its total area (the remeshed FAUST/SCAPE
# benchmarks', whose tables report the mean ×100).
NORMALISATIONS = {"diameter": "geodesic error / diameter", "sqrt_area": "geodesic error / √area"}
SQRT_AREA_TERM = "geodesic_error_sqrt_area"
CURVES = ("curve", "curve_sqrt_area")  # results.json's keys of the curves in the two normalisations


def correct_fractions(error: np.ndarray) -> np.ndarray:
    """The curve of one pair: the fraction of its matches whose error is at most each of CURVE_THRESHOLDS."""
    return (error[:, None] <= CURVE_THRESHOLDS).mean(0)


@dataclass(frozen=True)
class PairErrors:
    """One pair's geodesic errors on the target, one per match the metric runs over (each labelled
    source vertex, or each reference point of a remeshed benchmark), in both normalisations."""

    source_vertices: np.ndarray  # (matches,)
    diameter: np.ndarray  # (matches,) error / the target's geodesic diameter
    sqrt_area: np.ndarray  # (matches,) error / √(the target's area)

    def per_vertex(self, count: int) -> np.ndarray:
        """The error over the diameter at each of `count` source vertices, its first match's (NaN: none)."""
        return first_at_each_vertex(self.source_vertices, self.diameter, count, np.nan, np.float64)


def pair_errors(store, source: int, target: int, labels: np.ndarray, guess: np.ndarray) -> PairErrors:
    """The geodesic distance on the target between the guess for each match's source vertex and its
    true target vertex (`labels`: each source vertex's, -1 where none; the store names the matches)."""
    distances, diameter = store.geodesic_matrix(target)
    rows, truth = store.matches(source, target, labels)
    error = distances[truth, guess[rows]].astype(np.float64)
    return PairErrors(rows, error / diameter, error / store.sqrt_area(target))


def pair_metrics(errors: list[PairErrors]) -> tuple[np.ndarray, dict[str, np.ndarray], np.ndarray]:
    """Per pair: the mean error over the diameter, the terms (fraction correct at REPORTED_THRESHOLDS,
    the AUC up to 0.25 normalised to 1, the mean error over √area), and the curves (pairs, 2,
    thresholds) in the two NORMALISATIONS."""
    curves = np.stack([[correct_fractions(e.diameter), correct_fractions(e.sqrt_area)] for e in errors])
    terms = {f"accuracy_{t:g}": np.array([(e.diameter <= t).mean() for e in errors]) for t in REPORTED_THRESHOLDS}
    terms["auc"] = np.trapezoid(curves[:, 0], CURVE_THRESHOLDS, axis=1) / CURVE_THRESHOLDS[-1]
    terms[SQRT_AREA_TERM] = np.array([e.sqrt_area.mean() for e in errors])
    return np.array([e.diameter.mean() for e in errors]), terms, curves


def curve_records(curves: np.ndarray) -> dict[str, dict]:
    """results.json's curves of correct correspondences, from the mean curves (2, thresholds)."""
    thresholds = CURVE_THRESHOLDS.round(6).tolist()
    return {
        "curve": {"thresholds": thresholds, "correct": curves[0].round(6).tolist()},
        "curve_sqrt_area": {"thresholds": thresholds, "correct": curves[1].round(6).tolist()},
    }


# Matchers that need no learning: how much of a score the test pairs give away.
# {name: (table label, what it does)}.
NO_LEARNING_MATCHERS = {
    "random": ("Random target vertex", "a uniformly random target vertex (the floor)"),
    "nearest_position": ("Nearest position", "the target vertex nearest in R³"),
    "aligned_nearest_position": (
        "Nearest position, rigidly aligned (oracle)",
        "the nearest target vertex after the best rigid motion onto the target (an oracle: fitted to the true matches)",
    ),
    "nearest_hks": (
        "Nearest heat kernel signature",
        "the target vertex of the nearest heat kernel signature (task.hks, on its logarithm): intrinsic, so "
        "unchanged by rigid motions; measured where the task's inputs include the signature",
    ),
}


def no_learning_matchers(datamodule, seed: int = 0) -> dict[str, dict[str, float]]:
    """Each of NO_LEARNING_MATCHERS on the data module's test pairs (after setup), in the
    test's frames (data.test_rotation included): {matcher: {"mean": mean error, term: mean,
    "curve", "curve_sqrt_area": the mean curves over CURVE_THRESHOLDS in the two NORMALISATIONS}},
    means over pairs as results.json reports them."""
    dataset, store = datamodule.datasets["test"], datamodule.store
    rng = np.random.default_rng(seed)
    errors = {name: [] for name in NO_LEARNING_MATCHERS if name != "nearest_hks" or dataset.with_hks}
    for source, target in dataset.pairs:
        source, target = int(source), int(target)
        V1, V2 = dataset.positions(source), dataset.positions(target)
        truth = store.labels(source, target, dataset.tolerance)
        guesses = {
            "random": rng.integers(len(V2), size=len(V1)),
            "nearest_position": nearest_position_map(V1, V2),
            "aligned_nearest_position": aligned_nearest_position_map(V1, V2, truth),
        }
        if dataset.with_hks:
            guesses["nearest_hks"] = nearest_signature_map(store.hks(source), store.hks(target))
        for name, guess in guesses.items():
            errors[name].append(pair_errors(store, source, target, truth, guess))
    found = {}
    for name, pair_error in errors.items():
        metric, terms, curves = pair_metrics(pair_error)
        mean_curves = curves.mean(0).round(6)
        found[name] = {
            "mean": float(metric.mean()),
            **{k: float(v.mean()) for k, v in terms.items()},
            "curve": mean_curves[0].tolist(),
            "curve_sqrt_area": mean_curves[1].tolist(),
        }
    return found


def family_picture(datamodule, family: int = 0) -> np.ndarray:
    """One family's shapes as stored (after setup), a row per subject and a column per pose, each
    coloured by where its vertices lie on the family's first shape: the same colour is the same
    material point, so the ground truth reads across subjects and poses."""
    store = datamodule.store
    shapes = [k for k in range(len(store)) if store.family(k) == family]
    points = [store.source_points(k, on=shapes[0]) for k in shapes]
    colours = np.split(position_colours(np.concatenate(points)), np.cumsum([len(p) for p in points])[:-1])
    subjects = sorted({store.subject(k) for k in shapes})
    test = set(datamodule.split_shapes()["test"].tolist())
    rows = [[(*store.mesh(k), c) for k, c in zip(shapes, colours) if store.subject(k) == s] for s in subjects]
    tested = {store.subject(k) for k in shapes if k in test}
    labels = [f"subject {s - subjects[0]}{' (test)' if s in tested else ''}" for s in subjects]
    name = datamodule.shape_set().family_names[family]
    return shape_grid(
        rows,
        labels,
        [f"pose {p}" for p in range(max(len(r) for r in rows))],
        f"{name}: subjects (rows) in poses (columns), coloured by material point",
    )


# Shapes of each split that sn.diagnose --figure shows of a remeshed benchmark.
PICTURED_BENCHMARK_SHAPES = 5


def benchmark_picture(datamodule) -> np.ndarray:
    """A remeshed benchmark's first shapes of each split (after setup), a row per split, each
    coloured through its reference points by where they lie on the first training shape: one
    colour is one reference point, grey a vertex at none, so a wrong .vts shows as a wrong hue."""
    store, splits = datamodule.store, datamodule.split_shapes()
    names, first = datamodule.shape_set().names, int(splits["train"][0])
    colours = position_colours(store.mesh(first)[0])
    rows, spans = [], []
    for split in ("train", "test"):
        shapes = [int(k) for k in splits[split][:PICTURED_BENCHMARK_SHAPES]]
        rows.append([(*store.mesh(k), true_map_colours(colours, store.labels(k, first, 0.0))) for k in shapes])
        spans.append(f"{names[shapes[0]]} to {names[shapes[-1]]}")
    return shape_grid(
        rows,
        ["training", "test"],
        [],
        f"{Path(datamodule.remeshed).name}: training shapes {spans[0]} (top), test shapes {spans[1]} (bottom),\n"
        "coloured through their reference points by where these lie on the first (grey: at none)",
    )


@runtime_checkable
class ShapePairData(TaskData, Protocol):
    """What the correspondence task reads of its data module."""

    datasets: dict[str, ShapePairs]
    store: StoredShapes | PerturbedShapes  # the shapes, their labels and test geodesics (perturbed: sn.evaluate)
    holdout: str
    test_rotation: str
    remeshed: str | None  # a remeshed benchmark's folder, or None

    def split_shapes(self) -> dict[str, np.ndarray]: ...

    def shape_set(self) -> ShapeFiles: ...


class SiameseCorrespondence(Task, Exports, NoLearning, Reported, Diagnoses, Benchmarked):
    """Embeddings of `features` channels per vertex from its `inputs` (vertex positions, the
    paper's; a heat kernel signature of `hks` parameters; or both); per pair, the cross-entropy of
    s_ij against the labelled matches, averaged over the labelled source vertices. Tested by the
    geodesic error of ĵ on the target, over the target's diameter."""

    data_interface = ShapePairData

    name = "correspondence"
    metric = "mean geodesic error / target diameter, per pair"
    report_columns = (
        PARAMETERS,
        Column("Accuracy at 0.05", term("accuracy_0.05"), 3),
        Column("AUC to 0.25", term("auc"), 3),
        Column("Mean geodesic error / diameter", lambda r: r["test"]["mean"], 4),
        # The remeshed benchmarks' tables' number (×100); runs before it show "-".
        Column("Mean geodesic error / √area ×100", term(SQRT_AREA_TERM, scale=100), 2),
    )
    no_learning = NO_LEARNING_MATCHERS
    conditional_no_learning = frozenset({"nearest_hks"})  # measured by runs with the signature as input
    bench_batch = (2, 5000)  # one pair of whole shapes

    @classmethod
    def no_learning_results(cls, datamodule) -> dict[str, dict]:
        found = {}
        for name, values in no_learning_matchers(datamodule).items():
            terms = {k: {"mean": v} for k, v in values.items() if k not in ("mean", *CURVES)}
            curves = {key: {"thresholds": CURVE_THRESHOLDS.tolist(), "correct": values[key]} for key in CURVES}
            found[name] = {"params": 0, "test": {"mean": values["mean"], "terms": terms, **curves}}
        return found

    @classmethod
    def report_figure(cls, runs) -> np.ndarray | None:
        """The curves of correct correspondences of every model (mean over seeds) on one plot per
        normalisation that the runs recorded (side by side: over the diameter, over √area), with
        the position-only matchers dashed when the runs share their test data."""
        panels = []
        for key, normalisation in zip(CURVES, NORMALISATIONS.values()):
            lines, thresholds = {}, None
            for model, results in runs.results().items():
                recorded = [r["test"][key] for r in results if r["test"].get(key)]
                if recorded:
                    thresholds = np.array(recorded[0]["thresholds"])
                    lines[model_label(model)] = np.mean([np.array(curve["correct"]) for curve in recorded], axis=0)
            if not lines:
                continue
            baselines = {
                NO_LEARNING_MATCHERS[name][0]: np.array(results["test"][key]["correct"])
                for name, results in runs.no_learning().items()
                if name != "random" and key in results["test"]
            }
            panels.append(
                accuracy_curves(
                    thresholds,
                    {**lines, **baselines},
                    "correct correspondences, test pairs",
                    dashed=set(baselines),
                    normalisation=normalisation,
                )
            )
        return np.concatenate(panels, axis=1) if panels else None

    @classmethod
    def diagnose(cls, datamodule, checkpoints: list[str], figure: str | None) -> dict:
        """The no-learning matchers on the configured test pairs; with `figure`, a picture of the
        first family's subjects and poses written there."""
        if checkpoints:
            raise ConfigError(
                "sn.diagnose task=correspondence takes no --checkpoint: evaluate a run with "
                "python -m sn.predict <run> --test"
            )
        datamodule.prepare_data()
        datamodule.setup()
        if figure is not None:
            imsave(figure, family_picture(datamodule) if datamodule.remeshed is None else benchmark_picture(datamodule))
        return {
            "test_pairs": len(datamodule.datasets["test"]),
            "holdout": datamodule.holdout,
            "test_rotation": datamodule.test_rotation,
            "matchers": no_learning_matchers(datamodule),
        }

    @classmethod
    def diagnosis_text(cls, report: dict) -> str:
        """The no-learning matchers as a Markdown table with results.json's metrics."""
        terms = [f"accuracy_{t:g}" for t in REPORTED_THRESHOLDS] + ["auc"]
        lines = [
            f"{report['test_pairs']} test pairs, holdout={report['holdout']}, test_rotation={report['test_rotation']}",
            "",
            "| matcher | " + " | ".join(terms) + " | mean error / diameter | mean error / √area ×100 |",
            "|---" * (len(terms) + 3) + "|",
        ]
        for name, values in report["matchers"].items():
            cells = " | ".join(f"{values[t]:.3f}" for t in terms)
            lines.append(f"| {name} | {cells} | {values['mean']:.4f} | {100 * values[SQRT_AREA_TERM]:.2f} |")
        lines += ["", *(f"{name}: {what}" for name, (_, what) in NO_LEARNING_MATCHERS.items())]
        return "\n".join(lines)

    @classmethod
    def bench_meshes(cls, count: int, vertices: int) -> list[tuple[np.ndarray, np.ndarray]]:
        """Whole benchmark shapes (in turn), each remeshed on its own to about `vertices`, paired in
        order, as the task's shapes are."""
        return benchmark_shapes(count, vertices)

    def __init__(
        self,
        features: int,
        chunk: int,
        model: Mapping,
        optimizer: Mapping,
        schedule: Mapping,
        pictured_pairs: int,
        inputs: str = "positions",
        hks: Mapping | None = None,
    ):
        super().__init__(model, optimizer, schedule)
        if features < 1 or chunk < 1:
            raise ConfigError(f"task.features and task.chunk must be positive, got {features} and {chunk}")
        if pictured_pairs < 0:
            raise ConfigError(f"task.pictured_pairs must be >= 0, got {pictured_pairs}")
        if inputs not in INPUTS:
            raise ConfigError(f"task.inputs={inputs!r}: choose one of {', '.join(INPUTS)}")
        self.hks_params = parameters(HKSParams, hks, "task.hks") if "hks" in inputs else None
        channels = (3 if "positions" in inputs else 0) + (self.hks_params.times if self.hks_params else 0)
        self.backbone = self.build_backbone(channels, features)
        self._test_curves: list[torch.Tensor] = []
        self._curves: np.ndarray | None = None  # the test's mean curves (2, thresholds)

    @property
    def required_inputs(self) -> dict:
        return {} if self.hks_params is None else {"hks": self.hks_params}

    def inputs(self, batch: CorrespondenceBatch) -> torch.Tensor:
        """Each vertex's input features, as task.inputs names them."""
        if self.hks_params is None:
            return batch.positions
        if batch.hks is None:
            raise ValueError("task.inputs uses the heat kernel signature, but the batch has none")
        return batch.hks if self.hparams.inputs == "hks" else torch.cat([batch.positions, batch.hks], 1)

    def embed(self, batch: CorrespondenceBatch) -> list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
        """Per pair: (E1, E2, labels), both shapes embedded in one pass over the packed batch."""
        E = self.backbone(self.inputs(batch), batch.meshes)
        return [(E[source], E[target], batch.labels[labels]) for source, target, labels in batch.pair_parts()]

    def loss(self, batch: CorrespondenceBatch) -> torch.Tensor:
        chunk = self.hparams.chunk
        return torch.stack(
            [correspondence_cross_entropy(E1, E2, labels, chunk) for E1, E2, labels in self.embed(batch)]
        )

    def predict(self, batch: CorrespondenceBatch) -> list[torch.Tensor]:
        """ĵ for every source vertex of each pair (no refinement, as in the paper)."""
        return [most_similar(E1, E2, self.hparams.chunk) for E1, E2, _ in self.embed(batch)]

    def geodesic_errors(
        self, batch: CorrespondenceBatch, predicted: list[torch.Tensor], store=None
    ) -> list[PairErrors]:
        """Per pair: the geodesic error on the target of ĵ at each of its matches (the labelled
        source vertices, or a remeshed benchmark's reference points), from the shapes' store (by
        default the trainer's data module's)."""
        store = self.data.store if store is None else store
        return [
            pair_errors(store, source, target, batch.labels[rows].cpu().numpy(), guess.cpu().numpy())
            for (source, target), (_, _, rows), guess in zip(batch.shapes, batch.pair_parts(), predicted)
        ]

    def evaluate(self, batch: CorrespondenceBatch) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        metric, terms, _ = self._evaluate(batch)
        return metric, terms

    def _evaluate(self, batch):
        metric, terms, curves = pair_metrics(self.geodesic_errors(batch, self.predict(batch)))
        as_tensor = lambda values: torch.tensor(values, dtype=torch.float32, device=self.device)  # noqa: E731
        return as_tensor(metric), {k: as_tensor(v) for k, v in terms.items()}, as_tensor(curves)

    def validation_values(self, batch: CorrespondenceBatch) -> torch.Tensor:
        # Validation pairs are training shapes, which have no stored geodesics: it reports the loss.
        return self.loss(batch)

    def on_test_epoch_start(self) -> None:
        super().on_test_epoch_start()
        self._test_curves = []

    def test_step(self, batch, batch_idx: int) -> None:
        metric, terms, curves = self._evaluate(batch)
        self.record_test(metric, terms)
        self._test_curves.append(curves)

    def on_test_epoch_end(self) -> None:
        super().on_test_epoch_end()
        # The mean over test pairs (of every rank) of each pair's fraction of correct correspondences.
        curves = self.gather_samples(torch.cat(self._test_curves))
        self._curves = mean = curves.mean(0).cpu().numpy()
        self.log_images(
            lambda: {
                "test_curve": accuracy_curves(
                    CURVE_THRESHOLDS,
                    {self.backbone.name: mean[0]},
                    f"{len(curves)} test pairs, step {self.global_step}",
                )
            }
        )

    def test_report(self, logged: Mapping[str, float]) -> dict:
        return {
            **super().test_report(logged),
            **curve_records(self._curves),
        }

    @property
    def gemm_rows(self) -> int:
        return self.hparams.chunk

    def gemm_work(self, batch: CorrespondenceBatch) -> list[tuple[int, int, int]]:
        """Each pair's logits E1 E2ᵀ over its labelled rows; the bench adds the two products of
        their gradient, which the loss computes in its forward pass."""
        labelled = [int((batch.labels[rows] >= 0).sum()) for _, _, rows in batch.pair_parts()]
        counts = batch.meshes.vertex_counts
        return [(n, self.hparams.features, counts[2 * p + 1]) for p, n in enumerate(labelled)]

    def random_batch(self, meshes: MeshBatch) -> CorrespondenceBatch:
        counts = meshes.vertex_counts
        if len(counts) % 2:
            raise ValueError("a correspondence batch pairs meshes: give an even number")
        labels = torch.cat([torch.randint(counts[2 * p + 1], (counts[2 * p],)) for p in range(len(counts) // 2)])
        hks = None if self.hks_params is None else torch.rand(meshes.num_vertices, self.hks_params.times)
        return CorrespondenceBatch(
            meshes=meshes,
            positions=torch.randn(meshes.num_vertices, 3),
            labels=labels,
            shapes=tuple((2 * p, 2 * p + 1) for p in range(len(counts) // 2)),
            hks=hks,
        )

    def sample_from_meshes(self, meshes, fields) -> dict:
        """A pair of the user's meshes, source then target, without ground truth."""
        if len(meshes) != 2:
            raise ConfigError(f"the correspondence task takes two mesh files (source, target), got {len(meshes)}")
        signature = lambda V, F: None if self.hks_params is None else heat_kernel_signature(V, F, self.hks_params)  # noqa: E731
        shape = lambda V, F: shape_sample(V, F, mesh_fields(V, F, fields), signature(V, F))  # noqa: E731
        return {
            "source": shape(*meshes[0]),
            "target": shape(*meshes[1]),
            "labels": np.full(len(meshes[0][0]), -1),
            "shapes": (-1, -1),
        }

    def export(self, sample: dict, folder: Path, datamodule=None) -> list[Path]:
        """The target with its colour map, the source with it transferred through ĵ, and, with
        ground truth, the source through the true map and its geodesic error heat map."""
        batch = collate_pairs([sample]).to(self.device)
        with torch.no_grad():
            guess = self.predict(batch)[0].cpu().numpy()
        (V1, F1), (V2, F2) = ((s["positions"], s["faces"]) for s in (sample["source"], sample["target"]))
        colours, truth = position_colours(V2), sample["labels"]
        paths = [
            write_mesh(folder / "target_colour_map.ply", V2, F2, colours),
            write_mesh(folder / "source_predicted_map.ply", V1, F1, colours[guess]),
        ]
        if (truth >= 0).any():
            paths.append(write_mesh(folder / "source_true_map.ply", V1, F1, true_map_colours(colours, truth)))
            error = self.geodesic_errors(batch, [torch.from_numpy(guess)], datamodule.store)[0].per_vertex(len(V1))
            paths.append(write_mesh(folder / "source_geodesic_error.ply", V1, F1, geodesic_error_colours(error, truth)))
        return paths

    def validation_meshes(self) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """The first pictured test pair's source, coloured by the target's colour map through ĵ."""
        pictured = self.first_pictured_test_sample(self.hparams.pictured_pairs)
        if pictured is None:
            return {}
        index, sample = pictured
        with torch.no_grad():
            guess = self.predict(collate_pairs([sample]).to(self.device))[0].cpu().numpy()
        source, target = sample["source"], sample["target"]
        return {
            f"test_pair_{index}_source": (
                source["positions"],
                source["faces"],
                position_colours(target["positions"])[guess],
            )
        }

    def validation_images(self) -> dict[str, np.ndarray]:
        """The first `pictured_pairs` test pairs (spread over the test set): the colour map of each
        target transferred to its source through ĵ and through the truth, the geodesic error heat
        map, and their curve of correct correspondences."""
        dataset, indices = self.pictured_test_samples(self.hparams.pictured_pairs)
        if not len(indices):
            return {}
        batch = collate_pairs([dataset[i] for i in indices]).to(self.device)
        with torch.no_grad():
            predicted = self.predict(batch)
        errors = self.geodesic_errors(batch, predicted)
        images, curves = {}, {}
        parts = batch.meshes.mesh_parts()
        V = batch.positions.cpu().numpy()
        for p, (index, guess, error) in enumerate(zip(indices, predicted, errors)):
            (rows1, F1), (rows2, F2) = parts[2 * p], parts[2 * p + 1]
            source, target = batch.shapes[p]
            truth = batch.labels[batch.pair_parts()[p][2]].cpu().numpy()
            images[f"test_pair_{index}"] = correspondence_panels(
                (V[rows1], F1.cpu().numpy()),
                (V[rows2], F2.cpu().numpy()),
                guess.cpu().numpy(),
                truth,
                error.per_vertex(len(truth)),
                f"test pair {index}: shape {source} to shape {target}, step {self.global_step}, "
                f"mean error {error.diameter.mean():.3f}",
            )
            curves[f"pair {index}"] = correct_fractions(error.diameter)
        images["test_pairs_curve"] = accuracy_curves(
            CURVE_THRESHOLDS, curves, f"{self.backbone.name}, step {self.global_step}"
        )
        return images
