"""How far a deformation τ of a mesh is from a rigid motion, per face (Sec. 4, Theorem 4.1).

Each triangle's deformation gradient ∇τ maps its tangent plane onto the deformed triangle's
plane: in an orthonormal frame B (3 x 2) of the source triangle, ∇τ = E' (Bᵀ E)⁻¹ (3 x 2), with
E and E' the source and deformed edge vectors. The theorem's two measures are, per face:

- ‖∇τ∇τ* − 1‖: the change of the metric, ‖∇τᵀ∇τ − I‖ (operator norm, 2 x 2); zero for any
  isometry, bending included. The Laplace-Beltrami operator depends on the metric alone.
- ‖∇τ − 1‖: the deformation gradient against the identity, ‖∇τ − B‖ (operator norm, 3 x 2), after
  the best global rigid motion of τ(M) onto M (a rigid motion moves neither operator's spectrum);
  bending turns the faces against one another, so it is not zero for a bend. The Dirac operator
  sees the embedding, so it feels this one.
"""

from __future__ import annotations

import numpy as np

from sn.geometry.mesh import cross_rows
from sn.geometry.rigid import best_rigid_motion


def _tangent_frames(V: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(m, 3, 2) orthonormal frames of the faces' planes and (m, 3, 2) edge vectors v1 − v0, v2 − v0."""
    p0, p1, p2 = (V[F[:, j]] for j in range(3))
    edges = np.stack([p1 - p0, p2 - p0], axis=2)
    first = edges[:, :, 0] / np.linalg.norm(edges[:, :, 0], axis=1, keepdims=True)
    normal = cross_rows(edges[:, :, 0], edges[:, :, 1])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    second = cross_rows(normal, first)
    return np.stack([first, second], axis=2), edges


def deformation_gradients(V: np.ndarray, deformed: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per face, ∇τ (m, 3, 2) and the source frame B (m, 3, 2) it is measured against."""
    V, deformed = np.asarray(V, dtype=np.float64), np.asarray(deformed, dtype=np.float64)
    frames, edges = _tangent_frames(V, F)
    _, moved_edges = _tangent_frames(deformed, F)
    local = np.einsum("mki,mkj->mij", frames, edges)  # Bᵀ E, (m, 2, 2)
    return np.einsum("mki,mij->mkj", moved_edges, np.linalg.inv(local)), frames


def deformation_measures(V: np.ndarray, deformed: np.ndarray, F: np.ndarray) -> dict[str, np.ndarray]:
    """Per face (m,): "metric" ‖∇τ∇τ* − 1‖ and "gradient" ‖∇τ − 1‖ (see the module's docstring),
    the latter after the best rigid motion of `deformed` onto V."""
    V, deformed = np.asarray(V, dtype=np.float64), np.asarray(deformed, dtype=np.float64)
    R, t = best_rigid_motion(deformed, V)
    aligned = deformed @ R.T + t
    gradient, frames = deformation_gradients(V, aligned, F)
    metric = np.einsum("mki,mkj->mij", gradient, gradient) - np.eye(2)
    return {
        "metric": np.linalg.norm(metric, ord=2, axis=(1, 2)),
        "gradient": np.linalg.norm(gradient - frames, ord=2, axis=(1, 2)),
    }
