"""Mesh I/O, validation and normalisation (sn.geometry.mesh)."""

import numpy as np
import pytest
import trimesh

from sn.geometry import MeshError, load_mesh, normalise, validate_mesh


@pytest.fixture
def shuffled_sphere() -> tuple[np.ndarray, np.ndarray]:
    """Closed mesh whose vertex order is deliberately not spatial, so reordering would show."""
    sphere = trimesh.creation.icosphere(subdivisions=1)
    order = np.random.default_rng(0).permutation(len(sphere.vertices))
    V = np.asarray(sphere.vertices, dtype=np.float64)[order] * [1.0, 2.0, 0.5] + [3.0, -1.0, 2.0]
    F = np.argsort(order)[np.asarray(sphere.faces, dtype=np.int64)]
    return V, F


def _xyz(point) -> str:
    return " ".join(f"{coordinate:.17g}" for coordinate in point)  # 17 digits round-trip float64 exactly


def _write_obj(path, V, F):
    lines = [f"v {_xyz(p)}" for p in V] + [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in F]
    path.write_text("\n".join(lines) + "\n")


def _write_off(path, V, F):
    lines = ["OFF", f"{len(V)} {len(F)} 0"] + [_xyz(p) for p in V] + [f"3 {a} {b} {c}" for a, b, c in F]
    path.write_text("\n".join(lines) + "\n")


def _write_ply(path, V, F):
    header = [
        "ply",
        "format ascii 1.0",
        f"element vertex {len(V)}",
        "property double x",
        "property double y",
        "property double z",
        f"element face {len(F)}",
        "property list uchar int vertex_indices",
        "end_header",
    ]
    lines = header + [_xyz(p) for p in V] + [f"3 {a} {b} {c}" for a, b, c in F]
    path.write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize("suffix, writer", [(".obj", _write_obj), (".off", _write_off), (".ply", _write_ply)])
def test_load_mesh_round_trips_in_file_order(tmp_path, shuffled_sphere, suffix, writer):
    V, F = shuffled_sphere
    path = tmp_path / f"sphere{suffix}"
    writer(path, V, F)
    V_loaded, F_loaded = load_mesh(path)
    assert V_loaded.dtype == np.float64 and F_loaded.dtype == np.int64
    np.testing.assert_array_equal(V_loaded, V)
    np.testing.assert_array_equal(F_loaded, F)


def test_load_mesh_keeps_obj_vertices_at_texture_seams(tmp_path):
    # Vertex 2 has different texture coordinates in its two faces; it must stay one vertex.
    (tmp_path / "seam.obj").write_text(
        "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nvt 0 0\nvt 1 0\nvt 0 1\nvt 1 1\nvt 0.5 0.5\nf 1/1 2/2 3/3\nf 2/5 4/4 3/3\n"
    )
    V, F = load_mesh(tmp_path / "seam.obj")
    np.testing.assert_array_equal(V, [[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]])
    np.testing.assert_array_equal(F, [[0, 1, 2], [1, 3, 2]])


def test_load_mesh_welds_stl_triangles(tmp_path, shuffled_sphere):
    V, F = shuffled_sphere
    path = tmp_path / "sphere.stl"
    trimesh.Trimesh(V, F, process=False).export(path)
    V_loaded, F_loaded = load_mesh(path)
    assert len(V_loaded) == len(V) and len(F_loaded) == len(F)  # STL stores 3 corners per face
    assert trimesh.Trimesh(V_loaded, F_loaded, process=False).is_watertight


def test_load_mesh_missing_file_names_it(tmp_path):
    with pytest.raises(MeshError, match="nowhere.obj.*does not exist"):
        load_mesh(tmp_path / "nowhere.obj")


@pytest.mark.parametrize("suffix", [".obj", ".off", ".ply"])
def test_a_mesh_file_without_faces_is_named_as_such(tmp_path, suffix):
    path = tmp_path / f"points{suffix}"
    if suffix == ".ply":
        trimesh.PointCloud(np.random.default_rng(0).random((5, 3))).export(path)
    else:
        path.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n" if suffix == ".obj" else "OFF\n3 0 0\n0 0 0\n1 0 0\n0 1 0\n")
    with pytest.raises(MeshError, match=f"mesh file {path} has no faces .*not point clouds"):
        load_mesh(path)


def test_load_mesh_unsupported_suffix_names_file(tmp_path):
    path = tmp_path / "points.xyz"
    path.write_text("0 0 0\n")
    with pytest.raises(MeshError, match="points.xyz.*unsupported suffix"):
        load_mesh(path)


def test_load_mesh_malformed_file_raises_mesh_error(tmp_path):
    path = tmp_path / "broken.off"
    path.write_text("OFF\n3 1\n0 0\n")
    with pytest.raises(MeshError, match="broken.off"):
        load_mesh(path)


# --- validate_mesh ----------------------------------------------------------------------------


def _square():
    """Two triangles sharing the edge (0, 2)."""
    V = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, 1.0, 0.0]])
    F = np.array([[0, 1, 2], [0, 2, 3]])
    return V, F


