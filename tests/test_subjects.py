"""Subjects of a shape family: drawn shapes (per-axis scales and bulges), their distortions, and the flipped and
self-intersecting face checks that keep them sound."""

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from sn.errors import ConfigError
from sn.geometry.correspondence import PoseParams, arap_pose, edge_distortion
from sn.geometry.mesh import face_edges, face_normals
from sn.geometry.subjects import (
    SubjectParams,
    area_distortion,
    flipped_faces,
    self_intersecting_faces,
    subject_shape,
)

# The poses these checks were written for: 25 degrees, near-isometric (the data's default is stronger).
NEAR_ISOMETRIC = PoseParams(max_angle=25.0)


@pytest.fixture(scope="module")
def man():
    from sn.geometry.sources import load_cgal_mesh, prepare_source

    return prepare_source(*load_cgal_mesh("man"), edge_length=0.015)


def _rotation(degrees: float, axis=(1.0, 2.0, -0.5)) -> np.ndarray:
    return Rotation.from_rotvec(np.deg2rad(degrees) * np.asarray(axis) / np.linalg.norm(axis)).as_matrix()


def _naively_flipped(V0, V1, F) -> np.ndarray:
    """Faces whose normals oppose without removing the local rotation (what flipped_faces must not do)."""
    return np.einsum("fi,fi->f", face_normals(V0, F), face_normals(V1, F)) <= 0


def _brute_force_self_intersections(V, F) -> np.ndarray:
    """Every edge against every face sharing no vertex with it, by signed volumes (not Möller–Trumbore)."""
    edges = np.unique(face_edges(F), axis=0)
    e, f = (index.ravel() for index in np.meshgrid(np.arange(len(edges)), np.arange(len(F)), indexing="ij"))
    keep = ~(edges[e, :, None] == F[f, None, :]).any((1, 2))
    e, f = e[keep], f[keep]
    p, q = V[edges[e, 0]], V[edges[e, 1]]
    a, b, c = (V[F[f, k]] for k in range(3))

    def volume(w, x, y, z):
        return np.einsum("ij,ij->i", np.cross(x - w, y - w), z - w)

    sides = np.stack([volume(p, q, a, b), volume(p, q, b, c), volume(p, q, c, a)], axis=1)
    crosses = (volume(a, b, c, p) * volume(a, b, c, q) < 0) & ((sides > 0).all(1) | (sides < 0).all(1))
    flagged = np.zeros(len(F), dtype=bool)
    flagged[f[crosses]] = True
    crossing_edges = edges[e[crosses]]
    for corner in range(3):
        face_edge = np.sort(F[:, [corner, (corner + 1) % 3]], axis=1)
        flagged |= (face_edge[:, None, :] == crossing_edges[None]).all(2).any(1)
    return flagged


@pytest.fixture(scope="module")
def sphere():
    sphere = trimesh.creation.icosphere(subdivisions=3)
    return np.array(sphere.vertices), np.asarray(sphere.faces, dtype=np.int64)


@pytest.fixture(scope="module")
def subjects(man):
    V, F = man
    return [subject_shape(V, F, np.random.default_rng(seed), SubjectParams()) for seed in range(5)]


def test_subjects_change_proportions_not_size_or_connectivity(man, subjects):
    V = man[0]
    for U in subjects:
        assert U.shape == V.shape and np.isfinite(U).all()
        proportions = np.ptp(U, axis=0) / np.ptp(V, axis=0)
        assert proportions.max() / proportions.min() > 1.05, "the per-axis scales differ"
        assert np.prod(proportions) == pytest.approx(1, abs=0.02), "and keep the overall size"


def test_subjects_are_far_from_isometric_and_the_dataset_keeps_only_sound_ones(man, subjects):
    from sn.data.shapes import sound_draw

    V, F = man
    pose = arap_pose(V, F, np.random.default_rng(0), NEAR_ISOMETRIC)
    assert edge_distortion(V, pose, F) < 0.05
    edge = [edge_distortion(V, U, F) for U in subjects]
    area = [area_distortion(V, U, F) for U in subjects]
    # The random per-axis scales carry most of the distortion, so it varies from subject to subject: the
    # designed range is that of its mean.
    assert 0.06 < np.mean(edge) < 0.15 and 0.1 < np.mean(area) < 0.25
    assert min(edge) > 1.2 * edge_distortion(V, pose, F) and np.mean(edge) > 3 * edge_distortion(V, pose, F)
    # The bulges change the shape beyond the scales: local thickening and thinning changes areas.
    bulged = [subject_shape(V, F, np.random.default_rng(seed), SubjectParams(scale_spread=0.0)) for seed in range(5)]
    assert np.mean([area_distortion(V, U, F) for U in bulged]) > 0.02
    for seed in range(5):
        rng = np.random.default_rng(seed)
        U, checks = sound_draw(lambda: subject_shape(V, F, rng, SubjectParams()), V, F, "man", "")
        assert not flipped_faces(V, U, F).any() and not self_intersecting_faces(U, F).any()


