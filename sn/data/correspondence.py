"""Shape pairs for dense correspondence: pairs, as indices, of the generated shapes of
sn.data.shapes (or of MPI-FAUST registrations), with labels from their shared locations."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from sn.batch import MeshBatch, TensorFields
from sn.data.cache import read_store
from sn.data.collate import pack_meshes
from sn.data.generation import sample_seeds
from sn.data.module import MeshDataModule, parameters
from sn.data.remeshed import ReferencedShapeStore, RemeshedBenchmark
from sn.data.shapes import (
    FORMAT_VERSION,
    PerturbedShapes,
    ShapeParams,
    ShapeSet,
    ShapeStore,
    StoredShapes,
    TurnedShapes,
    generated_shape_set,
)
from sn.data.sources import prepared_sources
from sn.errors import ConfigError
from sn.geometry.correspondence import (
    AXES,
    ROTATIONS,
    PoseParams,
    edge_distortion,
    random_rotation,
)
from sn.geometry.mesh import MeshError, load_mesh
from sn.geometry.remeshed import REMESHED_KEY
from sn.geometry.sources import CGAL_ARCHIVE
from sn.geometry.spectral import HKSParams
from sn.geometry.subjects import SubjectParams, area_distortion

FAUST_KEY = "data.faust"
FAUST_SHAPES = 100
FAUST_POSES = 10  # tr_reg_<10 s + p>: subject s in pose p
HOLDOUTS = ("subjects", "poses", "shapes")
INPUT_FEATURES = ("hks",)


@dataclass
class CorrespondenceBatch(TensorFields):
    """Pairs packed into one graph: pair p is mesh 2p (its source) and mesh 2p + 1 (its target).
    `labels` gives each source vertex its target vertex, counted within the target (-1: none).
    `hks` holds each vertex's heat kernel signature when the task asked for it."""

    meshes: MeshBatch
    positions: torch.Tensor  # (N, 3)
    labels: torch.Tensor  # (source vertices of all pairs,)
    shapes: tuple[tuple[int, int], ...]  # (source, target) shape indices of each pair
    hks: torch.Tensor | None = None  # (N, times)

    def __len__(self) -> int:
        return len(self.shapes)

    def pair_parts(self) -> list[tuple[slice, slice, slice]]:
        """Per pair: its source rows and target rows of the packed vertices, and its slice of labels."""
        counts, parts, row, label = self.meshes.vertex_counts, [], 0, 0
        for p in range(len(self)):
            n1, n2 = counts[2 * p], counts[2 * p + 1]
            parts.append((slice(row, row + n1), slice(row + n1, row + n1 + n2), slice(label, label + n1)))
            row, label = row + n1 + n2, label + n1
        return parts


class ShapePairs(TurnedShapes, Dataset):
    """Ordered pairs (source, target) of stored shapes, with labels computed when read; each shape
    turned as TurnedShapes says."""

    def __init__(
        self,
        store: StoredShapes | PerturbedShapes,
        pairs: np.ndarray,
        tolerance: float,
        fields=(),
        rotation: str = "none",
        up_axis: str = "y",
        fixed_rotations: dict[int, np.ndarray] | None = None,
        hks: bool = False,
    ):
        super().__init__(store, fields, rotation, up_axis, fixed_rotations)
        self.pairs, self.tolerance = np.asarray(pairs, dtype=np.int64), tolerance
        self.with_hks = hks

    def __len__(self) -> int:
        return len(self.pairs)

    def shape(self, k: int, mesh: tuple[np.ndarray, np.ndarray] | None = None) -> dict:
        return self.turned_shape(k, mesh, self.with_hks)

    def __getitem__(self, item: int) -> dict:
        source, target = map(int, self.pairs[item])
        target_mesh = self.store.mesh(target)
        return {
            "source": self.shape(source),
            "target": self.shape(target, target_mesh),
            "labels": self.store.labels(source, target, self.tolerance, target_mesh),
            "shapes": (source, target),
        }

    def labelled_fraction(self) -> float:
        """The fraction of source vertices with a label, over all pairs."""
        labelled = total = 0
        for source, target in self.pairs:
            labels = self.store.labels(int(source), int(target), self.tolerance)
            labelled, total = labelled + int((labels >= 0).sum()), total + len(labels)
        return labelled / max(total, 1)


