"""The best rigid motion of one point set onto another (Kabsch)."""
from __future__ import annotations

import numpy as np


def best_rigid_motion(X: np.ndarray, Y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) minimising Σ |R x_i + t - y_i|² over rotations (Kabsch, no reflection)."""
    cx, cy = X.mean(0), Y.mean(0)
    U, _, Wt = np.linalg.svd((X - cx).T @ (Y - cy))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Wt))])
    R = (U @ D @ Wt).T
    return R, cy - R @ cx


def rigid_fits(source: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """`source` (n, 3) moved by its best rigid motion onto each of `targets` (T, n, 3): (T, n, 3)."""
    fits = []
    for target in targets:
        R, t = best_rigid_motion(source, target)
        fits.append(source @ R.T + t)
    return np.stack(fits)
