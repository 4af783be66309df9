"""Source meshes and k-ring patches on real CGAL demo meshes (Debian's libcgal-demo must be
installed: a missing archive fails these tests with the install hint rather than skipping them)."""

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components, shortest_path

from sn.geometry import dirac
from sn.geometry.mesh import MeshError, normalise, triangle_quality, validate_mesh
from sn.geometry.patches import PatchParams, grow_ring_patch, random_patch
from sn.geometry.sources import list_mesh_folder, load_cgal_mesh, prepare_source


def adjacency(F, n):
    i, j = F[:, [0, 1, 2]].ravel(), F[:, [1, 2, 0]].ravel()
    A = sp.coo_matrix((np.ones(len(i)), (i, j)), shape=(n, n))
    return (A + A.T).tocsr()


def hop_distance(F, n, source):
    return shortest_path(adjacency(F, n), unweighted=True, indices=source)


def boundary_edge_count(F):
    edges = np.sort(F[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    return int((np.unique(edges, axis=0, return_counts=True)[1] == 1).sum())


def face_set(F):
    return {tuple(f) for f in np.sort(F, axis=1)}


def test_load_cgal_mesh_reads_closed_mesh():
    V, F = load_cgal_mesh("camel")
    assert V.shape == (9770, 3) and F.shape == (19536, 3)
    assert V.dtype == np.float64 and F.dtype == np.int64
    assert boundary_edge_count(F) == 0


def test_load_cgal_mesh_errors_name_the_fix(tmp_path):
    with pytest.raises(MeshError, match="not among .*closest names: camel.*good sources: man"):
        load_cgal_mesh("camell")
    with pytest.raises(MeshError, match="apt-get install libcgal-demo"):
        load_cgal_mesh("camel", archive=tmp_path / "missing.tar.gz")


def test_list_mesh_folder(tmp_path):
    with pytest.raises(MeshError, match="does not exist"):
        list_mesh_folder(tmp_path / "absent")
    with pytest.raises(MeshError, match="holds no"):
        list_mesh_folder(tmp_path)
    for name in ["b.OBJ", "a.ply", "c.off", "notes.txt", "d.stl"]:
        (tmp_path / name).write_text("")
    assert [p.name for p in list_mesh_folder(tmp_path)] == ["a.ply", "b.OBJ", "c.off", "d.stl"]


def edge_lengths(V, F):
    return np.linalg.norm(V[F[:, [1, 2, 0]]] - V[F], axis=2).ravel()


def test_prepare_source_remeshes_evenly_at_the_edge_length(camel):
    V, F = camel
    edges = edge_lengths(V, F)
    assert edges.mean() == pytest.approx(0.01, rel=0.05)
    assert edges.std() / edges.mean() < 0.2  # the CGAL camel's is 0.5
    assert 5000 <= len(V) <= 11000  # near FAUST's 6,890
    assert np.linalg.norm(V.max(0) - V.min(0)) == pytest.approx(1.0, abs=1e-12)
    assert boundary_edge_count(F) == 0
    assert triangle_quality(V, F).min() > 0.3
    validate_mesh(V, F)
    coarse, _ = prepare_source(*load_cgal_mesh("camel"), edge_length=0.02)
    assert len(coarse) == pytest.approx(len(V) / 4, rel=0.1)  # vertices scale as 1/h²
    raw_V, raw_F = load_cgal_mesh("camel")
    kept_V, kept_F = prepare_source(raw_V, raw_F, edge_length=None)  # a user's own sampling
    np.testing.assert_array_equal(kept_F, raw_F)
    np.testing.assert_allclose(kept_V, normalise(raw_V, raw_F))


def test_prepare_source_names_a_bad_mesh_and_checks_the_edge_length():
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]], dtype=float)
    F = np.array([[0, 1, 2], [0, 1, 3], [0, 1, 4]])  # edge 0-1 shared by three faces
    with pytest.raises(MeshError, match="source mesh 'fin'.*non-manifold"):
        prepare_source(V, F, name="source mesh 'fin'")
    with pytest.raises(ValueError, match="edge_length"):
        prepare_source(V, F, edge_length=0.0)


def test_ring_patch_is_the_k_ring_around_the_center(camel):
    V, F = camel
    center, rings = 1234, 15
    Vp, Fp, ids = grow_ring_patch(V, F, center, rings)
    distance = hop_distance(F, len(V), center)

    np.testing.assert_array_equal(Vp, V[ids])
    assert center in ids
    assert distance[ids].max() == rings
    # The patch holds exactly the source faces with all corners inside the k-ring (none of them
    # lies in another component here) and hence every vertex within `rings` hops.
    assert face_set(ids[Fp]) == face_set(F[(distance[F] <= rings).all(axis=1)])
    np.testing.assert_array_equal(ids, np.flatnonzero(distance <= rings))

    assert connected_components(adjacency(Fp, len(Vp)), directed=False)[0] == 1
    assert boundary_edge_count(Fp) > 0
    validate_mesh(Vp, Fp)


def test_one_ring_is_the_vertex_star(camel):
    V, F = camel
    center = 77
    Vp, Fp, ids = grow_ring_patch(V, F, center, 1)
    star = F[(F == center).any(axis=1)]
    assert face_set(ids[Fp]) == face_set(star)
    np.testing.assert_array_equal(ids, np.unique(star))


