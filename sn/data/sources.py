"""Source meshes prepared for dataset generation (normalised and remeshed, see
sn.geometry.sources.prepare_source), cached on disk since remeshing takes seconds per mesh."""

from __future__ import annotations

from collections.abc import Sequence
from importlib.metadata import version
from pathlib import Path

import numpy as np

from sn.data.cache import cached_store, content_key, file_sha256
from sn.geometry import MeshError, load_mesh
from sn.geometry.sources import CGAL_ARCHIVE, list_mesh_folder, load_cgal_meshes, prepare_source

# Bump when preparation changes meaning; this store's own version, so that a change of a
# generator that uses the sources keeps the prepared meshes.
FORMAT_VERSION = 1

SourceMesh = tuple[str, np.ndarray, np.ndarray]


def source_file(name: str, source_folder: str | None, cgal_archive: str | Path = CGAL_ARCHIVE) -> Path:
    """The file that holds source `name`: the CGAL archive, or `<source_folder>/<name>.<suffix>`."""
    if source_folder is None:
        return Path(cgal_archive)
    matches = [p for p in list_mesh_folder(source_folder) if p.stem == name]
    if not matches:
        raise MeshError(
            f"data.source_folder={source_folder} has no mesh named {name!r} "
            "(the data config's source lists name files by stem)"
        )
    if len(matches) > 1:
        raise MeshError(
            f"data.source_folder={source_folder}: {name!r} names {len(matches)} files, "
            f"{', '.join(p.name for p in matches)}; keep one of them"
        )
    return matches[0]


def prepared_sources(
    names: Sequence[str],
    cache_dir: str | Path,
    source_folder: str | None = None,
    cgal_archive: str | Path = CGAL_ARCHIVE,
    edge_length: float | None = 0.01,
    verify: bool = True,
) -> list[SourceMesh]:
    """[(name, V, F)] for each source name, normalised and remeshed to `edge_length`.

    Stored under `<cache_dir>/sources/<key>`, the key covering the names, the edge length, the
    remesher's version and each name's file bytes in name order (the CGAL names share one
    archive, hashed once), so that swapping two files' contents never reuses the store.
    """
    names = list(names)
    files = [source_file(name, source_folder, cgal_archive) for name in names]
    hashes = {f: file_sha256(f) for f in set(files) if f.is_file()}
    key = content_key(FORMAT_VERSION, names, edge_length, version("gpytoolbox"), [hashes.get(f) for f in files])

    def prepare() -> dict[str, np.ndarray]:
        raw = (
            load_cgal_meshes(names, cgal_archive)
            if source_folder is None
            else {name: load_mesh(file) for name, file in zip(names, files)}
        )
        arrays = {}
        for i, name in enumerate(names):
            arrays[f"V{i}"], arrays[f"F{i}"] = prepare_source(
                *raw[name], edge_length=edge_length, name=f"source mesh {name!r}"
            )
        return arrays

    arrays = cached_store(
        Path(cache_dir) / "sources" / key,
        FORMAT_VERSION,
        prepare,
        {"sources": names, "edge_length": edge_length},
        verify,
    )
    return [(name, np.asarray(arrays[f"V{i}"]), np.asarray(arrays[f"F{i}"])) for i, name in enumerate(names)]
