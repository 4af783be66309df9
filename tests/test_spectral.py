"""Laplace eigenpairs against a dense solve and the sphere's spectrum, and the heat kernel signature's
invariance to rigid motions, scaling, near-isometric poses and remeshing."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
import scipy.sparse.linalg as spla
import trimesh
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from sn.errors import ConfigError
from sn.geometry import spectral
from sn.geometry.correspondence import PoseParams, arap_pose, remesh
from sn.geometry.mesh import MeshError
from sn.geometry.differential import vertex_areas
from sn.geometry.spectral import HKSParams, diffusion_times, heat_kernel_signature, laplace_eigenpairs

# The poses these checks were written for: 25 degrees, near-isometric (the data's default is stronger).
NEAR_ISOMETRIC = PoseParams(max_angle=25.0)


@pytest.fixture(scope="module")
def man():
    from sn.geometry.sources import load_cgal_mesh, prepare_source

    return prepare_source(*load_cgal_mesh("man"), edge_length=0.02)


@pytest.fixture(scope="module")
def man_hks(man):
    return heat_kernel_signature(*man)


def _icosphere(subdivisions: int) -> tuple[np.ndarray, np.ndarray]:
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions)  # radius 1
    return np.asarray(sphere.vertices, dtype=np.float64), np.asarray(sphere.faces, dtype=np.int64)


def _relative_errors(H: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Per vertex: the distance between two signatures over that of the reference."""
    return np.linalg.norm(H - reference, axis=1) / np.linalg.norm(reference, axis=1)


def test_eigenpairs_are_non_negative_m_orthonormal_and_match_a_dense_solve(man):
    import igl

    V, F = remesh(*man, 300)
    eigenvalues, eigenvectors = laplace_eigenpairs(V, F, 12)
    assert eigenvalues.shape == (12,) and eigenvectors.shape == (len(V), 12)
    assert abs(eigenvalues[0]) < 1e-9 * eigenvalues[-1] and (eigenvalues[1:] > 0).all()
    assert (np.diff(eigenvalues) >= 0).all()
    masses = vertex_areas(V, F)
    np.testing.assert_allclose(eigenvectors.T @ (masses[:, None] * eigenvectors), np.eye(12), atol=1e-10)
    # An independent reference: libigl's stiffness and barycentric mass, solved densely.
    stiffness = -igl.cotmatrix(V, F).toarray()
    mass = igl.massmatrix(V, F, igl.MASSMATRIX_TYPE_BARYCENTRIC).toarray()
    values, vectors = scipy.linalg.eigh(stiffness, mass, subset_by_index=[0, 11])
    np.testing.assert_allclose(eigenvalues, values, rtol=1e-9, atol=1e-9 * values[-1])
    # The remeshed man's spectrum is simple, so each eigenvector agrees up to sign.
    np.testing.assert_allclose(np.abs(np.sum(eigenvectors * (mass @ vectors), axis=0)), 1, atol=1e-8)


def test_sphere_eigenvalues_converge_to_l_times_l_plus_one_with_multiplicities_2l_plus_1():
    degrees = np.arange(4)
    expected = np.repeat(degrees * (degrees + 1), 2 * degrees + 1).astype(np.float64)  # 0, 2 x3, 6 x5, 12 x7
    errors = []
    for subdivisions in (3, 4):
        eigenvalues, _ = laplace_eigenpairs(*_icosphere(subdivisions), len(expected))
        assert abs(eigenvalues[0]) < 1e-9
        errors.append(np.abs(eigenvalues[1:] / expected[1:] - 1))
    assert errors[1].max() < 0.005
    # Second-order convergence: halving the edges cuts the error about fourfold.
    assert (errors[1] < errors[0] / 3).all()


