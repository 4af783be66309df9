"""Triangle mesh I/O, validation and normalisation (numpy only)."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from sn.errors import UserError

MESH_SUFFIXES = (".obj", ".ply", ".off", ".stl")
MAX_COORDINATE = 1e100
log = logging.getLogger(__name__)


class MeshError(UserError, ValueError):
    """A mesh that cannot be used; the message names the mesh and the fix."""


def declared_vertices(path: str | Path) -> int | None:
    """The vertex count that a mesh file states before its data, read without parsing the rest: OFF's
    and PLY's header counts, the `v` lines of an OBJ; None where the file states none (STL, or a
    header this does not read), and load_mesh then says what is wrong."""
    path = Path(path)
    suffix = path.suffix.lower()
    try:
        with open(path, "rb") as file:
            if suffix == ".obj":
                count, tail = 0, b"\n"  # a line break before the first line; 2 bytes: none counted twice
                while chunk := file.read(1 << 22):
                    joined = tail + chunk
                    count += joined.count(b"\nv ") + joined.count(b"\nv\t")
                    tail = joined[-2:]
                return count
            if suffix == ".off":
                words: list[bytes] = []
                for line in file:
                    words += line.split(b"#")[0].split()
                    if len(words) >= 2:
                        break
                words = words[1:] if words and words[0].upper().endswith(b"OFF") else words
                return int(words[0]) if words else None
            if suffix == ".ply":
                for line in file:
                    fields = line.split()
                    if fields[:2] == [b"element", b"vertex"] and len(fields) == 3:
                        return int(fields[2])
                    if fields[:1] == [b"end_header"]:
                        return None
    except (OSError, ValueError, IndexError):
        return None
    return None


def load_mesh(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read an OBJ/PLY/OFF/STL triangle mesh as (V float64 (n,3), F int64 (m,3)).

    Vertices are kept in file order (no merging), so per-vertex labels such as
    FAUST registrations stay aligned with the file.
    """
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise MeshError(f"mesh file {path} does not exist")
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise MeshError(f"mesh file {path} has unsupported suffix; use one of {MESH_SUFFIXES}")
    try:
        # maintain_order stops trimesh from splitting OBJ vertices at texture/normal seams.
        mesh = trimesh.load(path, process=False, force="mesh", maintain_order=True)
    except Exception as err:  # trimesh raises many types for malformed files
        raise MeshError(f"mesh file {path} could not be parsed: {err}") from err
    if path.suffix.lower() == ".stl":
        mesh.merge_vertices()  # STL stores every triangle's corners separately; weld them into one surface
    elif is_triangle_soup(mesh.vertices, mesh.faces):
        welded = len(mesh.vertices)
        mesh.merge_vertices()
        log.warning(
            f"{path}: a triangle soup (every face has corners of its own, {welded} vertices); welded "
            f"coincident corners into {len(mesh.vertices)} vertices, so vertex order is not the file's"
        )
    if len(mesh.faces) == 0:
        raise MeshError(
            f"mesh file {path} has no faces ({len(mesh.vertices)} vertices): sn reads triangle meshes, "
            "not point clouds; export the mesh with its faces"
        )
    declared = declared_face_count(path)
    if declared is not None and len(mesh.faces) > declared:
        log.warning(
            f"{path}: its {declared} faces include polygons of more than 3 corners, split into "
            f"{len(mesh.faces)} triangles"
        )
    return mesh_arrays(mesh, name=str(path))


def is_triangle_soup(V: np.ndarray, F: np.ndarray) -> bool:
    """Whether no two faces share a vertex though corners coincide: an unwelded surface."""
    F = np.asarray(F)
    if F.size == 0 or len(np.unique(F)) != F.size:
        return False
    return len(np.unique(np.asarray(V), axis=0)) < len(V)


