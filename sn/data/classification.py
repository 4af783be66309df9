"""Shape classification (SHREC-style): which family a posed, remeshed shape belongs to. The shapes
are the correspondence generator's (subjects of each CGAL source, ARAP-posed, remeshed on their
own); the label is the family."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch.utils.data import Dataset

from sn.batch import MeshBatch, TensorFields
from sn.data.cache import read_store
from sn.data.collate import pack_meshes
from sn.data.shapes import (
    FORMAT_VERSION,
    PerturbedShapes,
    ShapeParams,
    ShapeStore,
    TurnedShapes,
    generated_shape_set,
)
from sn.data.module import MeshDataModule, parameters
from sn.data.sources import prepared_sources
from sn.errors import ConfigError
from sn.geometry.correspondence import AXES, ROTATIONS, PoseParams
from sn.geometry.sources import CGAL_ARCHIVE
from sn.geometry.subjects import SubjectParams

HOLDOUTS = ("subjects", "poses")


@dataclass
class ClassificationBatch(TensorFields):
    """Shapes packed into one graph, each with its family's index as label."""

    meshes: MeshBatch
    positions: torch.Tensor  # (N, 3)
    labels: torch.Tensor  # (shapes,)
    shapes: tuple[int, ...]  # stored shape indices

    def __len__(self) -> int:
        return len(self.labels)


def collate_shapes(samples: list[dict]) -> ClassificationBatch:
    meshes = pack_meshes(
        [s["faces"] for s in samples], [len(s["positions"]) for s in samples], [s["fields"] for s in samples]
    )
    positions = torch.from_numpy(np.concatenate([s["positions"] for s in samples]))
    return ClassificationBatch(
        meshes=meshes,
        positions=positions,
        labels=torch.tensor([s["label"] for s in samples], dtype=torch.int64),
        shapes=tuple(s["shape"] for s in samples),
    )


class LabelledShapes(TurnedShapes, Dataset):
    """Stored shapes with their family as label, each turned as TurnedShapes says."""

    def __init__(self, store: ShapeStore, shapes: np.ndarray, fields=(), rotation: str = "none", up_axis: str = "y"):
        super().__init__(store, fields, rotation, up_axis, None)
        self.shapes = np.asarray(shapes, dtype=np.int64)

    def __len__(self) -> int:
        return len(self.shapes)

    def labels(self) -> np.ndarray:
        return np.array([self.store.family(int(k)) for k in self.shapes], dtype=np.int64)

    def __getitem__(self, item: int) -> dict:
        k = int(self.shapes[item])
        return {**self.turned_shape(k), "label": self.store.family(k), "shape": k}