def test_diffusion_times_follow_sun_ovsjanikov_guibas():
    eigenvalues = np.array([1e-14, 2.0, 5.0, 40.0])
    times = diffusion_times(eigenvalues, HKSParams(eigenpairs=4, times=5))
    np.testing.assert_allclose(times[[0, -1]], [4 * np.log(10) / 40.0, 4 * np.log(10) / 2.0])
    np.testing.assert_allclose(np.diff(np.log(times)), np.log(20.0) / 4)
    with pytest.raises(MeshError, match="task.hks.eigenpairs"):
        diffusion_times(np.zeros(4), HKSParams(eigenpairs=4))


def test_hks_is_normalised_and_invariant_to_rigid_motions_and_scale(man, man_hks):
    V, F = man
    assert man_hks.shape == (len(V), HKSParams().times) and man_hks.dtype == np.float64
    assert (man_hks > 0).all()
    masses = vertex_areas(V, F)
    np.testing.assert_allclose(masses @ man_hks / masses.sum(), 1, rtol=1e-10)  # every column averages 1
    R = Rotation.random(random_state=0).as_matrix()
    moved = heat_kernel_signature(V @ R.T + np.array([0.3, -1.2, 2.0]), F)
    assert _relative_errors(moved, man_hks).max() < 1e-6
    scaled = heat_kernel_signature(3.0 * V, F)
    assert _relative_errors(scaled, man_hks).max() < 1e-6


def test_hks_barely_changes_under_an_arap_pose_but_does_under_a_stretch(man, man_hks):
    V, F = man
    posed = np.median(
        _relative_errors(heat_kernel_signature(arap_pose(V, F, np.random.default_rng(0), NEAR_ISOMETRIC), F), man_hks)
    )
    # A volume-preserving stretch along random axes: as large a change as the pose, but not isometric.
    Q = Rotation.random(random_state=1).as_matrix()
    stretched = (V @ Q.T * np.array([1.5, 1.0, 1 / 1.5])) @ Q
    stretched = np.median(_relative_errors(heat_kernel_signature(stretched, F), man_hks))
    assert posed < 0.02
    assert stretched > 2 * posed


def test_hks_of_a_remeshed_copy_agrees_at_the_nearest_vertices(man, man_hks):
    V, F = man
    R, RF = remesh(V, F, len(V))
    nearest = cKDTree(V).query(R)[1]
    assert np.median(_relative_errors(heat_kernel_signature(R, RF), man_hks[nearest])) < 0.02


def test_too_many_eigenpairs_for_the_mesh_is_a_mesh_error():
    V, F = _icosphere(0)  # 12 vertices
    with pytest.raises(MeshError, match="12 vertices.*task.hks.eigenpairs"):
        laplace_eigenpairs(V, F, 11)
    with pytest.raises(MeshError, match="task.hks.eigenpairs"):
        heat_kernel_signature(V, F, HKSParams(eigenpairs=64))


def _no_convergence(*args, **kwargs):
    raise spla.ArpackNoConvergence("ARPACK error -1: No convergence", np.array([]), np.zeros((12, 0)))


def _arpack_error(*args, **kwargs):
    raise spla.ArpackError(-9999)


def _not_finite(A, k, **kwargs):
    return np.full(k, np.nan), np.zeros((A.shape[0], k))


@pytest.mark.parametrize(
    "eigsh, message",
    [
        (_no_convergence, "eigensolver .*failed.*task.hks.eigenpairs"),
        (_arpack_error, "eigensolver .*failed.*task.hks.eigenpairs"),
        (_not_finite, "non-finite eigenpairs"),
    ],
)
def test_eigensolver_failures_are_mesh_errors(monkeypatch, eigsh, message):
    monkeypatch.setattr(spectral.spla, "eigsh", eigsh)
    with pytest.raises(MeshError, match=f"642 vertices.*{message}"):
        laplace_eigenpairs(*_icosphere(3), 8)


@pytest.mark.parametrize("key, value", [("eigenpairs", 1), ("times", 0), ("decay", 0.0), ("decay", 1.0)])
def test_bad_params_are_config_errors_naming_the_key(key, value):
    with pytest.raises(ConfigError, match=f"task.hks.{key}"):
        HKSParams(**{key: value})
