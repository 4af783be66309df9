"""The best rigid motion of one point set onto another (Kabsch)."""

from __future__ import annotations

import numpy as np


def best_rigid_motions(X: np.ndarray, Ys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each target Y of `Ys` (T, n, 3), the (R, t) minimising Σ |R x_i + t - y_i|² over
    rotations (Kabsch, no reflection): R (T, 3, 3), t (T, 3)."""
    cx, cy = X.mean(0), Ys.mean(1)
    U, _, Wt = np.linalg.svd(np.einsum("ni,tnj->tij", X - cx, Ys - cy[:, None]))
    D = np.broadcast_to(np.eye(3), U.shape).copy()
    D[:, 2, 2] = np.sign(np.linalg.det(U @ Wt))
    R = (U @ D @ Wt).transpose(0, 2, 1)
    return R, cy - R @ cx


def best_rigid_motion(X: np.ndarray, Y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) minimising Σ |R x_i + t - y_i|² over rotations (Kabsch, no reflection)."""
    R, t = best_rigid_motions(X, Y[None])
    return R[0], t[0]


def rigid_fits(source: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """`source` (n, 3) moved by its best rigid motion onto each of `targets` (T, n, 3): (T, n, 3)."""
    R, t = best_rigid_motions(source, targets)
    return np.einsum("nj,tij->tni", source, R) + t[:, None]