def declared_face_count(path: Path) -> int | None:
    """The number of faces (polygons of any size) that an OBJ, OFF or PLY file declares, from its
    text (a PLY's header is text even when its body is binary); None for other formats."""
    suffix = path.suffix.lower()
    try:
        if suffix == ".obj":
            with open(path, errors="replace") as fh:
                return sum(line.startswith("f ") for line in fh)
        if suffix == ".off":
            with open(path, errors="replace") as fh:
                words = " ".join(line.split("#")[0] for line in fh.readlines()[:3]).split()
            counts = words[1:] if words and words[0].endswith("OFF") else words
            return int(counts[1])
        if suffix == ".ply":
            with open(path, "rb") as fh:
                for line in fh:
                    if line.startswith(b"element face"):
                        return int(line.split()[2])
                    if line.startswith(b"end_header"):
                        return None
    except (OSError, ValueError, IndexError):
        return None
    return None


def mesh_arrays(mesh, name: str) -> tuple[np.ndarray, np.ndarray]:
    """(V float64, F int64) of a loaded trimesh.Trimesh, validated under `name`."""
    V = np.ascontiguousarray(mesh.vertices, dtype=np.float64)
    F = np.ascontiguousarray(mesh.faces, dtype=np.int64)
    validate_mesh(V, F, name=name)
    return V, F


def cross_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross products of two (m, 3) arrays."""
    # Several times faster than np.cross on (m, 3) arrays.
    return np.stack(
        [
            a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1],
            a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2],
            a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0],
        ],
        axis=1,
    )


def face_normals(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Each face's normal by the right-hand rule, of length twice its area, (m, 3)."""
    return cross_rows(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])


