"""Source meshes for the synthetic datasets: CGAL's demo meshes or a user folder (numpy/libigl only)."""

from __future__ import annotations

import difflib
import tarfile
from pathlib import Path

import numpy as np

from sn.geometry.mesh import MESH_SUFFIXES, MeshError, mesh_arrays, normalise, validate_mesh

CGAL_ARCHIVE = "/usr/share/doc/libcgal-dev/data.tar.gz"
# Closed manifold meshes of the archive with 2.8k-44k vertices, checked to load and validate.
CGAL_SOURCE_MESHES = (
    "man",
    "armadillo",
    "camel",
    "bear",
    "bunny00",
    "refined_elephant",
    "homer",
    "bull",
    "dino",
    "triceratops",
    "elephant",
)
MESH_FOLDER_KEY = "data.source_folder"
_CGAL_MESH_DIR = "data/meshes/"


def load_cgal_meshes(names: list[str], archive: str | Path = CGAL_ARCHIVE) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Read `data/meshes/{name}.off` for every name from Debian's CGAL demo archive, in one
    pass over the compressed archive and without unpacking it to disk."""
    import trimesh

    archive = Path(archive)
    if not archive.is_file():
        raise MeshError(
            f"CGAL mesh archive {archive} not found; install Debian's libcgal-demo "
            f"(apt-get install libcgal-demo), or set {MESH_FOLDER_KEY} to a folder of meshes"
        )
    wanted = {f"{_CGAL_MESH_DIR}{name}.off": name for name in names}
    meshes, available = {}, []
    with tarfile.open(archive, "r:gz") as tar:
        for member in tar:  # sequential: a gzip stream cannot seek back cheaply
            if member.name.startswith(_CGAL_MESH_DIR) and member.name.endswith(".off"):
                available.append(Path(member.name).stem)
            if member.name not in wanted:
                continue
            mesh = trimesh.load(tar.extractfile(member), file_type="off", process=False, force="mesh")
            meshes[wanted[member.name]] = mesh_arrays(mesh, name=f"{archive}:{member.name}")
    for name in names:
        if name not in meshes:
            closest = difflib.get_close_matches(name, available, n=5)
            raise MeshError(
                f"mesh {name!r} is not among the {len(available)} meshes in {archive}; "
                f"closest names: {', '.join(closest) or 'none'}; good sources: "
                f"{', '.join(CGAL_SOURCE_MESHES)}"
            )
    return meshes


def load_cgal_mesh(name: str, archive: str | Path = CGAL_ARCHIVE) -> tuple[np.ndarray, np.ndarray]:
    """One mesh of the CGAL demo archive (see load_cgal_meshes)."""
    return load_cgal_meshes([name], archive)[name]


def list_mesh_folder(folder: str | Path) -> list[Path]:
    """Sorted OBJ/PLY/OFF/STL files directly inside `folder` (e.g. MPI-FAUST registrations)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise MeshError(f"mesh folder {folder} does not exist; check {MESH_FOLDER_KEY} in your config")
    paths = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in MESH_SUFFIXES)
    if not paths:
        raise MeshError(
            f"mesh folder {folder} holds no {'/'.join(MESH_SUFFIXES)} files; check {MESH_FOLDER_KEY} in your config"
        )
    return paths


def prepare_source(
    V: np.ndarray, F: np.ndarray, edge_length: float | None = 0.01, iterations: int = 10, name: str = "source mesh"
) -> tuple[np.ndarray, np.ndarray]:
    """Scale to a unit bounding-box diagonal and remesh isotropically (Botsch & Kobbelt 2004,
    gpytoolbox's `remesh_botsch`, projected onto the input) to edges of `edge_length`; with
    `edge_length=None` the mesh keeps its own sampling (e.g. FAUST's, which is already even).

    The paper's FAUST meshes are evenly sampled at one resolution; the CGAL meshes are not.
    Since |D| grows as 1/h and |Δ| as 1/h², uneven sources gave held-out patches whose Δ and D
    entries lay beyond the training range, where BatchNorm's running statistics amplified them block
    after block. One edge length keeps every source's Δ and D in one range; 0.01 gives about
    FAUST's vertex count (docs/results/performance.md, design measurements).
    """
    if edge_length is not None and not 0 < edge_length < 0.5:
        raise ValueError(
            f"edge_length is relative to the unit bounding-box diagonal and must be in (0, 0.5), got {edge_length}"
        )
    F = np.ascontiguousarray(F, dtype=np.int64)
    # The remesher assumes a valid manifold: check first so a bad file fails with its name.
    validate_mesh(V, F, name=name)
    V = normalise(np.ascontiguousarray(V, dtype=np.float64), F)
    if edge_length is None:
        return V, F
    import gpytoolbox

    V, F = gpytoolbox.remesh_botsch(V, F.astype(np.int32), i=iterations, h=edge_length, project=True)
    F = np.ascontiguousarray(F, dtype=np.int64)
    V = normalise(np.ascontiguousarray(V, dtype=np.float64), F)
    validate_mesh(V, F, name=f"{name} after remeshing")
    return V, F


# The meshes that sn.bench measures on, prepared at the default edge length.
BENCH_SOURCES = ("camel", "man", "armadillo", "bear")


def benchmark_sources() -> list[tuple[np.ndarray, np.ndarray]]:
    """The BENCH_SOURCES meshes, normalised and remeshed by prepare_source."""
    return [prepare_source(*mesh) for mesh in load_cgal_meshes(list(BENCH_SOURCES)).values()]