def collate_pairs(samples: list[dict]) -> CorrespondenceBatch:
    shapes = [shape for s in samples for shape in (s["source"], s["target"])]
    meshes = pack_meshes(
        [s["faces"] for s in shapes], [len(s["positions"]) for s in shapes], [s["fields"] for s in shapes]
    )
    hks = torch.from_numpy(np.concatenate([s["hks"] for s in shapes])) if "hks" in shapes[0] else None
    positions = torch.from_numpy(np.concatenate([s["positions"] for s in shapes]))
    return CorrespondenceBatch(
        meshes=meshes,
        positions=positions,
        labels=torch.from_numpy(np.concatenate([s["labels"] for s in samples])),
        shapes=tuple(s["shapes"] for s in samples),
        hks=hks,
    )


def family_pairs(family: np.ndarray, shapes: np.ndarray) -> np.ndarray:
    """All ordered pairs (a, b), a ≠ b, of the given shapes within one family, (P, 2)."""
    shapes = np.asarray(shapes)
    a, b = np.meshgrid(shapes, shapes, indexing="ij")
    keep = (a != b) & (family[a] == family[b])
    return np.stack([a[keep], b[keep]], axis=1)


def faust_registrations(folder: str | Path) -> list[np.ndarray]:
    """The 100 registrations `training/registrations/tr_reg_000.ply` ... `tr_reg_099.ply` of an
    MPI-FAUST folder (vertices only; the faces are the template's, checked to be shared)."""
    folder = Path(folder)
    directory = folder / "training" / "registrations"
    if not directory.is_dir():
        raise MeshError(
            f"{FAUST_KEY}={folder}: no training/registrations folder; point {FAUST_KEY} at the "
            "MPI-FAUST folder that holds training/registrations/tr_reg_000.ply"
        )
    paths = [directory / f"tr_reg_{k:03d}.ply" for k in range(FAUST_SHAPES)]
    missing = [p.name for p in paths if not p.is_file()]
    if missing:
        raise MeshError(
            f"{FAUST_KEY}={folder}: {len(missing)} of the {FAUST_SHAPES} registrations are missing "
            f"(first: {directory / missing[0]})"
        )
    return paths


def _check_generated(shapes, holdout: str, subjects: int, test_subjects: int, poses: int, test_poses: int, test_shapes):
    if not shapes:
        raise ConfigError("data.shapes must name at least one mesh")
    if holdout == "subjects":
        _check_split("subjects", subjects, test_subjects, poses, "data.poses")
    if holdout == "poses":
        _check_split("poses", poses, test_poses, subjects, "data.subjects")
    if holdout == "shapes" and (not test_shapes or not set(test_shapes) < set(shapes)):
        raise ConfigError(
            f"data.holdout=shapes needs data.test_shapes, a proper subset of data.shapes "
            f"{list(shapes)}; got {list(test_shapes)}"
        )


