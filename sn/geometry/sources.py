"""Source meshes for the synthetic datasets: CGAL's demo meshes or a user folder (numpy/libigl only)."""
from __future__ import annotations

import difflib
import tarfile
from pathlib import Path

import numpy as np

from sn.geometry.mesh import MESH_SUFFIXES, MeshError, mesh_arrays, normalise, validate_mesh

CGAL_ARCHIVE = "/usr/share/doc/libcgal-dev/data.tar.gz"
# Closed manifold meshes of the archive with 2.8k-44k vertices, checked to load and validate.
CGAL_SOURCE_MESHES = ("man", "armadillo", "camel", "bear", "bunny00", "refined_elephant", "homer",
                      "bull", "dino", "triceratops", "elephant")
MESH_FOLDER_KEY = "data.source_folder"
_CGAL_MESH_DIR = "data/meshes/"


def load_cgal_meshes(names: list[str], archive: str | Path = CGAL_ARCHIVE) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Read `data/meshes/{name}.off` for every name from Debian's CGAL demo archive, in one
    pass over the compressed archive and without unpacking it to disk."""
    import trimesh

    archive = Path(archive)
    if not archive.is_file():
        raise MeshError(f"CGAL mesh archive {archive} not found; install Debian's libcgal-demo "
                        f"(apt-get install libcgal-demo), or set {MESH_FOLDER_KEY} to a folder of meshes")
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
            raise MeshError(f"mesh {name!r} is not among the {len(available)} meshes in {archive}; "
                            f"closest names: {', '.join(closest) or 'none'}; good sources: "
                            f"{', '.join(CGAL_SOURCE_MESHES)}")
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
        raise MeshError(f"mesh folder {folder} holds no {'/'.join(MESH_SUFFIXES)} files; "
                        f"check {MESH_FOLDER_KEY} in your config")
    return paths


def prepare_source(V: np.ndarray, F: np.ndarray, max_vertices: int = 6890,
                   keep_fraction: float = 0.8) -> tuple[np.ndarray, np.ndarray]:
    """Decimate to about min(`max_vertices` (FAUST's resolution), `keep_fraction` of the vertices),
    so that k-ring patches cover a similar fraction of every source, and scale to a unit
    bounding-box diagonal.

    Every source loses at least 1 - keep_fraction of its vertices because libigl collapses the
    shortest edges first, which evens out unevenly sampled meshes: dino's shortest edges are 4 %
    of its median edge, 27 % after. Without this, patches of such regions have D and Δ entries
    several times beyond the training range, and a Dirac model's test loss reached 1e6 on them.
    """
    import igl

    if not 0 < keep_fraction <= 1:
        raise ValueError(f"keep_fraction must be in (0, 1], got {keep_fraction}")
    target = min(max_vertices, int(keep_fraction * len(V)))
    if len(V) > target:
        # A closed mesh has two faces per vertex, so this face budget lands near the target.
        V, F, _, _ = igl.decimate(np.asfortranarray(V), np.asfortranarray(F.astype(np.int32)), 2 * target)
    F = np.ascontiguousarray(F, dtype=np.int64)
    # Normalise after decimating, which moves vertices, so the diagonal is exactly 1.
    V = normalise(np.ascontiguousarray(V, dtype=np.float64), F)
    validate_mesh(V, F, name="prepared source mesh")
    return V, F
