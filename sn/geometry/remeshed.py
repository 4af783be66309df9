"""The remeshed-benchmark layout that FAUST_r and SCAPE_r are published in (and that GeomFmaps,
DiffusionNet and their successors train and report on):

    DIR/shapes/<name>.off            one mesh per shape, each with a connectivity of its own
    DIR/correspondences/<name>.vts   one integer a line: line i is the 1-based index of the shape's
                                     vertex at point i of a common reference (5,000 points in both)

Two shapes correspond where they share a reference point: vertex ref_a[i] of a is vertex ref_b[i]
of b. No other vertex has ground truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sn.geometry.mesh import MeshError, face_areas, load_mesh, validate_mesh

REMESHED_KEY = "data.remeshed"
SHAPES_FOLDER, CORRESPONDENCES_FOLDER = "shapes", "correspondences"


def benchmark_files(folder: str | Path) -> list[tuple[str, Path, Path]]:
    """(name, mesh, reference points) of every shape of a remeshed-benchmark folder, in sorted name
    order, each mesh with its .vts file."""
    folder = Path(folder)
    shapes, references = folder / SHAPES_FOLDER, folder / CORRESPONDENCES_FOLDER
    if not shapes.is_dir() or not references.is_dir():
        raise MeshError(
            f"{REMESHED_KEY}={folder}: no {SHAPES_FOLDER}/ and {CORRESPONDENCES_FOLDER}/ folders; point "
            f"{REMESHED_KEY} at the folder that holds {SHAPES_FOLDER}/<name>.off and "
            f"{CORRESPONDENCES_FOLDER}/<name>.vts (FAUST_r's or SCAPE_r's)"
        )
    meshes = sorted(shapes.glob("*.off"))
    if not meshes:
        raise MeshError(f"{REMESHED_KEY}={folder}: {shapes} holds no .off mesh")
    files = []
    for mesh in meshes:
        vts = references / f"{mesh.stem}.vts"
        if not vts.is_file():
            raise MeshError(
                f"{REMESHED_KEY}={folder}: {mesh.name} has no reference points {vts}; add its .vts or "
                f"remove {mesh} from the benchmark"
            )
        files.append((mesh.stem, mesh, vts))
    return files


def read_reference_points(path: Path, vertices: int) -> np.ndarray:
    """A .vts file's reference points as 0-based vertex indices of its shape of `vertices` vertices."""
    try:
        values = np.loadtxt(path, dtype=np.float64, ndmin=1)
    except ValueError as err:
        raise MeshError(f"{path}: not one integer a line ({err}); write each reference point's vertex index") from None
    if values.ndim != 1 or not len(values) or (values != np.round(values)).any():
        raise MeshError(f"{path}: not one integer a line; write each reference point's 1-based vertex index")
    indices = values.astype(np.int64)
    bad = (indices < 1) | (indices > vertices)
    if bad.any():
        line = int(np.argmax(bad))
        raise MeshError(
            f"{path}: line {line + 1} names vertex {indices[line]}, outside 1..{vertices} (its mesh's vertices, "
            "1-based); the .vts must belong to the .off of the same name"
        )
    return indices - 1


def read_benchmark_shape(mesh: Path, vts: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One shape's (V, F) as the file gives it, checked to be a sound manifold triangle mesh, and
    its reference points (0-based)."""
    try:
        V, F = load_mesh(mesh)
        validate_mesh(V, F, name=str(mesh))
    except MeshError as err:
        raise MeshError(f"{REMESHED_KEY}: {err}; repair the mesh, or remove it and its .vts") from None
    return V, F, read_reference_points(vts, len(V))


def unit_area(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """V centred on its area-weighted centroid and scaled to total area 1, as the remeshed
    benchmarks are normalised in the projects that report on them (they centre on the vertex mean
    or the centroid; the area-weighted one does not depend on how densely a part is meshed)."""
    areas = face_areas(V, F)
    centroid = (areas[:, None] * V[F].mean(axis=1)).sum(0) / areas.sum()
    return (V - centroid) / np.sqrt(areas.sum())


def reference_labels(source: np.ndarray, target: np.ndarray, source_vertices: int) -> np.ndarray:
    """Each source vertex's corresponding target vertex through the reference points (-1: none):
    vertex source[i] takes target[i]. A vertex at several reference points takes the first one's
    (the metric still runs over every reference point)."""
    return first_at_each_vertex(source, target, source_vertices, -1, np.int64)


def first_at_each_vertex(vertices: np.ndarray, values: np.ndarray, count: int, fill, dtype) -> np.ndarray:
    """(count,) of `dtype`: at each vertex that `vertices` names, the value of its first occurrence
    in `values` (vertices[i] takes values[i]); `fill` at the others."""
    out = np.full(count, fill, dtype=dtype)
    first = np.unique(vertices, return_index=True)[1]
    out[vertices[first]] = values[first]
    return out