def _check_faust(holdout: str, faust_train: int, test_poses: int) -> None:
    if not 2 <= faust_train <= FAUST_SHAPES - 2:
        raise ConfigError(f"data.faust_train={faust_train} must leave at least two shapes on each side")
    if holdout == "subjects" and faust_train % FAUST_POSES:
        raise ConfigError(
            f"data.faust_train={faust_train} with data.holdout=subjects would split subject "
            f"{faust_train // FAUST_POSES} between training and test; give a multiple of "
            f"{FAUST_POSES} (the paper's: 80)"
        )
    if holdout == "shapes":
        raise ConfigError(
            f"data.holdout=shapes with {FAUST_KEY}: MPI-FAUST is one shape family; hold out subjects or poses"
        )
    if holdout == "poses":
        _check_split("poses", FAUST_POSES, test_poses, FAUST_SHAPES // FAUST_POSES, None)


def _augment_rotation(augment) -> str:
    """data.augment's one key, rotation, checked."""
    if augment is not None and not isinstance(augment, Mapping):
        raise ConfigError(
            f"data.augment={augment!r}: it is a group of keys; set data.augment.rotation=so3 (or vertical, none)"
        )
    augment = dict(augment or {})
    unknown = set(augment) - {"rotation"}
    if unknown:
        raise ConfigError(f"data.augment: unknown keys {sorted(unknown)}; the only one is rotation")
    rotation = augment.get("rotation", "none")
    _check_rotation("data.augment.rotation", rotation)
    return rotation


def _check_remeshed(faust: str | None, holdout: str, train: int) -> None:
    if faust is not None:
        raise ConfigError(
            f"{FAUST_KEY} and {REMESHED_KEY} are both set: give one benchmark (MPI-FAUST's registrations "
            "or a remeshed folder such as FAUST_r)"
        )
    if holdout != "subjects":
        raise ConfigError(
            f"data.holdout={holdout} with {REMESHED_KEY}: a remeshed benchmark is split by name order alone "
            "(data.remeshed_train); leave data.holdout at subjects"
        )
    if train < 2:
        raise ConfigError(f"data.remeshed_train={train}: training needs at least two shapes for a pair")


def _check_rotation(key: str, value: str) -> None:
    if value not in ROTATIONS:
        raise ConfigError(f"{key}={value!r}: choose one of {', '.join(ROTATIONS)}")


def _check_split(what: str, count: int, test: int, other: int, other_key: str | None) -> None:
    """Each split needs two shapes of a family for a pair: `test` of `count` `what` per family
    are test, each holding `other` shapes (the config key `other_key`, None where it is fixed).
    The message names the key that is actually wrong: with one shape each, the split needs two
    `what` on each side."""
    need = -(-2 // max(other, 1))  # `what` per side that hold two shapes
    if need <= test <= count - need:
        return
    shapes = f"{other} shape{'s' if other != 1 else ''} each"
    if count < 2 * need:
        fixes = f"data.{what}>={2 * need}" + (f", or {other_key}>=2" if other_key and other == 1 else "")
        raise ConfigError(
            f"data.{what}={count} with {shapes} ({other_key or 'fixed'}): test and training pairs are within "
            f"one family, so each split needs two shapes and no split of {count} {what} has them; give {fixes}"
        )
    raise ConfigError(
        f"data.test_{what}={test} with data.{what}={count} ({shapes}): test and training pairs are within one "
        f"family, so each split needs two shapes; hold out between {need} and {count - need} {what}"
    )


class CorrespondenceDataModule(MeshDataModule):
    """Shapes generated (prepare_data), cached, and paired within each family.

    Default data: `subjects` subjects of each CGAL mesh of `shapes` (the source under its own
    smooth non-isometric deformation), each in `poses` ARAP poses, remeshed independently. The
    split (`holdout`): the last `test_subjects` subjects of every family are test ("subjects",
    the paper's protocol: new bodies), or the last `test_poses` poses of every subject
    ("poses": new poses of trained bodies), or every shape of `test_shapes` ("shapes"). With
    `faust` set, the 100 MPI-FAUST registrations instead (subject s in pose p is scan 10 s + p),
    the first `faust_train` for training (the paper's 80 / 20: subjects 8 and 9 are test). Test
    pairs are all ordered pairs of a family's test shapes, within and across subjects.
    Validation is a held-out fraction of the training pairs; test geodesics are computed once
    and cached. `augment.rotation` turns every training shape anew at each draw;
    `test_rotation` turns each test shape once, seeded by `seed`.
    """

    collate = staticmethod(collate_pairs)
    perturbs_test = True
    TRAINING_ONLY_KEYS = ("augment",)

    def __init__(
        self,
        shapes: Sequence[str] = ("man", "armadillo", "homer", "camel", "elephant", "bear"),
        subjects: int = 10,
        test_subjects: int = 2,
        poses: int = 10,
        test_poses: int = 2,
        holdout: str = "subjects",
        test_shapes: Sequence[str] = (),
        subject: dict | None = None,
        faust: str | None = None,
        faust_train: int = 80,
        remeshed: str | None = None,
        remeshed_train: int = 80,
        vertices: int = 2000,
        remesh: bool = True,
        label_tolerance: float = 0.5,
        pose: dict | None = None,
        augment: dict | None = None,
        test_rotation: str = "none",
        up_axis: str = "y",
        source_folder: str | None = None,
        cgal_archive: str = CGAL_ARCHIVE,
        source_edge_length: float = 0.01,
        **loading,  # MeshDataModule's loading arguments
    ):
        super().__init__(**loading)
        if holdout not in HOLDOUTS:
            raise ConfigError(
                f"data.holdout={holdout!r}: choose 'subjects' (test on held-out subjects, the "
                "paper's protocol), 'poses' (held-out poses of every subject) or 'shapes' "
                "(held-out shape families, data.test_shapes)"
            )
        if subjects < 1 or poses < 1:
            raise ConfigError(f"data.subjects={subjects} and data.poses={poses} must be positive")
        if remeshed is not None:
            _check_remeshed(faust, holdout, remeshed_train)
        elif faust is None:
            _check_generated(shapes, holdout, subjects, test_subjects, poses, test_poses, test_shapes)
        else:
            _check_faust(holdout, faust_train, test_poses)
        if vertices < 100:
            raise ConfigError(f"data.vertices={vertices}: remesh to at least 100 vertices")
        if label_tolerance <= 0:
            raise ConfigError(
                f"data.label_tolerance must be positive (in target mean edge lengths), got {label_tolerance}"
            )
        self.augment_rotation = _augment_rotation(augment)
        _check_rotation("data.test_rotation", test_rotation)
        if up_axis not in AXES:
            raise ConfigError(f"data.up_axis={up_axis!r}: choose one of {', '.join(AXES)}")
        pose_params = parameters(PoseParams, pose, "data.pose")
        subject_params = parameters(SubjectParams, subject, "data.subject")
        self.shape_names, self.subjects, self.test_subjects = list(shapes), subjects, test_subjects
        self.poses, self.test_poses = poses, test_poses
        self.holdout, self.test_shapes = holdout, list(test_shapes)
        self.faust, self.faust_train = faust, faust_train
        self.remeshed, self.remeshed_train = remeshed, remeshed_train
        self.params = ShapeParams(vertices, remesh, pose_params, subject_params)
        self.label_tolerance = label_tolerance
        self.test_rotation, self.up_axis = test_rotation, up_axis
        self.source_folder, self.cgal_archive = source_folder, cgal_archive
        self.source_edge_length = source_edge_length
        self.hks_params: HKSParams | None = None
        self._shape_set: ShapeSet | RemeshedBenchmark | None = None
        self.store: StoredShapes | PerturbedShapes | None = None

    def request_inputs(self, inputs: dict) -> None:
        """Per-vertex input features beyond positions that the task needs: {"hks": HKSParams}."""
        unknown = set(inputs) - set(INPUT_FEATURES)
        if unknown:
            raise ConfigError(
                f"the correspondence data has no input features {sorted(unknown)}; it has {', '.join(INPUT_FEATURES)}"
            )
        if self.datasets:
            raise RuntimeError("request_inputs must come before setup: the datasets are already built")
        self.hks_params = inputs.get("hks")

    def shape_set(self) -> ShapeSet | RemeshedBenchmark:
        """Every shape the configuration asks for (reading and preparing the sources once)."""
        if self._shape_set is not None:
            return self._shape_set
        directory = self.cache_dir / "correspondence"
        if self.remeshed is not None:
            benchmark = RemeshedBenchmark.read(self.remeshed, directory)
            if len(benchmark.names) < self.remeshed_train + 2:
                raise ConfigError(
                    f"{REMESHED_KEY}={self.remeshed} holds {len(benchmark.names)} shapes, fewer than "
                    f"data.remeshed_train={self.remeshed_train} + 2 test shapes; lower data.remeshed_train "
                    "(FAUST_r's is 80 of 100, SCAPE_r's 51 of 71)"
                )
            self._shape_set = benchmark
            return benchmark
        if self.faust is not None:
            paths = faust_registrations(self.faust)
            meshes = [load_mesh(p) for p in paths]
            F = meshes[0][1]
            for path, (_, faces) in zip(paths, meshes):
                if faces.shape != F.shape or not np.array_equal(faces, F):
                    raise MeshError(
                        f"{path} does not share tr_reg_000.ply's connectivity; {FAUST_KEY} must "
                        "point at MPI-FAUST's registrations"
                    )
            # One scale for all (the first shape's unit bounding-box diagonal), so that poses keep
            # their sizes; each is centred. Each scan is posed already: its "subject" is the template.
            scale = 1.0 / np.linalg.norm(np.ptp(meshes[0][0], axis=0))
            posed = tuple((V - V.mean(0)) * scale for V, _ in meshes)
            subjects = FAUST_SHAPES // FAUST_POSES
            self._shape_set = ShapeSet(
                directory,
                ("faust",),
                ((posed[0], F),),
                (0,) * subjects,
                None,
                tuple(k // FAUST_POSES for k in range(FAUST_SHAPES)),
                tuple(range(FAUST_SHAPES)),
                posed,
                self.params,
            )
            return self._shape_set
        sources = prepared_sources(
            self.shape_names,
            self.cache_dir,
            self.source_folder,
            self.cgal_archive,
            self.source_edge_length,
            self.verify_cache,
        )
        self._shape_set = generated_shape_set(directory, sources, self.subjects, self.poses, self.seed, self.params)
        return self._shape_set

    def split_shapes(self) -> dict[str, np.ndarray]:
        """The shape indices of each split ("train", "test")."""
        shape_set = self.shape_set()
        index = np.arange(len(shape_set.shape_subject))
        if self.remeshed is not None:
            return {"train": index[: self.remeshed_train], "test": index[self.remeshed_train :]}
        if self.faust is not None:
            if self.holdout == "subjects":
                return {"train": index[: self.faust_train], "test": index[self.faust_train :]}
            test = index % FAUST_POSES >= FAUST_POSES - self.test_poses
        elif self.holdout == "subjects":
            test = np.array(shape_set.shape_subject) % self.subjects >= self.subjects - self.test_subjects
        elif self.holdout == "poses":
            test = index % self.poses >= self.poses - self.test_poses
        else:
            test = np.isin(shape_set.shape_family, [self.shape_names.index(name) for name in self.test_shapes])
        return {"train": index[~test], "test": index[test]}

    def prepare_data(self) -> None:
        shape_set = self.shape_set()
        if not shape_set.path.exists():
            shape_set.generate(self.generation_workers)
        test = self.split_shapes()["test"]
        need_geodesics = not shape_set.geodesics_path(test).exists()
        need_hks = self.hks_params is not None and not shape_set.hks_path(self.hks_params).exists()
        if need_geodesics or need_hks:
            store = StoredShapes(read_store(shape_set.path, FORMAT_VERSION, self.verify_cache)[0])
            if need_geodesics:
                shape_set.generate_geodesics(store, test, self.generation_workers)
            if need_hks:
                shape_set.generate_hks(store, self.hks_params, self.generation_workers)

    def test_rotations(self, shapes: np.ndarray) -> dict[int, np.ndarray] | None:
        """Each test shape's fixed rigid motion (data.test_rotation), drawn from data.seed and the
        shape's index alone, so that every run and matcher sees the same moved shapes."""
        if self.test_rotation == "none":
            # Perturbed shapes are fixed meshes of this set alone: identity turns store their fields apart.
            return None if self.test_perturbation is None else {int(k): np.eye(3) for k in shapes}
        seeds = sample_seeds(self.seed, "test_rotation", int(max(shapes)) + 1)
        return {
            int(k): random_rotation(np.random.default_rng(seeds[k]), self.test_rotation, self.up_axis) for k in shapes
        }

    def build_datasets(self) -> dict:
        shape_set, splits = self.shape_set(), self.split_shapes()
        arrays = read_store(shape_set.path, FORMAT_VERSION, self.verify_cache)[0]
        geodesics = read_store(shape_set.geodesics_path(splits["test"]), FORMAT_VERSION, self.verify_cache)[0]
        hks = None
        if self.hks_params is not None:
            hks = read_store(shape_set.hks_path(self.hks_params), FORMAT_VERSION, self.verify_cache)[0]["hks"]
        if self.remeshed is not None and self.test_perturbation and self.test_perturbation.changes_connectivity:
            raise ConfigError(
                f"perturb={self.test_perturbation.name} with {REMESHED_KEY}: its ground truth is given vertex "
                "to vertex by the .vts files, and the new vertices have none; perturb it by noise or rotation, "
                f"or remesh the generated shapes (without {REMESHED_KEY})"
            )
        store_class = ShapeStore if self.remeshed is None else ReferencedShapeStore
        clean = store_class(arrays, geodesics, hks, key=shape_set.key)
        self.store = clean if self.test_perturbation is None else self.perturbed(clean, splits["test"])
        family = np.asarray(arrays["family"])
        train_pairs, test_pairs = (family_pairs(family, splits[s]) for s in ("train", "test"))
        train, val = self.split_validation(len(train_pairs))

        def pairs(chosen, store=clean, **kw):
            return ShapePairs(
                store,
                chosen,
                self.label_tolerance,
                self.fields,
                up_axis=self.up_axis,
                hks=hks is not None,
                **kw,
            )

        return {
            "train": pairs(train_pairs[train], rotation=self.augment_rotation),
            "val": pairs(train_pairs[val]),
            "test": pairs(test_pairs, self.store, fixed_rotations=self.test_rotations(splits["test"])),
        }

    def perturbed(self, store: ShapeStore, test: np.ndarray) -> PerturbedShapes:
        """The store with its test shapes perturbed (perturb_test), each drawn from its own seed."""
        seeds = self.perturbation_seeds(len(store))
        return PerturbedShapes(
            store,
            test,
            self.test_perturbation,
            seeds,
            self.up_axis,
            self.hks_params,
            geodesics=True,
            workers=self.generation_workers,
        )

    def pair_distortion(self, pairs: np.ndarray) -> dict[str, dict[str, float]]:
        """Mean edge-length and area distortion between the posed subjects of `pairs` (same
        connectivity), for pairs within one subject and across subjects."""
        store, by_kind = self.store, {"within_subjects": [], "across_subjects": []}
        for a, b in pairs:
            (Va, F), (Vb, _) = store.posed(a), store.posed(b)
            kind = "within_subjects" if store.subject(a) == store.subject(b) else "across_subjects"
            by_kind[kind].append((edge_distortion(Va, Vb, F), area_distortion(Va, Vb, F)))
        return {
            kind: {
                "pairs": len(values),
                "edge": float(np.mean([v[0] for v in values])),
                "area": float(np.mean([v[1] for v in values])),
            }
            for kind, values in by_kind.items()
            if values
        }

    def summary(self) -> dict:
        """What results.json records of the data: shape and pair counts, the subjects' distortion
        from their source, the poses' distortion from their subject (MPI-FAUST: every scan's from
        the first scan), both as edge-length and area change, the flipped and self-intersecting
        faces kept (none for generated shapes, whose draws with any are rejected) and the rejected
        draws per subject and pose, the test pairs' distortion within and across subjects, the
        fraction of test source vertices with a label, and the rotations."""
        if self.remeshed is not None:
            return self.remeshed_summary()
        arrays = self.store.arrays
        counts = self.store.vertex_counts()
        stat = lambda key: {"mean": float(np.mean(arrays[key])), "max": float(np.max(arrays[key]))}  # noqa: E731
        return {
            "shapes": len(self.store),
            "subjects": int(len(np.unique(arrays["subject"]))),
            "vertices_mean": float(counts.mean()),
            "holdout": self.holdout,
            "pairs": {split: len(d) for split, d in self.datasets.items()},
            "subject_distortion": {"edge": stat("subject_edge"), "area": stat("subject_area")},
            "pose_distortion": {"edge": stat("pose_edge"), "area": stat("pose_area")},
            "flipped_faces": int(arrays["pose_flipped"].sum() + arrays["subject_flipped"].sum()),
            "self_intersecting_faces": int(arrays["pose_intersecting"].sum() + arrays["subject_intersecting"].sum()),
            "rejected_draws": {
                kind: {
                    "mean": float(np.mean(arrays[f"{kind[:-1]}_draws"] - 1)),
                    "max": int(np.max(arrays[f"{kind[:-1]}_draws"] - 1)),
                }
                for kind in ("subjects", "poses")
            },
            "test_pair_distortion": self.pair_distortion(self.datasets["test"].pairs),
            "test_labelled_fraction": self.datasets["test"].labelled_fraction(),
            "augment_rotation": self.augment_rotation,
            "test_rotation": self.test_rotation,
        }

    def remeshed_summary(self) -> dict:
        """What results.json records of a remeshed benchmark: shape and pair counts, the split, the
        reference points and how many of them share a vertex with an earlier one (the loss takes
        the first at each vertex; the metric every one), and the rotations."""
        references = self.store.references
        shared = [1 - len(np.unique(points)) / len(points) for points in references]
        return {
            "shapes": len(self.store),
            "vertices_mean": float(self.store.vertex_counts().mean()),
            "holdout": f"the first {self.remeshed_train} shapes in name order",
            "pairs": {split: len(d) for split, d in self.datasets.items()},
            "reference_points": int(references.shape[1]),
            "reference_points_at_a_shared_vertex": float(np.mean(shared)),
            "test_labelled_fraction": self.datasets["test"].labelled_fraction(),
            "augment_rotation": self.augment_rotation,
            "test_rotation": self.test_rotation,
        }