def test_ring_patch_drops_pieces_touching_it_at_a_vertex():
    # A hexagon fan around vertex 0 plus a triangle hanging off its corner 1: the triangle lies
    # within two rings but shares no edge with the centre's piece, so it and its vertices go.
    angles = np.arange(6) * np.pi / 3
    V = np.vstack([[0, 0, 0], np.c_[np.cos(angles), np.sin(angles), np.zeros(6)], [[2, 0.5, 0], [2, -0.5, 0]]])
    fan = np.c_[np.zeros(6, dtype=np.int64), np.arange(1, 7), np.arange(1, 7) % 6 + 1]
    F = np.vstack([fan, [[1, 7, 8]]])
    Vp, Fp, ids = grow_ring_patch(V, F, 0, 2)
    np.testing.assert_array_equal(ids, np.arange(7))
    assert face_set(ids[Fp]) == face_set(fan)
    validate_mesh(Vp, Fp)


def test_ring_patch_rejects_bad_arguments(camel):
    V, F = camel
    with pytest.raises(MeshError, match="no whole face"):
        grow_ring_patch(V, F, 0, 0)
    with pytest.raises(MeshError, match="not a vertex index"):
        grow_ring_patch(V, F, len(V), 15)


@pytest.mark.parametrize("seed", range(6))
def test_random_patch_is_an_open_manifold_of_faust_size(camel, seed):
    import igl

    V, F = camel
    Vp, Fp = random_patch(V, F, np.random.default_rng(seed))
    assert 300 <= len(Vp) <= 525
    validate_mesh(Vp, Fp)
    assert boundary_edge_count(Fp) > 0
    assert igl.is_vertex_manifold(Fp).all()
    assert connected_components(adjacency(Fp, len(Vp)), directed=False)[0] == 1
    # Decimation keeps the patch at the source's scale (the 15-ring spans about half the mesh).
    assert 0.15 < np.linalg.norm(Vp.max(0) - Vp.min(0)) < 1.0


def test_random_patch_decimates_large_rings(camel):
    V, F = camel
    raw, _ = random_patch(V, F, np.random.default_rng(0), PatchParams(target_vertices=10**6))
    decimated, _ = random_patch(V, F, np.random.default_rng(0))
    assert len(raw) > 600
    assert abs(len(decimated) - 500) <= 25


def test_random_patch_is_reproducible(camel):
    V, F = camel
    first = random_patch(V, F, np.random.default_rng(5))
    second = random_patch(V, F, np.random.default_rng(5))
    np.testing.assert_array_equal(first[0], second[0])
    np.testing.assert_array_equal(first[1], second[1])


def test_random_patch_fails_clearly_when_impossible(camel):
    V, F = camel
    with pytest.raises(MeshError, match="found no 15-ring patch"):
        random_patch(V, F, np.random.default_rng(0), PatchParams(min_vertices=5000), max_tries=3)


def test_triangle_quality_is_one_for_equilateral_and_small_for_slivers():
    V = np.array([[0, 0, 0], [1, 0, 0], [0.5, np.sqrt(3) / 2, 0], [0.5, 1e-4, 0]], dtype=float)
    quality = triangle_quality(V, np.array([[0, 1, 2], [0, 1, 3]]))
    assert quality[0] == pytest.approx(1.0)
    assert quality[1] < 1e-3


def test_random_patch_redraws_slivers_of_the_triceratops():
    """The CGAL triceratops has slivers (quality 4e-6) whose patches made Δ reach 1e10; a
    user's source folder may hold such meshes, and remeshing is optional for random_patch."""
    V, F = load_cgal_mesh("triceratops")
    V = normalise(V, F)
    assert triangle_quality(V, F).min() < 1e-4
    slivers = np.flatnonzero(triangle_quality(V, F) < 1e-3)
    near = np.unique(F[slivers])
    # Patches grown right at the slivers: without the check these keep them.
    Vp, Fp, _ = grow_ring_patch(V, F, int(near[0]), 15)
    assert triangle_quality(Vp, Fp).min() < 1e-3
    rng = np.random.default_rng(0)
    worst = min(triangle_quality(*random_patch(V, F, rng)).min() for _ in range(40))
    assert worst >= 0.1
    with pytest.raises(MeshError, match="slivers"):
        random_patch(V, F, rng, PatchParams(min_quality=0.99), max_tries=5)


def test_prepare_source_evens_out_uneven_sampling():
    """dino's shortest edges are 4 % of its median edge, and patches of unevenly sampled held-out
    sources had Δ and D entries far beyond the training sources' range."""
    V, F = load_cgal_mesh("dino")
    ratio = lambda V, F: (lambda e: e.min() / np.median(e))(edge_lengths(V, F))  # noqa: E731
    assert ratio(V, F) < 0.05
    Vp, Fp = prepare_source(V, F)
    assert ratio(Vp, Fp) > 0.3


def test_patch_fields_of_train_and_test_sources_share_one_range(camel):
    """The largest |D| entry of 15-ring patches (∝ 1/shortest edge) of the held-out bull, whose
    raw edge lengths vary most among the CGAL sources, matches the camel's within 25 %."""

    def median_max_dirac(V, F):
        rng = np.random.default_rng(0)
        return np.median([abs(dirac(*random_patch(V, F, rng))[0]).max() for _ in range(8)])

    bull = prepare_source(*load_cgal_mesh("bull"))
    assert median_max_dirac(*bull) == pytest.approx(median_max_dirac(*camel), rel=0.25)