def test_validate_mesh_accepts_good_meshes(shuffled_sphere):
    validate_mesh(*shuffled_sphere, name="sphere")
    validate_mesh(*_square(), name="square")


def _nan_vertex():
    V, F = _square()
    V[1, 2] = np.nan
    return V, F


def _index_out_of_range():
    V, F = _square()
    return V, np.array([[0, 1, 2], [0, 2, 4]])


def _repeated_vertex():
    V, F = _square()
    return V, np.array([[0, 1, 2], [0, 2, 2]])


def _zero_area_face():
    V, F = _square()
    V = np.vstack([V, [0.5, 0.0, 0.0]])  # on the edge (0, 1)
    return V, np.array([[0, 4, 2], [4, 1, 2], [0, 2, 3], [0, 4, 1]])


def _unreferenced_vertex():
    V, F = _square()
    return np.vstack([V, [5.0, 5.0, 5.0]]), F


def _non_manifold_edge():
    V, F = _square()
    V = np.vstack([V, [0.5, 0.5, 1.0]])
    return V, np.vstack([F, [0, 2, 4]])  # a third face on the edge (0, 2)


@pytest.mark.parametrize(
    "make, message",
    [
        (_nan_vertex, r"1 vertices have NaN/inf"),
        (_index_out_of_range, r"face indices must lie in \[0, 4\), found \[0, 4\]"),
        (_repeated_vertex, r"faces repeat a vertex"),
        (_zero_area_face, r"1 faces have zero area \(first: face 3\)"),
        (_unreferenced_vertex, r"1 vertices are not referenced"),
        (_non_manifold_edge, r"1 edges are shared by more than two faces"),
    ],
    ids=["nan", "index", "repeated", "zero-area", "unreferenced", "non-manifold"],
)
def test_validate_mesh_rejects_bad_meshes(make, message):
    V, F = make()
    with pytest.raises(MeshError, match=f"^bad-mesh: {message}"):
        validate_mesh(V, F, name="bad-mesh")


# --- normalise --------------------------------------------------------------------------------


def _area_weighted_centroid(V, F):
    corners = V[F]
    areas = 0.5 * np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)
    return (areas[:, None] * corners.mean(axis=1)).sum(0) / areas.sum()


@pytest.mark.parametrize("diagonal", [1.0, 2.5])
def test_normalise_centres_and_scales(shuffled_sphere, diagonal):
    V, F = shuffled_sphere
    V_unit = normalise(V, F, diagonal=diagonal)
    assert np.linalg.norm(V_unit.max(0) - V_unit.min(0)) == pytest.approx(diagonal, rel=1e-12)
    np.testing.assert_allclose(_area_weighted_centroid(V_unit, F), 0.0, atol=1e-12)
    # A similarity transform: all edge lengths shrink by the same factor.
    ratio = np.linalg.norm(V_unit[F[:, 0]] - V_unit[F[:, 1]], axis=1) / np.linalg.norm(V[F[:, 0]] - V[F[:, 1]], axis=1)
    np.testing.assert_allclose(ratio, ratio[0], rtol=1e-12)
    assert ratio[0] == pytest.approx(diagonal / np.linalg.norm(V.max(0) - V.min(0)), rel=1e-12)


def test_normalise_uses_area_weighted_centroid_not_vertex_mean():
    # Splitting one face of a box at its centroid moves the vertex mean but not the area centroid.
    box = trimesh.creation.box().subdivide().subdivide()
    V, F = np.asarray(box.vertices, dtype=np.float64), np.asarray(box.faces, dtype=np.int64)
    V = np.vstack([V, V[F[0]].mean(0)])
    F = np.vstack(
        [
            np.delete(F, 0, axis=0),
            [[F[0, 0], F[0, 1], len(V) - 1], [F[0, 1], F[0, 2], len(V) - 1], [F[0, 2], F[0, 0], len(V) - 1]],
        ]
    )
    V_unit = normalise(V, F)
    np.testing.assert_allclose(_area_weighted_centroid(V_unit, F), 0.0, atol=1e-12)
    assert np.linalg.norm(V_unit.mean(0)) > 1e-4


def test_the_vertex_count_a_file_declares_is_read_without_parsing_it(tmp_path):
    import trimesh

    from sn.geometry.mesh import declared_vertices

    sphere = trimesh.creation.icosphere(subdivisions=3)  # 642 vertices
    for suffix in ("obj", "off", "ply"):
        sphere.export(tmp_path / f"sphere.{suffix}")
        assert declared_vertices(tmp_path / f"sphere.{suffix}") == 642, suffix
    (tmp_path / "commented.off").write_text("# made by hand\nOFF\n# counts next\n7 3 0\n")
    (tmp_path / "one-line.off").write_text("OFF 9 3 0\n")
    assert declared_vertices(tmp_path / "commented.off") == 7 and declared_vertices(tmp_path / "one-line.off") == 9
    sphere.export(tmp_path / "sphere.stl")
    assert declared_vertices(tmp_path / "sphere.stl") is None  # STL states triangles: load_mesh counts
