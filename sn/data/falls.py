"""The temporal dataset's stored sequences: falls of random patches of the source meshes,
simulated in parallel and published as one content-keyed store per split.

Kept free of torch so the spawned generator processes start quickly.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from sn.data.cache import content_key, write_store
from sn.data.generation import GenerationPool, sample_seeds, shared
from sn.data.ragged import Ragged
from sn.data.sources import SourceMesh
from sn.geometry.mesh import MeshError
from sn.geometry.patches import PatchParams
from sn.geometry.simulate import FallParams, fall_sequence

# Bump when the stored layout or the generator's semantics change: it is part of every
# split's key, so old stores are never reused by new code. The prepared source meshes
# have their own version (sn.data.sources) and survive a bump here.
FORMAT_VERSION = 4


def _simulate(task):
    split, source_index, seed, patch, params, name = task
    V, F = shared()[split][source_index]
    try:
        frames, faces = fall_sequence(V, F, seed, patch, params)
    except MeshError as err:
        raise MeshError(
            f"{split} source {name!r}: {err}. In the config: a finer data.source_edge_length "
            "(or a finer mesh when it is null), more data.patch.rings or a smaller "
            "data.patch.min_vertices"
        ) from None
    return source_index, frames, faces


@dataclass(frozen=True)
class FallSplit:
    """One split's sequences to simulate from its source meshes and publish under `directory`."""

    directory: Path
    split: str
    count: int
    seed: int
    patch: PatchParams
    params: FallParams
    sources: list[SourceMesh]

    @property
    def path(self) -> Path:
        """`<directory>/<split>-<key>`, the key covering the settings (with FORMAT_VERSION)
        and the source meshes' arrays."""
        arrays = [a for _, V, F in self.sources for a in (V, F)]
        return self.directory / f"{self.split}-{content_key(self.meta(), *arrays)}"

    def meta(self) -> dict:
        """The settings recorded in the store's manifest."""
        return {
            "format_version": FORMAT_VERSION,
            "split": self.split,
            "count": self.count,
            "seed": self.seed,
            "patch": asdict(self.patch),
            "simulation": asdict(self.params),
            "sources": [name for name, _, _ in self.sources],
        }


def generate_falls(splits: list[FallSplit], workers: int | None = None) -> None:
    """Simulate every split's sequences in one process pool, cycling over each split's sources
    so each contributes equally, and publish each split atomically.

    Stored arrays (sequences packed back to back, no padding):
      frames (sum n, T, 3) float32, faces (sum m, 3) int32 (local indices),
      vertex_offsets / face_offsets (count + 1,), source (count,) index into meta["sources"],
      seeds (count,).
    """
    meshes = {s.split: [(V, F) for _, V, F in s.sources] for s in splits}
    with GenerationPool(workers, shared=meshes) as pool:
        for split in splits:
            seeds = sample_seeds(split.seed, split.split, split.count)
            tasks = [
                (
                    split.split,
                    i % len(split.sources),
                    int(s),
                    split.patch,
                    split.params,
                    split.sources[i % len(split.sources)][0],
                )
                for i, s in enumerate(seeds)
            ]
            results = pool.map(_simulate, tasks, desc=f"simulating {split.split} sequences", unit="seq")
            frames = [f for _, f, _ in results]
            faces = [f for _, _, f in results]
            arrays = {
                **Ragged.pack([f.transpose(1, 0, 2) for f in frames], np.float32).store_arrays(
                    "frames", "vertex_offsets"
                ),
                **Ragged.pack(faces, np.int32).store_arrays("faces", "face_offsets"),
                "source": np.array([s for s, _, _ in results], dtype=np.int64),
                "seeds": seeds,
            }
            write_store(split.path, arrays, split.meta())
