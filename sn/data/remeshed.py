"""A remeshed correspondence benchmark (FAUST_r, SCAPE_r; sn.geometry.remeshed) as stored shapes:
read from its folder, normalised to unit area, and stored once per content, with ground truth
through the reference points."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from sn.data.cache import content_key, write_store
from sn.data.ragged import Ragged
from sn.data.shapes import FORMAT_VERSION, ShapeFiles, StoredShapes
from sn.geometry.mesh import MeshError
from sn.geometry.remeshed import REMESHED_KEY, benchmark_files, read_benchmark_shape, reference_labels, unit_area


@dataclass(frozen=True)
class RemeshedBenchmark(ShapeFiles):
    """The shapes of a remeshed-benchmark folder in sorted name order, each centred and scaled to
    unit total area, with their reference points (shapes, points), 0-based."""

    directory: Path
    names: tuple[str, ...]
    meshes: tuple[tuple[np.ndarray, np.ndarray], ...]
    references: np.ndarray

    @classmethod
    def read(cls, folder: str | Path, directory: Path) -> "RemeshedBenchmark":
        names, meshes, references = [], [], []
        for name, mesh, vts in benchmark_files(folder):
            V, F, points = read_benchmark_shape(mesh, vts)
            if references and len(points) != len(references[0]):
                raise MeshError(
                    f"{REMESHED_KEY}={folder}: {vts} has {len(points)} reference points, {names[0]}.vts "
                    f"{len(references[0])}; every .vts must list the same reference points"
                )
            names.append(name)
            meshes.append((unit_area(V, F), F))
            references.append(points)
        return cls(directory, tuple(names), tuple(meshes), np.stack(references))

    def meta(self) -> dict:
        return {"format_version": FORMAT_VERSION, "remeshed": list(self.names), "normalised": "unit area"}

    @cached_property
    def key(self) -> str:
        return content_key(self.meta(), *(a for mesh in self.meshes for a in mesh), self.references)

    @property
    def path(self) -> Path:
        return self.directory / f"remeshed-{self.key}"

    @property
    def shape_subject(self) -> tuple[int, ...]:
        # The layout names no subjects: each shape is its own.
        return tuple(range(len(self.names)))

    def generate(self, workers: int | None = None) -> None:
        """Publish the shapes atomically (nothing is computed: the folder gives them)."""
        arrays = {
            **Ragged.pack([V for V, _ in self.meshes], np.float32).store_arrays("vertices", "vertex_offsets"),
            **Ragged.pack([F for _, F in self.meshes], np.int32).store_arrays("faces", "face_offsets"),
            "references": self.references.astype(np.int32),
            "family": np.zeros(len(self.names), dtype=np.int64),
            "subject": np.arange(len(self.names), dtype=np.int64),
        }
        write_store(self.path, arrays, self.meta())


class ReferencedShapeStore(StoredShapes):
    """Stored shapes whose ground truth is their reference points: vertex references[a, i] of shape a
    is vertex references[b, i] of shape b, and no other vertex has any."""

    def __init__(self, arrays: dict[str, np.ndarray], *stores, **named):
        super().__init__(arrays, *stores, **named)
        self.references = arrays["references"].astype(np.int64)

    def labels(
        self, source: int, target: int, tolerance: float, target_mesh: tuple[np.ndarray, np.ndarray] | None = None
    ) -> np.ndarray:
        """For each vertex of `source`, its target vertex through the first reference point at it
        (-1: none); the tolerance is not used, the map is given."""
        return reference_labels(self.references[source], self.references[target], int(self.vertex_counts()[source]))

    def matches(self, source: int, target: int, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Every reference point, as the published errors are averaged: a source vertex at several
        reference points counts once for each."""
        return self.references[source], self.references[target]

    def source_points(self, k: int, on: int) -> np.ndarray:
        """The points of shape `on` that correspond to shape k's vertices (NaN where none)."""
        labels = self.labels(k, on, 0.0)
        points = np.full((len(labels), 3), np.nan)
        V = self.mesh(on)[0]
        points[labels >= 0] = V[labels[labels >= 0]]
        return points
