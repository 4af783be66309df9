"""ARAP falls of CGAL-mesh patches onto the ground z = 0 (Debian's libcgal-demo must be installed:
a missing archive fails these tests with the install hint rather than skipping them)."""

from dataclasses import replace

import numpy as np
import pytest

from sn.geometry.patches import random_patch
from sn.geometry.simulate import FallParams, fall_sequence, random_rotation, simulate_fall


GAP = 0.3
PARAMS = replace(FallParams(), gap_range=(GAP, GAP))


def kabsch_residual(X, Y):
    """RMS distance left after the best rigid motion of X onto Y."""
    X, Y = X - X.mean(0), Y - Y.mean(0)
    U, _, Wt = np.linalg.svd(X.T @ Y)
    R = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Wt))]) @ Wt
    return np.sqrt(((X @ R - Y) ** 2).sum(1).mean())


def edges(F):
    return np.unique(np.sort(F[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1), axis=0)


@pytest.fixture(scope="module")
def fall(camel):
    rng = np.random.default_rng(0)
    Vp, Fp = random_patch(*camel, rng)
    return Vp, Fp, simulate_fall(Vp, Fp, rng, PARAMS)


def test_random_rotation_is_uniform_on_so3():
    rng = np.random.default_rng(0)
    R = np.stack([random_rotation(rng) for _ in range(3000)])
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    # Haar measure: E[R] = 0 and each rotated axis is uniform on the sphere (E[x_i^2] = 1/3).
    assert np.abs(R.mean(0)).max() < 0.05
    np.testing.assert_allclose((R**2).mean(0), 1 / 3, atol=0.03)


def test_sequence_shape_and_ground(fall):
    V, _, X = fall
    assert X.shape == (50, len(V), 3) and X.dtype == np.float64
    assert np.isfinite(X).all()
    assert X[..., 2].min() >= -1e-9
    assert X[0, :, 2].min() == pytest.approx(GAP, abs=1e-12)


def test_frame0_is_the_rotated_rest_shape(fall):
    V, _, X = fall
    assert kabsch_residual(X[0], V) < 1e-12
    assert not np.allclose(X[0] - X[0].mean(0), V - V.mean(0), atol=1e-3)


def test_free_fall_follows_gravity_rigidly(fall):
    V, _, X = fall
    params = PARAMS
    contact = int(np.argmax(X[:, :, 2].min(1) < 1e-9))
    assert contact >= 10  # sqrt(2 * 0.3 / 9.8) = 0.25 s, i.e. frame 12
    t = np.arange(contact) * params.h
    drop = X[0, :, 2].mean() - X[:contact, :, 2].mean(1)
    np.testing.assert_allclose(drop[1:], 0.5 * params.gravity * t[1:] ** 2, rtol=0.01)
    # Nothing deforms before the patch touches the ground, up to libigl's rotation fitting, which
    # runs a single-precision 3x3 SVD.
    diagonal = np.linalg.norm(X[0].max(0) - X[0].min(0))
    assert max(kabsch_residual(X[k], X[0]) for k in range(contact)) < 1e-4 * diagonal


def test_lands_deforms_and_settles(fall):
    _, F, X = fall
    contact = int(np.argmax(X[:, :, 2].min(1) < 1e-9))
    assert 8 <= contact <= 25
    assert X[-1, :, 2].min() < 1e-9
    speed = np.linalg.norm(np.diff(X, axis=0), axis=2).mean(1) / PARAMS.h
    assert speed[-5:].mean() < 0.1 * speed.max()
    # Elastic, not rigid: the landing bends the patch far beyond round-off ...
    diagonal = np.linalg.norm(X[0].max(0) - X[0].min(0))
    bending = max(kabsch_residual(X[k], X[0]) for k in range(contact, len(X))) / diagonal
    assert bending > 1e-3
    # ... but no edge is stretched by more than 30 % at any time, and the impact does not crush
    # the lowest edges (projecting only the penetrating vertices crushes ~10 % of them).
    E = edges(F)
    rest = np.linalg.norm(X[0, E[:, 0]] - X[0, E[:, 1]], axis=1)
    ratio = np.linalg.norm(X[:, E[:, 0]] - X[:, E[:, 1]], axis=2) / rest
    assert ratio.max() < 1.3
    assert (ratio.min(0) < 0.8).mean() < 0.02


def test_fall_sequence_is_seeded(camel):
    frames, faces = fall_sequence(*camel, seed=3)
    again, faces_again = fall_sequence(*camel, seed=3)
    other, _ = fall_sequence(*camel, seed=4)
    assert frames.dtype == np.float32 and faces.dtype == np.int64
    assert frames.shape[0] == 50 and frames.shape[2] == 3 and faces.max() == frames.shape[1] - 1
    assert np.isfinite(frames).all()
    np.testing.assert_array_equal(frames, again)
    np.testing.assert_array_equal(faces, faces_again)
    assert other.shape != frames.shape or not np.allclose(other, frames)
    low, high = FallParams().gap_range
    assert low - 1e-6 <= frames[0, :, 2].min() <= high + 1e-6
