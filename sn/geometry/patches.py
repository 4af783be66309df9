"""Topological k-ring patches of a mesh, resampled to a target size (Sec. 6.2's 15-ring patches)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from sn.geometry.mesh import MeshError, edge_face_counts, face_edges, triangle_quality, validate_mesh
from sn.geometry.sources import benchmark_sources


@dataclass(frozen=True)
class PatchParams:
    """How random_patch draws a patch: FAUST's 15-ring patches have ~500 vertices (Sec. 6.2)."""

    rings: int = 15
    """Edge hops from the random centre vertex."""
    target_vertices: int = 500
    """Larger rings are decimated to about this many vertices (at most 5 % more)."""
    min_vertices: int = 300
    """Smaller rings (thin limbs, coarse sources) are redrawn."""
    min_quality: float = 0.1
    """Patches with a sliver (triangle_quality below this) are redrawn: a sliver's Δ and D
    entries lie beyond the training range (docs/results/performance.md, design measurements)."""


def _vertex_adjacency(F: np.ndarray, n: int) -> sp.csr_matrix:
    """Symmetric boolean vertex adjacency of the edges of F."""
    i = F[:, [0, 1, 2]].ravel()
    j = F[:, [1, 2, 0]].ravel()
    A = sp.coo_matrix((np.ones(len(i), dtype=bool), (i, j)), shape=(n, n)).tocsr()
    return (A + A.T).tocsr()


def _within_rings(F: np.ndarray, n: int, center: int, rings: int) -> np.ndarray:
    """Mask of the vertices at most `rings` edge hops from `center`."""
    adjacency = _vertex_adjacency(F, n)
    inside = np.zeros(n, dtype=bool)
    inside[center] = True
    for _ in range(rings):
        # One sparse product grows the region by one ring of neighbours.
        grown = inside | (adjacency @ inside)
        if grown.sum() == inside.sum():
            break
        inside = grown
    return inside


def _edge_connected_components(F: np.ndarray) -> np.ndarray:
    """Component label of each face, faces being linked when they share an edge."""
    _, edge_ids = np.unique(face_edges(F), axis=0, return_inverse=True)
    incidence = sp.csr_matrix((np.ones(len(edge_ids)), (np.repeat(np.arange(len(F)), 3), edge_ids.ravel())))
    return connected_components(incidence @ incidence.T, directed=False)[1]


def grow_ring_patch(V: np.ndarray, F: np.ndarray, center: int, rings: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The `rings`-ring patch around vertex `center`: faces with all three corners within `rings`
    edge hops, restricted to the connected piece holding `center`, compactly reindexed.

    Returns (Vp, Fp, vertex_ids) with Vp = V[vertex_ids].
    """
    if not 0 <= center < len(V):
        raise MeshError(f"ring patch centre {center} is not a vertex index in [0, {len(V)})")
    inside = _within_rings(F, len(V), center, rings)
    faces = F[inside[F].all(axis=1)]
    if len(faces) == 0:
        raise MeshError(f"the {rings}-ring around vertex {center} holds no whole face; use rings >= 1")
    # Every k-ring vertex lies on such a face and these faces are vertex-connected, but pieces that
    # touch the rest only at a vertex would make the patch non-manifold: keep the faces reachable
    # from the centre across shared edges.
    component = _edge_connected_components(faces)
    faces = faces[component == component[np.flatnonzero((faces == center).any(axis=1))[0]]]
    vertex_ids = np.unique(faces)
    new_index = np.full(len(V), -1, dtype=np.int64)
    new_index[vertex_ids] = np.arange(len(vertex_ids))
    return V[vertex_ids], new_index[faces], vertex_ids


def decimated(V: np.ndarray, F: np.ndarray, target_vertices: float) -> tuple[np.ndarray, np.ndarray]:
    """Collapse edges of a mesh (an open patch, or closed) until it has about `target_vertices` vertices."""
    import igl

    counts = edge_face_counts(F)
    boundary = int((counts == 1).sum())
    euler = len(V) - len(counts) + len(F)
    # Euler's formula gives faces = 2 (vertices - euler) - boundary edges; the boundary, a curve,
    # shortens with the square root of the vertex ratio.
    boundary_after = boundary * np.sqrt(target_vertices / len(V))
    max_faces = int(round(2 * (target_vertices - euler) - boundary_after))
    U, G, _, _ = igl.decimate(np.asfortranarray(V), np.asfortranarray(F.astype(np.int32)), max_faces)
    return np.ascontiguousarray(U, dtype=np.float64), np.ascontiguousarray(G, dtype=np.int64)


def _is_open_manifold(F: np.ndarray) -> bool:
    """Edge- and vertex-manifold with at least one boundary edge (a patch, not a closed surface)."""
    import igl

    counts = edge_face_counts(F)
    return bool((counts <= 2).all() and (counts == 1).any() and igl.is_vertex_manifold(F).all())


def random_patch(
    V: np.ndarray, F: np.ndarray, rng: np.random.Generator, params: PatchParams = PatchParams(), max_tries: int = 100
) -> tuple[np.ndarray, np.ndarray]:
    """A `params.rings`-ring patch around a random vertex with at least `params.min_vertices`
    vertices, decimated to about `params.target_vertices` when larger. Patches that are closed,
    non-manifold or degenerate are redrawn, and so are patches with a sliver: their cotangent
    weights and inverse areas explode (|Δ| up to 1e10 on triceratops patches, after which a
    Laplace model's eval-mode loss reached 1e17)."""
    rings, target_vertices, min_vertices, min_quality = (
        params.rings,
        params.target_vertices,
        params.min_vertices,
        params.min_quality,
    )
    for _ in range(max_tries):
        Vp, Fp, _ = grow_ring_patch(V, F, int(rng.integers(len(V))), rings)
        if len(Vp) < min_vertices or not _is_open_manifold(Fp):
            continue
        if len(Vp) > target_vertices:
            # Edge collapses can pinch the boundary or flatten triangles, hence the checks below.
            Vp, Fp = decimated(Vp, Fp, target_vertices)
        if not min_vertices <= len(Vp) <= 1.05 * target_vertices or not _is_open_manifold(Fp):
            continue
        try:
            validate_mesh(Vp, Fp, name="ring patch")
        except MeshError:
            continue
        if triangle_quality(Vp, Fp).min() < min_quality:
            continue
        return Vp, Fp
    raise MeshError(
        f"found no {rings}-ring patch with {min_vertices}-{target_vertices} vertices that is "
        f"an open manifold without slivers (triangle quality < {min_quality}) in {max_tries} "
        f"random tries on a {len(V)}-vertex mesh"
    )


def benchmark_patches(count: int, vertices: int, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    """`count` 15-ring patches of the benchmark sources (in turn), resampled to about `vertices`."""
    sources = benchmark_sources()
    rng = np.random.default_rng(seed)
    params = PatchParams(target_vertices=vertices, min_vertices=int(0.8 * vertices))
    return [random_patch(*sources[i % len(sources)], rng, params) for i in range(count)]
