"""Falling elastic patches (Sec. 6.2): dataset and LightningDataModule."""
from __future__ import annotations

from collections.abc import Sequence
from importlib.metadata import version
from pathlib import Path

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from sn.data.batch import TemporalBatch
from sn.data.cache import content_key, file_sha256, read_store, write_store
from sn.data.collate import mesh_operators, pack_meshes
from sn.data.generation import FORMAT_VERSION, SplitRequest, generate_splits
from sn.geometry import MeshError, load_mesh
from sn.geometry.simulate import FallParams
from sn.geometry.sources import list_mesh_folder, load_cgal_meshes, prepare_source


class TemporalSequences(Dataset):
    """Windows of stored sequences: `condition` frames in, the next `predict` out.

    Inputs are the conditioning frames' coordinates (n, 3·condition); targets are
    offsets of the predicted frames from the last conditioning frame
    (n, 3·predict); operators are those of the last conditioning frame.
    """

    def __init__(self, arrays: dict[str, np.ndarray], indices: Sequence[int], condition: int, predict: int,
                 operators: Sequence[str] = ()):
        frames_stored = arrays["frames"].shape[1]
        if condition + predict > frames_stored:
            raise ValueError(f"data.condition_frames + data.predict_frames = {condition + predict} exceeds the "
                             f"{frames_stored} simulated frames; raise data.simulation.frames")
        self.arrays = arrays
        self.indices = np.asarray(indices, dtype=np.int64)
        self.condition, self.predict = condition, predict
        self.operators = tuple(operators)

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, item: int) -> dict:
        i = self.indices[item]
        v0, v1 = self.arrays["vertex_offsets"][i:i + 2]
        f0, f1 = self.arrays["face_offsets"][i:i + 2]
        frames = np.asarray(self.arrays["frames"][v0:v1], dtype=np.float32)  # (n, T, 3)
        faces = np.asarray(self.arrays["faces"][f0:f1], dtype=np.int64)
        last = frames[:, self.condition - 1]
        future = frames[:, self.condition:self.condition + self.predict] - last[:, None]
        return {
            "inputs": frames[:, :self.condition].reshape(len(frames), -1),
            "targets": future.reshape(len(frames), -1),
            "last_frame": last,
            "faces": faces,
            "operators": mesh_operators(last.astype(np.float64), faces, self.operators),
        }


def collate_temporal(samples: list[dict]) -> TemporalBatch:
    meshes = pack_meshes([s["faces"] for s in samples], [len(s["inputs"]) for s in samples],
                         [s["operators"] for s in samples])
    cat = lambda key: torch.from_numpy(np.concatenate([s[key] for s in samples]))  # noqa: E731
    return TemporalBatch(meshes=meshes, inputs=cat("inputs"), targets=cat("targets"), last_frame=cat("last_frame"))


