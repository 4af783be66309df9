"""The two deformation measures of Theorem 4.1, per face, against deformations whose measures are
known in closed form."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sn.geometry.deformation import deformation_gradients, deformation_measures
from sn.geometry.mesh import grid_mesh


@pytest.fixture(scope="module")
def sheet():
    V, F = grid_mesh(41)  # the unit square at z = 0, 41 x 41 vertices
    return np.asarray(V, dtype=np.float64), F


def test_a_rigid_motion_measures_zero_on_both(sheet):
    V, F = sheet
    bumpy = V.copy()
    bumpy[:, 2] = 0.1 * np.sin(4 * V[:, 0]) * np.cos(3 * V[:, 1])
    moved = bumpy @ Rotation.random(random_state=2).as_matrix().T + [0.3, -2.0, 5.0]
    measures = deformation_measures(bumpy, moved, F)
    assert measures["metric"].max() < 1e-9 and measures["gradient"].max() < 1e-9


def test_a_uniform_scale_by_s_measures_s_squared_minus_one_and_s_minus_one(sheet):
    V, F = sheet
    for s in (0.5, 1.3, 2.0):
        measures = deformation_measures(V, s * V, F)
        np.testing.assert_allclose(measures["metric"], abs(s * s - 1), rtol=1e-9)
        np.testing.assert_allclose(measures["gradient"], abs(s - 1), rtol=1e-9)


def test_rolling_a_flat_strip_is_near_isometric_but_turns_its_faces(sheet):
    V, F = sheet
    radius = 1 / np.pi  # the unit square rolled into half a cylinder about the y axis
    angle = V[:, 0] / radius
    rolled = np.stack([radius * np.sin(angle), V[:, 1], radius * (1 - np.cos(angle))], axis=1)
    measures = deformation_measures(V, rolled, F)
    # Each face's chords are shorter than its arcs by (1/2 · edge / radius)² / 6: 0.05 % here.
    assert measures["metric"].max() < 1e-3
    assert measures["gradient"].mean() > 0.5, "the faces turn by up to 90 degrees against the best rigid fit"
    # A stretch along x by 1.2 is no isometry: the metric measure is 1.2² - 1 wherever x is stretched.
    stretched = V * [1.2, 1.0, 1.0]
    np.testing.assert_allclose(deformation_measures(V, stretched, F)["metric"], 0.44, rtol=1e-9)


def test_the_deformation_gradient_maps_each_source_edge_onto_its_deformed_edge(sheet):
    V, F = sheet
    rng = np.random.default_rng(0)
    deformed = V + 0.01 * rng.standard_normal(V.shape)
    gradient, frames = deformation_gradients(V, deformed, F)
    for corner in (1, 2):
        edge, moved = V[F[:, corner]] - V[F[:, 0]], deformed[F[:, corner]] - deformed[F[:, 0]]
        np.testing.assert_allclose(np.einsum("mkj,mij,mi->mk", gradient, frames, edge), moved, atol=1e-12)