class ClassificationDataModule(MeshDataModule):
    """`subjects` subjects of each CGAL mesh of `shapes` (a class each), each in `poses` ARAP poses,
    remeshed on its own to about `vertices` vertices, generated once and cached (shared with the
    correspondence data when the settings agree). The split (`holdout`): the last `test_subjects`
    subjects of every family are test ("subjects": new bodies), or the last `test_poses` poses of
    every subject ("poses"). Validation is a held-out fraction of the training shapes.
    `augment.rotation` turns every training shape anew at each draw."""

    perturbs_test = True
    collate = staticmethod(collate_shapes)
    TRAINING_ONLY_KEYS = ("augment",)
    CHECKPOINT_KEYS = ("shapes",)  # the classes, in the order of the classifier's outputs

    def __init__(
        self,
        shapes: Sequence[str],
        subjects: int = 6,
        test_subjects: int = 2,
        poses: int = 4,
        test_poses: int = 1,
        holdout: str = "subjects",
        vertices: int = 1000,
        subject: dict | None = None,
        pose: dict | None = None,
        augment: dict | None = None,
        up_axis: str = "y",
        source_folder: str | None = None,
        cgal_archive: str = CGAL_ARCHIVE,
        source_edge_length: float = 0.01,
        **loading,  # MeshDataModule's loading arguments
    ):
        super().__init__(**loading)
        if len(shapes) < 2 or len(set(shapes)) < len(shapes):
            raise ConfigError(f"data.shapes={list(shapes)}: name at least two different meshes, one class each")
        if holdout not in HOLDOUTS:
            raise ConfigError(
                f"data.holdout={holdout!r}: choose 'subjects' (test on held-out subjects) or 'poses' "
                "(held-out poses of every subject)"
            )
        held, of, key = (test_subjects, subjects, "subjects") if holdout == "subjects" else (test_poses, poses, "poses")
        for name, value in (("subjects", subjects), ("poses", poses)):
            if value < 1 or name == key and value < 2:
                raise ConfigError(
                    f"data.{name}={value}: give {2 if name == key else 1} or more (data.holdout={holdout} holds "
                    f"out some {key} of every family and trains on the others)"
                )
        if not 1 <= held < of:
            raise ConfigError(
                f"data.test_{key}={held} of data.{key}={of}: hold out between 1 and {of - 1} {key}, so "
                "that some of every family are trained on"
            )
        if vertices < 100:
            raise ConfigError(f"data.vertices={vertices}: remesh to at least 100 vertices")
        augment = dict(augment or {}) if isinstance(augment, (Mapping, type(None))) else None
        if augment is None or set(augment) - {"rotation"}:
            raise ConfigError("data.augment: its one key is rotation (none, vertical or so3)")
        self.augment_rotation = augment.get("rotation", "none")
        if self.augment_rotation not in ROTATIONS:
            raise ConfigError(f"data.augment.rotation={self.augment_rotation!r}: choose one of {', '.join(ROTATIONS)}")
        if up_axis not in AXES:
            raise ConfigError(f"data.up_axis={up_axis!r}: choose one of {', '.join(AXES)}")
        self.shape_names, self.subjects, self.test_subjects = list(shapes), subjects, test_subjects
        self.poses, self.test_poses, self.holdout, self.up_axis = poses, test_poses, holdout, up_axis
        self.params = ShapeParams(
            vertices,
            True,
            parameters(PoseParams, pose, "data.pose"),
            parameters(SubjectParams, subject, "data.subject"),
        )
        self.source_folder, self.cgal_archive, self.source_edge_length = source_folder, cgal_archive, source_edge_length
        self._shape_set = None
        self.store: ShapeStore | None = None

    @property
    def class_names(self) -> list[str]:
        return list(self.shape_names)

    def shape_set(self):
        if self._shape_set is None:
            sources = prepared_sources(
                self.shape_names,
                self.cache_dir,
                self.source_folder,
                self.cgal_archive,
                self.source_edge_length,
                self.verify_cache,
            )
            self._shape_set = generated_shape_set(
                self.cache_dir / "correspondence", sources, self.subjects, self.poses, self.seed, self.params
            )
        return self._shape_set

    def split_shapes(self) -> dict[str, np.ndarray]:
        """The shape indices of each split ("train", "test")."""
        subject = np.array(self.shape_set().shape_subject)
        index = np.arange(len(subject))
        if self.holdout == "subjects":
            test = subject % self.subjects >= self.subjects - self.test_subjects
        else:
            test = index % self.poses >= self.poses - self.test_poses
        return {"train": index[~test], "test": index[test]}

    def prepare_data(self) -> None:
        shape_set = self.shape_set()
        if not shape_set.path.exists():
            shape_set.generate(self.generation_workers)

    def build_datasets(self) -> dict:
        self.store = ShapeStore(
            read_store(self.shape_set().path, FORMAT_VERSION, self.verify_cache)[0], key=self.shape_set().key
        )
        splits = self.split_shapes()
        train, val = self.split_validation(len(splits["train"]))

        def shapes(chosen, store=self.store, **kw):
            return LabelledShapes(store, chosen, self.fields, up_axis=self.up_axis, **kw)

        test_store = self.store
        if self.test_perturbation is not None:  # the label, a family, needs no carrying
            seeds = self.perturbation_seeds(len(self.store))
            test_store = PerturbedShapes(self.store, splits["test"], self.test_perturbation, seeds, self.up_axis)
        return {
            "train": shapes(splits["train"][train], rotation=self.augment_rotation),
            "val": shapes(splits["train"][val]),
            "test": shapes(splits["test"], test_store),
        }

    def summary(self) -> dict:
        """What results.json records of the data: classes, shapes per split, mean vertex count."""
        counts = self.store.vertex_counts()
        return {
            "classes": self.class_names,
            "shapes": {split: len(d) for split, d in self.datasets.items()},
            "vertices_mean": float(counts.mean()),
            "holdout": self.holdout,
            "augment_rotation": self.augment_rotation,
        }