class TemporalDataModule(L.LightningDataModule):
    """Generates (prepare_data), caches, splits and batches the temporal dataset.

    Train and test come from disjoint source meshes, as the paper split FAUST by
    subject; validation is a held-out fraction of the training sequences.
    """

    def __init__(self, train_sources: Sequence[str], test_sources: Sequence[str], source_folder: str | None = None,
                 cgal_archive: str = "/usr/share/doc/libcgal-dev/data.tar.gz", source_edge_length: float | None = 0.01,
                 train_sequences: int = 8000, test_sequences: int = 2000, val_fraction: float = 0.05,
                 rings: int = 15, patch_vertices: int = 500, min_patch_vertices: int = 300,
                 min_triangle_quality: float = 0.1,
                 simulation: dict | None = None, condition_frames: int = 2, predict_frames: int = 40,
                 batch_size: int = 32, num_workers: int = 2, generation_workers: int | None = None,
                 cache_dir: str = ".cache/sn", seed: int = 0, verify_cache: bool = True,
                 operators: Sequence[str] = ()):
        super().__init__()
        if not train_sources or not test_sources:
            raise ValueError("data.train_sources and data.test_sources must both name at least one mesh")
        overlap = set(train_sources) & set(test_sources)
        if overlap:
            raise ValueError(f"data.train_sources and data.test_sources share {sorted(overlap)}; "
                             "the split is by source mesh, so they must be disjoint")
        if not 0 <= val_fraction < 1:
            raise ValueError(f"data.val_fraction must be in [0, 1), got {val_fraction}")
        self.train_sources, self.test_sources = list(train_sources), list(test_sources)
        self.source_folder, self.cgal_archive = source_folder, cgal_archive
        self.source_edge_length = source_edge_length
        self.counts = {"train": train_sequences, "test": test_sequences}
        self.val_fraction = val_fraction
        self.patch = {"rings": rings, "target_vertices": patch_vertices, "min_vertices": min_patch_vertices,
                      "min_quality": min_triangle_quality}
        self.params = FallParams(**(simulation or {}))
        self.condition, self.predict = condition_frames, predict_frames
        self.batch_size, self.num_workers = batch_size, num_workers
        self.generation_workers = generation_workers
        self.cache_dir = Path(cache_dir).expanduser().resolve()
        self.seed, self.verify_cache = seed, verify_cache
        self.operators = tuple(operators)
        self.datasets: dict[str, TemporalSequences] = {}
        self._prepared_sources: dict[str, list] = {}

    @property
    def in_channels(self) -> int:
        return 3 * self.condition

    @property
    def out_channels(self) -> int:
        return 3 * self.predict

    def _source_file(self, name: str) -> Path:
        if self.source_folder is None:
            return Path(self.cgal_archive)
        matches = [p for p in list_mesh_folder(self.source_folder) if p.stem == name]
        if not matches:
            raise MeshError(f"data.source_folder={self.source_folder} has no mesh named {name!r} "
                            "(data.train_sources/test_sources name files by stem)")
        return matches[0]

    def _sources(self, split: str) -> list[tuple[str, np.ndarray, np.ndarray]]:
        """The split's source meshes, normalised and remeshed; cached on disk under a key of
        the source files' bytes and the remesher's version, since remeshing takes seconds."""
        if split in self._prepared_sources:
            return self._prepared_sources[split]
        names = self.train_sources if split == "train" else self.test_sources
        files = [self._source_file(name) for name in names]
        # One hash per distinct file (the CGAL names share one archive), listed per name so that
        # swapping two files' contents changes the key.
        hashes = {f: file_sha256(f) for f in set(files) if f.is_file()}
        key = content_key(FORMAT_VERSION, "sources", names, self.source_edge_length, version("gpytoolbox"),
                          [hashes.get(f) for f in files])
        path = self.cache_dir / "temporal" / f"sources-{key}"
        if not path.exists():
            raw = (load_cgal_meshes(names, self.cgal_archive) if self.source_folder is None
                   else {name: load_mesh(file) for name, file in zip(names, files)})
            meshes = {}
            for i, name in enumerate(names):
                meshes[f"V{i}"], meshes[f"F{i}"] = prepare_source(*raw[name], edge_length=self.source_edge_length,
                                                                name=f"source mesh {name!r}")
            write_store(path, meshes, {"format_version": FORMAT_VERSION, "sources": names})
        arrays, _ = read_store(path, FORMAT_VERSION, self.verify_cache)
        self._prepared_sources[split] = [(name, np.asarray(arrays[f"V{i}"]), np.asarray(arrays[f"F{i}"]))
                                         for i, name in enumerate(names)]
        return self._prepared_sources[split]

    def _request(self, split: str) -> SplitRequest:
        return SplitRequest(self.cache_dir / "temporal", split, self.counts[split], self.seed, self.patch,
                            self.params, self._sources(split))

    def prepare_data(self) -> None:
        missing = [r for r in map(self._request, ("train", "test")) if not r.path.exists()]
        if missing:
            generate_splits(missing, self.generation_workers)

    def setup(self, stage: str | None = None) -> None:
        if self.datasets:  # Lightning calls setup again for trainer.test; the stores are verified once
            return
        for split in ("train", "test"):
            arrays, _ = read_store(self._request(split).path, FORMAT_VERSION, self.verify_cache)
            count = len(arrays["seeds"])
            if split == "test":
                self.datasets["test"] = self._dataset(arrays, np.arange(count))
                continue
            order = np.random.default_rng(self.seed).permutation(count)
            n_val = int(round(self.val_fraction * count))
            if count - n_val < self.batch_size:
                raise ValueError(f"data.train_sequences={count} leaves {count - n_val} training sequences, fewer "
                                 f"than data.batch_size={self.batch_size}")
            self.datasets["train"] = self._dataset(arrays, np.sort(order[n_val:]))
            self.datasets["val"] = self._dataset(arrays, np.sort(order[:n_val]))

    def _dataset(self, arrays, indices) -> TemporalSequences:
        return TemporalSequences(arrays, indices, self.condition, self.predict, self.operators)

    def _loader(self, split: str, shuffle: bool) -> DataLoader:
        return DataLoader(self.datasets[split], batch_size=self.batch_size, shuffle=shuffle, drop_last=shuffle,
                          num_workers=self.num_workers, collate_fn=collate_temporal,
                          pin_memory=torch.cuda.is_available(), persistent_workers=self.num_workers > 0)

    def train_dataloader(self) -> DataLoader:
        return self._loader("train", shuffle=True)

    def val_dataloader(self) -> DataLoader:
        return self._loader("val", shuffle=False)

    def test_dataloader(self) -> DataLoader:
        return self._loader("test", shuffle=False)