def face_areas(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Area of each triangle, (m,) float64."""
    normals = face_normals(np.asarray(V, dtype=np.float64), F)
    return 0.5 * np.sqrt(np.einsum("ij,ij->i", normals, normals))


def _edge_vectors_and_areas(V: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    e1, e2 = V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]
    normals = cross_rows(e1, e2)
    return e1, e2, 0.5 * np.sqrt(np.einsum("ij,ij->i", normals, normals))


def face_edges(F: np.ndarray) -> np.ndarray:
    """(3m, 2): the three edges of each face in turn, each as (lower, higher) vertex index."""
    return np.sort(F[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)


def edge_face_counts(F: np.ndarray) -> np.ndarray:
    """How many faces use each distinct edge of F (1: boundary, 2: interior, more: non-manifold)."""
    return np.unique(face_edges(F), axis=0, return_counts=True)[1]


def validate_mesh(V: np.ndarray, F: np.ndarray, name: str = "mesh", min_area: float = 0.0) -> None:
    """Raise MeshError unless (V, F) is a finite, edge-manifold triangle mesh without
    degenerate faces or unreferenced vertices."""
    if V.ndim != 2 or V.shape[1] != 3 or len(V) == 0:
        raise MeshError(f"{name}: vertices must be a non-empty (n, 3) array, got shape {V.shape}")
    if F.ndim != 2 or F.shape[1] != 3 or len(F) == 0:
        raise MeshError(
            f"{name}: faces must be a non-empty (m, 3) triangle array, got shape {F.shape}; "
            "triangulate quads or polygons first"
        )
    if not np.isfinite(V).all():
        raise MeshError(f"{name}: {int((~np.isfinite(V)).any(1).sum())} vertices have NaN/inf coordinates")
    # Squared lengths (areas, cotangents) must stay finite in float64, with room for products of them.
    if np.abs(V).max() > MAX_COORDINATE:
        raise MeshError(
            f"{name}: coordinates reach {np.abs(V).max():.3g}, beyond {MAX_COORDINATE:.0e}, where areas "
            "overflow; rescale the mesh (its units)"
        )
    if F.min() < 0 or F.max() >= len(V):
        raise MeshError(f"{name}: face indices must lie in [0, {len(V)}), found [{F.min()}, {F.max()}]")
    if (F[:, 0] == F[:, 1]).any() or (F[:, 1] == F[:, 2]).any() or (F[:, 0] == F[:, 2]).any():
        raise MeshError(f"{name}: faces repeat a vertex; remove degenerate faces")
    check_face_areas(V, _edge_vectors_and_areas(V, F)[2], name=name, min_area=min_area)
    check_vertices_referenced(np.bincount(F.ravel(), minlength=len(V)), name=name)
    counts = edge_face_counts(F)
    if (counts > 2).any():
        raise MeshError(
            f"{name}: {int((counts > 2).sum())} edges are shared by more than two faces "
            "(non-manifold); Δ and D need an edge-manifold mesh"
        )


def check_face_areas(V: np.ndarray, areas: np.ndarray, name: str = "mesh", min_area: float = 0.0) -> None:
    """MeshError if a face's area is zero relative to the mesh size (so that nearly collinear
    faces, area ~1e-20 rather than exactly 0, are caught too): the cotangent weights and the
    Dirac operator divide by it."""
    extent = max(float(np.ptp(V[:, axis])) for axis in range(V.shape[1]))  # per column: faster than axis=0
    tiny = areas <= max(min_area, 1e-14 * extent**2)
    if tiny.any():
        raise MeshError(
            f"{name}: {int(tiny.sum())} faces have zero area (first: face {int(np.argmax(tiny))}); "
            "remove or collapse degenerate triangles"
        )


def check_vertices_referenced(vertex_weights: np.ndarray, name: str = "mesh") -> None:
    """MeshError if a vertex lies on no face, i.e. its weight is 0: its face count, or its mass
    once the face areas are known to be positive. It would get zero mass, and Δ = M⁻¹(U − W)
    divides by it."""
    used = vertex_weights > 0
    if not used.all():
        raise MeshError(
            f"{name}: {int((~used).sum())} vertices are not referenced by any face "
            f"(first: vertex {int(np.argmin(used))}); remove unreferenced vertices"
        )


def grid_mesh(side: int, heights: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """A regular side x side grid over [0, 1]², each cell split into two triangles counter-clockwise
    seen from +z, with z = heights (side, side) (flat when None): an open height-field mesh."""
    if side < 2:
        raise ValueError(f"a grid needs at least 2 vertices per side, got {side}")
    u, v = np.meshgrid(np.linspace(0.0, 1.0, side), np.linspace(0.0, 1.0, side), indexing="ij")
    z = np.zeros_like(u) if heights is None else np.asarray(heights, dtype=np.float64)
    V = np.stack([u.ravel(), v.ravel(), z.ravel()], axis=1)
    index = np.arange(side * side).reshape(side, side)
    a, b, c, d = index[:-1, :-1].ravel(), index[1:, :-1].ravel(), index[1:, 1:].ravel(), index[:-1, 1:].ravel()
    F = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return V, F


def mean_edge_length(V: np.ndarray, F: np.ndarray) -> float:
    """The mean over faces of their three edge lengths (interior edges count twice)."""
    return float(np.linalg.norm(V[F] - V[np.roll(F, 1, axis=1)], axis=2).mean())


def triangle_quality(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """4√3·area / (sum of squared edge lengths) per face: 1 for equilateral, → 0 for slivers."""
    e1, e2, area = _edge_vectors_and_areas(V, F)
    squared = (e1 * e1).sum(1) + (e2 * e2).sum(1) + ((e2 - e1) ** 2).sum(1)
    return 4.0 * np.sqrt(3.0) * area / squared


def normalise(V: np.ndarray, F: np.ndarray, diagonal: float = 1.0) -> np.ndarray:
    """Centre on the area-weighted centroid and scale the bounding-box diagonal to `diagonal`."""
    areas = _edge_vectors_and_areas(V, F)[2]
    centroid = (areas[:, None] * V[F].mean(axis=1)).sum(0) / areas.sum()
    extent = np.linalg.norm(V.max(0) - V.min(0))
    return (V - centroid) * (diagonal / extent)


def write_mesh(path: str | Path, V: np.ndarray, F: np.ndarray, colours: np.ndarray | None = None) -> Path:
    """Write (V, F) as a PLY (or any trimesh format, by suffix), with per-vertex RGB colours in
    [0, 1] when given."""
    import trimesh

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    mesh = trimesh.Trimesh(np.asarray(V, dtype=np.float64), np.asarray(F, dtype=np.int64), process=False)
    if colours is not None:
        rgb = np.clip(np.round(255 * np.asarray(colours)[:, :3]), 0, 255).astype(np.uint8)
        mesh.visual.vertex_colors = np.concatenate([rgb, np.full((len(rgb), 1), 255, np.uint8)], axis=1)
    mesh.export(path)
    return path
