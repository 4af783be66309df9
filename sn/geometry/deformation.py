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

The deformations that sn.stability applies come in two families, each scaled by one magnitude:
bending (ARAP handle posing, near-isometric) and stretching (per-axis scales and smooth local
dilations, non-isometric).
"""

from __future__ import annotations

import numpy as np

from sn.geometry.correspondence import PoseParams, arap_pose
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


def rigidly_aligned(V: np.ndarray, deformed: np.ndarray) -> np.ndarray:
    """`deformed` moved by its best rigid motion onto V: what is left of τ once the rigid part,
    which neither measure counts, is taken out."""
    R, t = best_rigid_motion(deformed, V)
    return deformed @ R.T + t


def bend(V: np.ndarray, F: np.ndarray, angle: float, seed: int, handles: int = 6) -> np.ndarray:
    """A near-isometric bend: ARAP posing (arap_pose) whose handles turn by up to `angle`
    degrees. One seed draws the same handles, axes and angle fractions at every `angle`."""
    return arap_pose(V, F, np.random.default_rng(seed), PoseParams(handles=handles, max_angle=angle))


def _random_frame(rng: np.random.Generator) -> np.ndarray:
    Q, R = np.linalg.qr(rng.standard_normal((3, 3)))
    return Q * np.sign(np.diag(R))


def axis_stretch(V: np.ndarray, amount: float, seed: int) -> np.ndarray:
    """Scales 1 + amount·u_k about the centroid along three random orthogonal axes, u_k uniform in
    [−1, 1] (drawn by the seed alone): a linear map, non-isometric unless amount is 0."""
    rng = np.random.default_rng(seed)
    Q = _random_frame(rng)
    scales = 1 + amount * rng.uniform(-1, 1, 3)
    centre = V.mean(0)
    return centre + ((V - centre) @ Q) * scales @ Q.T


def bulge(V: np.ndarray, amount: float, seed: int, bumps: int = 3, radius: float = 0.2) -> np.ndarray:
    """Smooth local dilations: V + amount Σ_k exp(−|V − c_k|² / 2r²)(V − c_k), about `bumps` random
    vertices c_k, r = `radius` × the bounding-box diagonal. Near a centre the surface grows by
    about 1 + amount in every direction: first-order non-isometric."""
    rng = np.random.default_rng(seed)
    centres = V[rng.choice(len(V), size=bumps, replace=False)]
    r = radius * np.linalg.norm(V.max(0) - V.min(0))
    offsets = V[:, None, :] - centres[None]
    weights = np.exp(-(offsets**2).sum(2) / (2 * r * r))
    return V + amount * (weights[:, :, None] * offsets).sum(1)


# Each family's kinds: (kind, deform(V, F, magnitude, seed), the magnitudes sn.stability applies).
# The magnitudes stay where the theorem's first-order bound speaks: on the benchmark shapes, bends of
# 60-75 degrees moved random Laplace networks' outputs by up to 29 ‖x‖, against 0.016 ‖x‖ up to 45
# degrees (docs/results/stability.md). A bulge of 0.4 grows the surface at its centres by about 40 %.
DEFORMATIONS = {
    "bending": (("bend", lambda V, F, m, s: bend(V, F, m, s), (5.0, 10.0, 15.0, 22.5, 30.0, 45.0)),),
    "stretching": (
        ("axis stretch", lambda V, F, m, s: axis_stretch(V, m, s), (0.025, 0.05, 0.1, 0.2, 0.3)),
        ("bulge", lambda V, F, m, s: bulge(V, m, s), (0.05, 0.1, 0.2, 0.3, 0.4)),
    ),
}