def test_the_same_seed_gives_the_same_subject(man, subjects):
    V, F = man
    np.testing.assert_array_equal(subject_shape(V, F, np.random.default_rng(0), SubjectParams()), subjects[0])
    assert not np.allclose(subjects[0], subjects[1])


@pytest.mark.parametrize(
    "key, value",
    [
        ("scale_spread", -0.1),
        ("bulges", -1),
        ("bulge_radius", 0.0),
        ("bulge_amplitude", 0.5),
        ("bulge_amplitude", -0.01),
    ],
)
def test_bad_subject_params_name_their_keys(key, value):
    with pytest.raises(ConfigError, match=f"data.subject.{key}"):
        SubjectParams(**{key: value})


def test_area_distortion_is_zero_for_rigid_motions_and_counts_area_changes(man):
    V, F = man
    assert area_distortion(V, V @ _rotation(70).T + 1.0, F) == pytest.approx(0, abs=1e-12)
    assert area_distortion(V, 2 * V, F) == pytest.approx(3)


def test_rigid_motions_and_mirrored_smooth_surfaces_flip_no_face(man, sphere):
    V, F = man
    rotated = V @ _rotation(150).T + [0.3, -0.2, 0.1]
    assert not flipped_faces(V, V, F).any()
    assert not flipped_faces(V, rotated, F).any()
    assert _naively_flipped(V, rotated, F).mean() > 0.3
    # A mirrored surface is, patch by patch, a rotated copy turned over, so nothing folds; comparing normals
    # without removing the local rotation would call about half the faces flipped.
    S, SF = sphere
    assert not flipped_faces(S, S * [-1, 1, 1], SF).any()
    assert _naively_flipped(S, S * [-1, 1, 1], SF).mean() > 0.3
    # Where the patch around a face is deeper than wide (the man's fingers and nose) the best rotation keeps the
    # depth instead of turning the patch over, and the face counts as flipped.
    assert flipped_faces(V, V * [-1, 1, 1], F).mean() < 0.01


def _swapped(V, a, b):
    U = V.copy()
    U[[a, b]] = V[[b, a]]
    return U


def test_a_folded_face_is_flipped_and_nothing_else(man, sphere):
    V, F = man
    face = 1234
    a, b, c = F[face]
    on_edge = np.isin(F, a).any(1) & np.isin(F, b).any(1)  # swapping a and b turns over both faces of edge ab
    np.testing.assert_array_equal(flipped_faces(V, _swapped(V, a, b), F), on_edge)
    np.testing.assert_array_equal(flipped_faces(V, _swapped(V, a, b) @ _rotation(120).T, F), on_edge)
    folded = V.copy()  # a mirrored across the line through b and c, in the face's plane
    along = (V[c] - V[b]) / np.linalg.norm(V[c] - V[b])
    folded[a] = 2 * (V[b] + np.dot(V[a] - V[b], along) * along) - V[a]
    flipped = flipped_faces(V, folded, F)
    assert flipped[face] and not flipped[~np.isin(F, a).any(1)].any()
    S, SF = sphere
    a, b = SF[0, :2]
    on_edge = np.isin(SF, a).any(1) & np.isin(SF, b).any(1)
    np.testing.assert_array_equal(flipped_faces(S, _swapped(S, a, b) * [-1, 1, 1], SF), on_edge)


def test_sound_meshes_do_not_self_intersect(man, sphere):
    assert not self_intersecting_faces(*man).any()
    assert not self_intersecting_faces(*sphere).any()


def test_crossing_triangles_self_intersect():
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0.2, 0.2, -0.5], [0.3, 0.2, 0.5], [0.2, 0.3, 0.5]], dtype=float)
    F = np.array([[0, 1, 2], [3, 4, 5]])
    np.testing.assert_array_equal(self_intersecting_faces(V, F), [True, True])
    V[3:, 2] += 1.0  # the second triangle lifted clear of the first
    np.testing.assert_array_equal(self_intersecting_faces(V, F), [False, False])


def test_a_vertex_pushed_through_the_far_side_self_intersects():
    sphere = trimesh.creation.icosphere(subdivisions=2)
    V, F = np.array(sphere.vertices), np.asarray(sphere.faces, dtype=np.int64)
    V[0] *= -1.2  # beyond its antipode: its fan now pierces the far side
    flagged = self_intersecting_faces(V, F)
    fan = np.isin(F, 0).any(1)
    assert flagged[fan].all()
    far_side = V[F].mean(1) @ V[0] > 0.5
    assert flagged[far_side].any() and not flagged[~fan & ~far_side].any()
    np.testing.assert_array_equal(flagged, _brute_force_self_intersections(V, F))


def test_self_intersections_match_a_brute_force_check_on_a_crumpled_sphere():
    sphere = trimesh.creation.icosphere(subdivisions=2)
    V, F = np.array(sphere.vertices), np.asarray(sphere.faces, dtype=np.int64)
    V += 0.25 * np.random.default_rng(0).standard_normal(V.shape)  # edges are about 0.3 long
    flagged = self_intersecting_faces(V, F)
    assert 10 < flagged.sum() < len(F)
    np.testing.assert_array_equal(flagged, _brute_force_self_intersections(V, F))
