"""Parallel generation of falling-patch sequences into a content-keyed store.

Kept free of torch so the spawned generator processes start quickly.
"""
from __future__ import annotations

import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from sn.data.cache import content_key, write_store
from sn.geometry.simulate import FallParams, fall_sequence

# Bump when the stored layout or the generator's semantics change: it is part of
# every cache key, so old stores are never reused by new code.
FORMAT_VERSION = 4

_SOURCES: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}


def _init_worker(sources):
    global _SOURCES
    _SOURCES = sources


def _simulate(task):
    split, source_index, seed, patch, params = task
    V, F = _SOURCES[split][source_index]
    frames, faces = fall_sequence(V, F, seed, params=params, **patch)
    return source_index, frames, faces


def sequence_seeds(seed: int, split: str, count: int) -> np.ndarray:
    """Independent per-sequence seeds, stable under changes of `count`."""
    root = np.random.SeedSequence([seed, sum(map(ord, split))])
    return np.array([s.generate_state(1, np.uint32)[0] for s in root.spawn(count)], dtype=np.int64)


@dataclass(frozen=True)
class SplitRequest:
    """One split's sequences to simulate and publish under `directory`."""

    directory: Path
    split: str
    count: int
    seed: int
    patch: dict
    params: FallParams
    sources: list  # [(name, V, F)]

    @property
    def path(self) -> Path:
        """`<directory>/<split>-<key>`, the key covering the config (with FORMAT_VERSION)
        and the source meshes' arrays."""
        arrays = [a for _, V, F in self.sources for a in (V, F)]
        return self.directory / f"{self.split}-{content_key(self._meta(), *arrays)}"

    def _meta(self) -> dict:
        return {"format_version": FORMAT_VERSION, "split": self.split, "count": self.count, "seed": self.seed,
                "patch": self.patch, "simulation": asdict(self.params),
                "sources": [name for name, _, _ in self.sources]}


def generate_splits(requests: list[SplitRequest], workers: int | None = None) -> None:
    """Simulate every request's sequences in one process pool, cycling over each
    split's sources so each contributes equally, and publish each split atomically.

    Stored arrays (sequences packed back to back, no padding):
      frames (sum n, T, 3) float32, faces (sum m, 3) int32 (local indices),
      vertex_offsets / face_offsets (count + 1,), source (count,), seeds (count,).
    """
    workers = workers or os.cpu_count() or 1
    meshes = {r.split: [(V, F) for _, V, F in r.sources] for r in requests}
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"),
                             initializer=_init_worker, initargs=(meshes,)) as pool:
        for request in requests:
            seeds = sequence_seeds(request.seed, request.split, request.count)
            tasks = [(request.split, i % len(request.sources), int(s), request.patch, request.params)
                     for i, s in enumerate(seeds)]
            chunk = max(1, min(16, request.count // (4 * workers)))
            results = list(tqdm(pool.map(_simulate, tasks, chunksize=chunk), total=request.count,
                                desc=f"simulating {request.split} sequences", unit="seq"))
            frames = [f for _, f, _ in results]
            faces = [f for _, _, f in results]
            arrays = {
                "frames": np.concatenate([f.transpose(1, 0, 2) for f in frames]).astype(np.float32),
                "faces": np.concatenate(faces).astype(np.int32),
                "vertex_offsets": np.concatenate([[0], np.cumsum([f.shape[1] for f in frames])]).astype(np.int64),
                "face_offsets": np.concatenate([[0], np.cumsum([len(f) for f in faces])]).astype(np.int64),
                "source": np.array([s for s, _, _ in results], dtype=np.int64),
                "seeds": seeds,
            }
            write_store(request.path, arrays, request._meta())
