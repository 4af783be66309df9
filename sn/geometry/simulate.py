"""Elastic patches falling onto the ground (Sec. 6.2's temporal dataset), simulated with libigl's
As-Rigid-As-Possible dynamics plus gravity; z is up and the ground is the plane z = 0."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sn.geometry.patches import PatchParams, random_patch


@dataclass(frozen=True)
class FallParams:
    """Physical settings of one fall, in SI units on meshes scaled to a unit bounding-box diagonal
    (15-ring patches of such meshes span about 0.5 m)."""

    frames: int = 50
    """Frames per sequence; frame 0 is the rotated rest shape at t = 0."""
    h: float = 0.02
    """Seconds between frames."""
    substeps: int = 4
    """ARAP time steps per frame. Contact is resolved after each elastic solve, so the patch sinks
    up to (impact speed x step) into the ground first, crushing its lowest edges; 4 keeps that
    near 1 cm at the typical 2-3 m/s impact (edges are 1-3 cm long)."""
    gravity: float = 9.8
    """Gravitational acceleration along -z (m/s^2)."""
    ym: float = 0.01
    """libigl's ARAPData.ym for steps of length `h`. libigl scales the elastic forces by ym / step^2,
    so each substep uses ym / substeps^2 and the material does not change with `substeps`.
    0.01 bends visibly on landing (peak Kabsch residual 1-5 % of the patch diagonal); 0.003 lets
    patches sag flat; libigl's own default, 1, bends them by about 0.3 % and otherwise moves them
    rigidly. The data's default is 1 (conf/data/temporal.yaml says why); 0.01 stays the default
    here because it is what the run configs written before 2026-12-25, with an empty
    data.simulation, were generated with."""
    max_iter: int = 2
    """Local-global ARAP iterations per time step (warm-started from the previous step)."""
    gap_range: tuple[float, float] = (0.2, 0.6)
    """Range of the frame-0 gap between the lowest vertex and the ground (m); first contact then
    comes after 0.2-0.35 s, i.e. frames 10-18 of 50."""
    friction: float = 0.5
    """Coulomb friction coefficient of the ground."""
    contact_damping: float = 2.0
    """Velocity decay rate (1/s) while the patch touches the ground, so that rocking dies out."""


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A rotation matrix uniform on SO(3): a normalised Gaussian quaternion is uniform on S^3."""
    q = rng.standard_normal(4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def simulate_fall(
    V: np.ndarray, F: np.ndarray, rng: np.random.Generator, params: FallParams = FallParams()
) -> np.ndarray:
    """Randomly rotate the patch (V, F), hold its lowest vertex a random gap above the ground and
    let it fall, land and settle; returns the vertex positions of every frame, (frames, n, 3)."""
    import igl

    F = np.ascontiguousarray(F, dtype=np.int64)
    rest = V @ random_rotation(rng).T
    rest[:, 2] += rng.uniform(*params.gap_range) - rest[:, 2].min()
    step = params.h / params.substeps

    data = igl.ARAPData()
    data.with_dynamics = True
    data.h = step
    data.ym = params.ym / params.substeps**2
    data.max_iter = params.max_iter
    igl.arap_precomputation(rest, F, 3, np.zeros(0, dtype=np.int32), data)
    # libigl solves M (U - U0 - step vel) / step^2 = f_ext + elastic forces with its own (Voronoi)
    # mass matrix M, so f_ext = M g accelerates every free vertex at exactly g. Precomputation
    # resets f_ext and vel, so both are set afterwards.
    mass = igl.massmatrix(rest, F).diagonal()
    down = np.array([0.0, 0.0, -params.gravity])
    data.f_ext = mass[:, None] * down
    # vel = (U - U0) / step is the mid-step velocity, so starting at rest at t = 0 means an upward
    # vel(-step/2) = g step/2; the free fall then follows g t^2 / 2 exactly instead of running
    # half a step ahead (implicit Euler from vel = 0 falls g step t / 2 too far).
    data.vel = np.tile(-0.5 * step * down, (len(rest), 1))

    frames = np.empty((params.frames, len(rest), 3))
    frames[0] = rest
    U = rest
    no_handles = np.zeros((0, 3))
    for frame in range(1, params.frames):
        for _ in range(params.substeps):
            U_prev = U
            U = igl.arap_solve(no_handles, data, U_prev)
            U, data.vel = _ground_contact(U_prev, U, mass, step, params)
        frames[frame] = U
    return frames


def _cross_matrix(a: np.ndarray) -> np.ndarray:
    """The matrix [a]x with [a]x b = a x b."""
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


def _ground_contact(
    U_prev: np.ndarray, U: np.ndarray, mass: np.ndarray, step: float, params: FallParams
) -> tuple[np.ndarray, np.ndarray]:
    """Resolve penetration of the ground after one ARAP step; returns positions and velocities.

    Projecting only the penetrating vertices removes just their own momentum, so the rest of the
    patch keeps falling and crushes its lowest edges flat. Instead the whole patch first gets the
    rigid position correction (translation + small rotation about its centre of mass) that lifts
    the contact centroid onto the ground and, within the Coulomb cone, cancels its sliding; only
    the small remainder is projected vertex by vertex. Velocities follow from the corrected
    positions, as in position-based dynamics, so the correction also acts as the contact impulse.
    """
    hit = U[:, 2] < 0
    if not hit.any():
        return U, (U - U_prev) / step
    total = mass.sum()
    arm = U - mass @ U / total
    inertia = np.eye(3) * (mass * (arm * arm).sum(1)).sum() - (mass[:, None] * arm).T @ arm
    inertia_inv = np.linalg.inv(inertia)
    weights = mass[hit] / mass[hit].sum()
    contact_arm = weights @ arm[hit]
    cross = _cross_matrix(contact_arm)
    # Displacement of the contact point per unit rigid correction applied there.
    compliance = np.eye(3) / total - cross @ inertia_inv @ cross

    def shift(correction: np.ndarray) -> np.ndarray:
        return correction / total + np.cross(inertia_inv @ np.cross(contact_arm, correction), arm)

    normal = np.array([0.0, 0.0, -(weights @ U[hit, 2]) / compliance[2, 2]])
    U = U + shift(normal)
    slide = (weights @ U[hit] - weights @ U_prev[hit])[:2]
    tangential = np.zeros(3)
    tangential[:2] = np.linalg.solve(compliance[:2, :2], -slide)
    limit = params.friction * normal[2]
    tangential *= min(1.0, limit / max(np.linalg.norm(tangential), 1e-300))
    U = U + shift(tangential)

    U[:, 2] = np.maximum(U[:, 2], 0.0)
    vel = (U - U_prev) / step
    grounded = U[:, 2] == 0.0
    vel[grounded, 2] = np.maximum(vel[grounded, 2], 0.0)
    return U, vel * np.exp(-params.contact_damping * step)


def fall_sequence(
    V: np.ndarray, F: np.ndarray, seed: int, patch: PatchParams = PatchParams(), params: FallParams = FallParams()
) -> tuple[np.ndarray, np.ndarray]:
    """One dataset sample from a prepared source mesh (see sources.prepare_source): a random ring
    patch and its fall, both drawn from `seed`. Returns (frames (T, n, 3) float32, faces (m, 3) int64)."""
    rng = np.random.default_rng(seed)
    Vp, Fp = random_patch(V, F, rng, patch)
    return simulate_fall(Vp, Fp, rng, params).astype(np.float32), Fp
