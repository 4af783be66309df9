"""Falling elastic patches (Sec. 6.2): the batch, the dataset and the LightningDataModule."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch.utils.data import Dataset

from sn.batch import MeshBatch, TensorFields
from sn.data.cache import read_store, store_key
from sn.data.collate import pack_meshes
from sn.data.field_store import FixedMeshes, FixedMeshList, StoredFields
from sn.geometry.fields import mesh_fields
from sn.data.falls import FORMAT_VERSION, FallSplit, generate_falls
from sn.data.module import MeshDataModule, parameters
from sn.data.ragged import Ragged
from sn.data.sources import SourceMesh, prepared_sources
from sn.errors import ConfigError
from sn.geometry.patches import PatchParams
from sn.geometry.simulate import FallParams
from sn.geometry.sources import CGAL_ARCHIVE


@dataclass
class TemporalBatch(TensorFields):
    """Inputs (N, 3·conditioned frames), targets (N, 3·predicted frames) as offsets
    from the last conditioning frame, and the packed meshes they live on."""

    meshes: MeshBatch
    inputs: torch.Tensor
    targets: torch.Tensor
    last_frame: torch.Tensor

    def __len__(self) -> int:
        return self.meshes.num_meshes


class TemporalSequences(FixedMeshes, Dataset):
    """Windows of stored sequences: `condition` frames in, the next `predict` out. Item k is the
    window of stored sequence indices[k] that starts at its frame starts[k], one of
    0 … window_offsets - 1.

    Inputs are the conditioning frames' coordinates (n, 3·condition); targets are
    offsets of the predicted frames from the last conditioning frame
    (n, 3·predict); fields are those of the last conditioning frame, a fixed mesh per
    sequence and start (read from a store once use_stored_fields has given one).
    """

    def __init__(
        self,
        arrays: dict[str, np.ndarray],
        indices: Sequence[int],
        condition: int,
        predict: int,
        fields: Sequence[str] = (),
        store_key: str | None = None,
        starts: Sequence[int] | None = None,
        window_offsets: int = 1,
    ):
        frames_stored = arrays["frames"].shape[1]
        if condition + predict + window_offsets - 1 > frames_stored:
            raise ConfigError(
                f"task.condition_frames + task.predict_frames = {condition + predict} frames from any of "
                f"data.window_offsets={window_offsets} starts exceed the {frames_stored} simulated frames; "
                "raise data.simulation.frames or lower data.window_offsets"
            )
        self.arrays = arrays
        self.frames = Ragged.of(arrays, "frames", "vertex_offsets")
        self.faces = Ragged.of(arrays, "faces", "face_offsets")
        self.indices = np.asarray(indices, dtype=np.int64)
        self.starts = np.zeros_like(self.indices) if starts is None else np.asarray(starts, dtype=np.int64)
        if len(self.starts) != len(self.indices) or (
            len(self.starts) and not 0 <= self.starts.min() <= self.starts.max() < window_offsets
        ):
            raise ValueError(f"starts must give each window a frame in [0, {window_offsets})")
        self.window_offsets = window_offsets
        self.condition, self.predict = condition, predict
        self.fields, self.store_key = tuple(fields), store_key
        self.stored_fields: StoredFields | None = None

    def __len__(self) -> int:
        return len(self.indices)

    def stored_frames(self, item: int) -> np.ndarray:
        """The simulated frames of window `item` from its first on, (n, T - start, 3) float32."""
        return self.frames[self.indices[item]][:, self.starts[item] :].astype(np.float32, copy=False)

    def last_condition_frame(self, sequence: int, start: int) -> tuple[np.ndarray, np.ndarray]:
        """(V float64, F int64): the mesh the fields of stored sequence `sequence`'s window from
        frame `start` are computed on."""
        V = self.frames[sequence][:, start + self.condition - 1].astype(np.float64)
        return V, self.faces[sequence].astype(np.int64)

    def fixed_meshes(self) -> dict[str, FixedMeshList]:
        if self.store_key is None:
            return {}
        # Every stored sequence at every start, not only this set's windows: training and validation
        # share one store. Mesh sequence · window_offsets + start.
        count, offsets = len(self.frames), self.window_offsets
        return {
            "last conditioning frames": FixedMeshList(
                (self.store_key, "last conditioning frame", self.condition, "window offsets", offsets),
                count * offsets,
                lambda: [self.last_condition_frame(k, start) for k in range(count) for start in range(offsets)],
            )
        }

    def use_stored_fields(self, kind: str, fields: StoredFields) -> None:
        self.stored_fields = fields

    def with_fields(self, fields: Sequence[str]) -> "TemporalSequences":
        """The same sequences with other mesh fields (another model's)."""
        return TemporalSequences(
            self.arrays,
            self.indices,
            self.condition,
            self.predict,
            fields,
            self.store_key,
            self.starts,
            self.window_offsets,
        )

    def __getitem__(self, item: int) -> dict:
        frames = self.stored_frames(item)  # (n, T - start, 3)
        sequence = self.indices[item]
        faces = self.faces[sequence].astype(np.int64)
        last = frames[:, self.condition - 1]
        future = frames[:, self.condition : self.condition + self.predict] - last[:, None]
        return {
            "inputs": frames[:, : self.condition].reshape(len(frames), -1),
            "targets": future.reshape(len(frames), -1),
            "last_frame": last,
            "faces": faces,
            "fields": (
                mesh_fields(last.astype(np.float64), faces, self.fields)
                if self.stored_fields is None
                else self.stored_fields[sequence * self.window_offsets + self.starts[item]]
            ),
        }


def collate_temporal(samples: list[dict]) -> TemporalBatch:
    meshes = pack_meshes(
        [s["faces"] for s in samples], [len(s["inputs"]) for s in samples], [s["fields"] for s in samples]
    )
    cat = lambda key: torch.from_numpy(np.concatenate([s[key] for s in samples]))  # noqa: E731
    return TemporalBatch(meshes=meshes, inputs=cat("inputs"), targets=cat("targets"), last_frame=cat("last_frame"))


class TemporalDataModule(MeshDataModule):
    """Generates (prepare_data), caches, splits and batches the temporal dataset.

    Train and test come from disjoint source meshes, as the paper split FAUST by
    subject; validation is a held-out fraction of the training sequences.
    """

    collate = staticmethod(collate_temporal)
    perturbs_test = True

    TRAINING_ONLY_KEYS = ("train_sources", "train_sequences")

    def __init__(
        self,
        train_sources: Sequence[str],
        test_sources: Sequence[str],
        condition_frames: int,
        predict_frames: int,
        source_folder: str | None = None,
        cgal_archive: str = CGAL_ARCHIVE,
        source_edge_length: float | None = 0.01,
        train_sequences: int = 8000,
        test_sequences: int = 2000,
        window_offsets: int = 1,
        patch: dict | None = None,
        simulation: dict | None = None,
        **loading,  # MeshDataModule's loading arguments
    ):
        super().__init__(**loading)
        if not train_sources or not test_sources:
            raise ConfigError("data.train_sources and data.test_sources must both name at least one mesh")
        overlap = set(train_sources) & set(test_sources)
        if overlap:
            raise ConfigError(
                f"data.train_sources and data.test_sources share {sorted(overlap)}; "
                "the split is by source mesh, so they must be disjoint"
            )
        for key, count in (("train_sequences", train_sequences), ("test_sequences", test_sequences)):
            if count < 1:
                raise ConfigError(f"data.{key}={count}: generate at least one sequence")
        if not isinstance(window_offsets, int) or isinstance(window_offsets, bool) or window_offsets < 1:
            raise ConfigError(
                f"data.window_offsets={window_offsets!r}: give a whole number of window starts, 1 (every window "
                "from frame 0) or more (8 as the authors' code)"
            )
        if source_edge_length is not None and source_edge_length <= 0:
            raise ConfigError(
                f"data.source_edge_length={source_edge_length}: give a positive edge length (unit "
                "bounding-box diagonal), or null to keep each mesh's own sampling"
            )
        self.source_names = {"train": list(train_sources), "test": list(test_sources)}
        self.source_folder, self.cgal_archive = source_folder, cgal_archive
        self.source_edge_length = source_edge_length
        self.counts = {"train": train_sequences, "test": test_sequences}
        self.patch = parameters(PatchParams, patch, "data.patch")
        self.params = parameters(FallParams, simulation, "data.simulation")
        if self.params.gravity <= 0:
            raise ConfigError(
                f"data.simulation.gravity={self.params.gravity}: the patches fall under gravity along -z onto "
                "the ground; give a positive acceleration in m/s^2 (9.8 by default)"
            )
        self.condition, self.predict = condition_frames, predict_frames
        self.window_offsets = window_offsets
        self._sources: dict[str, list[SourceMesh]] = {}

    def sources(self, split: str) -> list[SourceMesh]:
        """The split's source meshes [(name, V, F)], normalised and remeshed (cached)."""
        if split not in self._sources:
            self._sources[split] = prepared_sources(
                self.source_names[split],
                self.cache_dir,
                self.source_folder,
                self.cgal_archive,
                self.source_edge_length,
                self.verify_cache,
            )
        return self._sources[split]

    def split(self, split: str) -> FallSplit:
        """What the stored `split` ("train" or "test") holds, and where it is stored."""
        return FallSplit(
            self.cache_dir / "temporal",
            split,
            self.counts[split],
            self.seed,
            self.patch,
            self.params,
            self.sources(split),
        )

    def prepare_data(self) -> None:
        missing = [s for s in map(self.split, self.splits_used) if not s.path.exists()]
        if missing:
            generate_falls(missing, self.generation_workers)

    def build_datasets(self) -> dict:
        stores = {
            split: read_store(self.split(split).path, FORMAT_VERSION, self.verify_cache) for split in self.splits_used
        }
        datasets = {}
        if "train" in stores:
            train, train_meta = stores["train"]
            train_indices, val_indices = self.split_validation(len(train["seeds"]))
            datasets = {
                "train": self._dataset(train, train_meta, *self.every_window(train_indices)),
                "val": self._dataset(train, train_meta, *self.one_window_each(val_indices)),
            }
        test, test_meta = stores["test"]
        test_indices, test_starts = self.one_window_each(np.arange(len(test["seeds"])))
        return datasets | {
            "test": (
                self._dataset(test, test_meta, test_indices, test_starts)
                if self.test_perturbation is None
                else TemporalSequences(
                    self.perturbed(test),
                    test_indices,
                    self.condition,
                    self.predict,
                    self.fields,
                    starts=test_starts,
                    window_offsets=self.window_offsets,
                )
            ),
        }

    def perturbed(self, arrays: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """The test sequences, each perturbed as planned on its first frame (the patch at rest) and
        alike in every frame: one connectivity, one rigid motion, noise moving with the material.
        The targets are the perturbed later frames, so the ground truth follows by location. Held in
        memory, with fields computed per read (no field store: these meshes are not cached)."""
        frames, faces = Ragged.of(arrays, "frames", "vertex_offsets"), Ragged.of(arrays, "faces", "face_offsets")
        seeds = self.perturbation_seeds(len(frames))
        new_frames, new_faces = [], []
        for k in range(len(frames)):
            sequence, F = frames[k].astype(np.float64), faces[k].astype(np.int64)
            plan = self.test_perturbation.plan(sequence[:, 0], F, np.random.default_rng(seeds[k]), up_axis="z")
            new_frames.append(plan.frames(sequence, F))
            new_faces.append(plan.faces)
        return {
            **Ragged.pack(new_frames, np.float32).store_arrays("frames", "vertex_offsets"),
            **Ragged.pack(new_faces, np.int32).store_arrays("faces", "face_offsets"),
            "seeds": arrays["seeds"],
        }

    def every_window(self, sequences: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(sequences, starts) of every window of the training sequences. The authors' code draws one
        start in [0, 8) per sequence at each draw; taking every (sequence, start) once an epoch is our
        choice: each step draws from the same windows, uniformly, and the order stays the data
        module's seeded one."""
        return np.repeat(sequences, self.window_offsets), np.tile(np.arange(self.window_offsets), len(sequences))

    def one_window_each(self, sequences: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(sequences, starts): window k of a validation or test set starts at frame k mod
        data.window_offsets, as the authors' test."""
        return sequences, np.arange(len(sequences)) % self.window_offsets

    def _dataset(self, arrays, meta, indices, starts) -> TemporalSequences:
        # The store's manifest holds its arrays' checksums: a content key without reading them.
        return TemporalSequences(
            arrays, indices, self.condition, self.predict, self.fields, store_key(meta), starts, self.window_offsets
        )
