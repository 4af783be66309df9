"""Shapes for dense correspondence (numpy, scipy, libigl and potpourri3d; no torch): near-isometric poses by ARAP with
handles, surface locations that carry correspondences through a common source mesh, labels
between independently meshed shapes, and geodesic distances."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from sn.errors import ConfigError
from sn.geometry.mesh import MeshError, face_areas, face_edges, triangle_quality, validate_mesh
from sn.geometry.rigid import best_rigid_motion
from sn.geometry.sources import benchmark_sources


@dataclass(frozen=True)
class PoseParams:
    """How a pose is drawn: the `handles` extremities of the source (farthest-point samples),
    each dragging the `handle_fraction` of the vertices nearest to it. The first handle stays in
    place; every other rotates rigidly about the shape's centroid by up to `max_angle` degrees
    around a random axis, and ARAP (`iterations` local-global steps) bends the rest."""

    handles: int = 6
    handle_fraction: float = 0.03
    max_angle: float = 60.0
    iterations: int = 30

    def __post_init__(self):
        if self.handles < 2:
            raise ConfigError(f"data.pose.handles must be at least 2 (one stays fixed), got {self.handles}")
        if not 0 < self.handle_fraction < 0.5:
            raise ConfigError(f"data.pose.handle_fraction must be in (0, 0.5), got {self.handle_fraction}")
        if not 0 <= self.max_angle <= 90:
            raise ConfigError(f"data.pose.max_angle must be in [0, 90] degrees, got {self.max_angle}")
        if self.iterations < 1:
            raise ConfigError(f"data.pose.iterations must be positive, got {self.iterations}")


def farthest_points(V: np.ndarray, count: int) -> np.ndarray:
    """`count` vertex indices by farthest-point sampling, starting from the vertex farthest from
    the centroid: on an articulated shape, its extremities."""
    chosen = [int(np.argmax(np.linalg.norm(V - V.mean(0), axis=1)))]
    distance = np.linalg.norm(V - V[chosen[0]], axis=1)
    for _ in range(count - 1):
        chosen.append(int(np.argmax(distance)))
        distance = np.minimum(distance, np.linalg.norm(V - V[chosen[-1]], axis=1))
    return np.array(chosen, dtype=np.int64)


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def arap_pose(V: np.ndarray, F: np.ndarray, rng: np.random.Generator, params: PoseParams) -> np.ndarray:
    """New vertex positions of (V, F) in a random pose (see PoseParams), same connectivity."""
    import igl

    tree = cKDTree(V)
    size = max(1, int(round(params.handle_fraction * len(V))))
    regions = [tree.query(V[tip], k=size)[1].reshape(-1) for tip in farthest_points(V, params.handles)]
    centre = V.mean(0)
    handles, targets, taken = [], [], np.zeros(len(V), dtype=bool)
    for k, region in enumerate(regions):
        region = region[~taken[region]]  # regions of nearby tips must not claim a vertex twice
        taken[region] = True
        angle = 0.0 if k == 0 else np.deg2rad(rng.uniform(-params.max_angle, params.max_angle))
        R = _rotation(rng.standard_normal(3), angle)
        handles.append(region)
        targets.append((V[region] - centre) @ R.T + centre)
    handles = np.concatenate(handles)
    data = igl.ARAPData()
    data.max_iter = params.iterations
    igl.arap_precomputation(V, F, 3, handles.astype(np.int32), data)
    U = igl.arap_solve(np.concatenate(targets), data, V.copy())
    if not np.isfinite(U).all():
        raise MeshError("ARAP produced non-finite positions; lower data.pose.max_angle")
    return U


def edge_distortion(V0: np.ndarray, V1: np.ndarray, F: np.ndarray) -> float:
    """Mean relative change of edge lengths between two embeddings of one mesh (0: isometric)."""
    edges = np.unique(face_edges(F), axis=0)
    before = np.linalg.norm(V0[edges[:, 0]] - V0[edges[:, 1]], axis=1)
    after = np.linalg.norm(V1[edges[:, 0]] - V1[edges[:, 1]], axis=1)
    return float(np.mean(np.abs(after / before - 1)))


def target_edge_length(V: np.ndarray, F: np.ndarray, vertices: int) -> float:
    """The edge length at which an isotropic remeshing of (V, F) has about `vertices` vertices
    (each vertex of an equilateral mesh owns √3/2 h² of area)."""
    return float(np.sqrt(2 * face_areas(V, F).sum() / (np.sqrt(3) * vertices)))


# A remeshing with a face of lower quality (triangle_quality) is done again at a shorter edge, up to
# REMESH_ATTEMPTS times, each REMESH_EDGE_STEP of the last. Thin parts (an elk's legs) left an
# occasional sliver, whose cotangent weights lay far beyond every other shape's and made an
# eval-mode Laplace or Dirac model's output explode (docs/results/classification.md).
REMESH_MIN_QUALITY = 0.1  # as the temporal patches' PatchParams.min_quality
REMESH_ATTEMPTS = 6
REMESH_EDGE_STEP = 0.95


def remesh(
    V: np.ndarray, F: np.ndarray, vertices: int, iterations: int = 10, name: str = "shape"
) -> tuple[np.ndarray, np.ndarray]:
    """An isotropic remeshing (gpytoolbox's remesh_botsch, projected onto the input) of about
    `vertices` vertices, with a connectivity of its own and no sliver (REMESH_MIN_QUALITY)."""
    import gpytoolbox

    h = target_edge_length(V, F, vertices)
    for attempt in range(REMESH_ATTEMPTS):
        R, RF = gpytoolbox.remesh_botsch(
            V, F.astype(np.int32), i=iterations, h=h * REMESH_EDGE_STEP**attempt, project=True
        )
        R, RF = np.ascontiguousarray(R, dtype=np.float64), np.ascontiguousarray(RF, dtype=np.int64)
        validate_mesh(R, RF, name=f"{name} after remeshing")
        worst = float(triangle_quality(R, RF).min())
        if worst >= REMESH_MIN_QUALITY:
            return R, RF
    raise MeshError(
        f"{name}: every one of {REMESH_ATTEMPTS} remeshings to about {vertices} vertices left a sliver "
        f"(triangle quality {worst:.3f} < {REMESH_MIN_QUALITY}); raise data.vertices"
    )


def surface_locations(points: np.ndarray, V: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For each point, the closest point of the mesh (V, F) as (face index, barycentric
    coordinates (n, 3)) and its distance."""
    import igl

    squared, faces, closest = igl.point_mesh_squared_distance(np.ascontiguousarray(points, dtype=np.float64), V, F)
    corners = V[F[faces]]
    bary = igl.barycentric_coordinates(
        closest,
        np.ascontiguousarray(corners[:, 0]),
        np.ascontiguousarray(corners[:, 1]),
        np.ascontiguousarray(corners[:, 2]),
    )
    bary = np.clip(bary, 0, None)
    bary /= bary.sum(1, keepdims=True)
    return faces.astype(np.int64), bary, np.sqrt(squared)


def vertex_locations(F: np.ndarray, count: int) -> tuple[np.ndarray, np.ndarray]:
    """The surface locations of the mesh's own vertices: one incident face each, with a one-hot
    barycentric coordinate (what surface_locations gives for points on vertices, exactly)."""
    faces = np.full(count, -1, dtype=np.int64)
    corner = np.zeros(count, dtype=np.int64)
    for k in range(3):  # the last face listed for each vertex
        faces[F[:, k]] = np.arange(len(F))
        corner[F[:, k]] = k
    if (faces < 0).any():
        raise MeshError(f"{int((faces < 0).sum())} vertices belong to no face")
    bary = np.zeros((count, 3))
    bary[np.arange(count), corner] = 1.0
    return faces, bary


def located_points(faces: np.ndarray, bary: np.ndarray, V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """The points at surface locations (face, barycentric) of the mesh (V, F)."""
    return np.einsum("nk,nkd->nd", bary, V[F[faces]])


def nearest_labels(points: np.ndarray, V: np.ndarray, tolerance: float) -> tuple[np.ndarray, np.ndarray]:
    """The nearest vertex of V to each point, -1 where it is farther than `tolerance`; and the
    distances."""
    distance, index = cKDTree(V).query(points)
    return np.where(distance <= tolerance, index, -1).astype(np.int64), distance


# The heat method's time step as a multiple of the mean edge length squared (its default is 1).
# Smaller is more accurate at short range on the even meshes this task remeshes; against exact
# geodesics see docs/results/correspondence.md. Exact geodesics (MMP) for every vertex would cost hours
# per FAUST-sized shape.
HEAT_TIME_COEFFICIENT = 0.25


def geodesic_distances(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """All-pairs geodesic distances (n, n) by the heat method (Crane et al. 2013) of potpourri3d
    (geometry-central), one prefactored solve per source vertex, symmetrised (the method is not
    exactly symmetric). libigl's heat_geodesics_precompute failed on a sound remeshed camel
    (closed, one component, minimum triangle quality 0.77), so it is not used."""
    import potpourri3d

    solver = potpourri3d.MeshHeatMethodDistanceSolver(
        np.ascontiguousarray(V, dtype=np.float64), np.ascontiguousarray(F, dtype=np.int64), t_coef=HEAT_TIME_COEFFICIENT
    )
    D = np.stack([solver.compute_distance(source) for source in range(len(V))]).astype(np.float32)
    D = 0.5 * (D + D.T)
    np.fill_diagonal(D, 0)
    if not np.isfinite(D).all():
        raise MeshError("heat geodesics gave non-finite distances: is the mesh connected?")
    return np.maximum(D, 0)


# Rigid motions of a whole shape: none, a turn about the up axis, or uniform over SO(3).
ROTATIONS = ("none", "vertical", "so3")
AXES = ("x", "y", "z")


def random_rotation(rng: np.random.Generator, kind: str, up_axis: str = "y") -> np.ndarray:
    """A rotation matrix: the identity (`none`), a uniform turn about `up_axis` (`vertical`) or a
    uniform rotation of SO(3) (`so3`, from a normalised Gaussian quaternion)."""
    if kind == "none":
        return np.eye(3)
    if kind == "vertical":
        return _rotation(np.eye(3)[AXES.index(up_axis)], rng.uniform(0, 2 * np.pi))
    if kind == "so3":
        w, x, y, z = (q := rng.standard_normal(4)) / np.linalg.norm(q)
        return np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
            ]
        )
    raise ConfigError(f"unknown rotation {kind!r}; choose one of {', '.join(ROTATIONS)}")


def rotate_about_centroid(V: np.ndarray, R: np.ndarray) -> np.ndarray:
    """V rigidly turned by R about its vertex centroid (so that it stays where it was)."""
    centre = V.mean(0)
    return (V - centre) @ R.T + centre


def nearest_position_map(V1: np.ndarray, V2: np.ndarray) -> np.ndarray:
    """The matcher that needs no learning: for each point of V1, the nearest point of V2 in R³."""
    return cKDTree(V2).query(V1)[1].astype(np.int64)


def nearest_signature_map(S1: np.ndarray, S2: np.ndarray) -> np.ndarray:
    """The descriptor matcher that needs no learning: for each row of the heat kernel signatures S1
    (n1, times), the row of S2 nearest in Euclidean distance between their logarithms, so that
    every diffusion time counts relative to its own scale (the signature spans decades across them)."""
    return cKDTree(np.log(S2)).query(np.log(S1))[1].astype(np.int64)


def aligned_nearest_position_map(V1: np.ndarray, V2: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """nearest_position_map after the best rigid motion of V1 onto V2. The motion is fitted to the
    true matches `truth` (-1: none), an oracle: it bounds what any rigid registration followed by
    nearest positions reaches, so a model below it has learnt less than the frame."""
    labelled = truth >= 0
    R, t = best_rigid_motion(V1[labelled], V2[truth[labelled]])
    return nearest_position_map(V1 @ R.T + t, V2)


def benchmark_shapes(count: int, vertices: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """`count` whole benchmark sources (in turn), each remeshed on its own to about `vertices`
    vertices, as the correspondence and classification shapes are."""
    sources = benchmark_sources()
    return [remesh(*sources[i % len(sources)], vertices) for i in range(count)]
