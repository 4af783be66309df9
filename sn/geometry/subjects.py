"""Subjects of one shape family (numpy and scipy; no torch): bodies that differ from a source mesh in shape,
not pose, by per-axis scales and smooth bulges; and the checks that keep them sound meshes (no flipped or
self-intersecting faces) and measure how far from isometric they are."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from sn.errors import ConfigError
from sn.geometry.mesh import face_areas, face_edges, face_normals


@dataclass(frozen=True)
class SubjectParams:
    """How a subject is drawn from a source: per-axis scales about the centroid, log-normal with standard
    deviation `scale_spread` and of product 1 (the overall size stays), then `bulges` Gaussian bulges or
    thinnings along the vertex normals, centred at random vertices, of radius `bulge_radius` and height
    uniform in ±`bulge_amplitude` (both relative to the bounding-box diagonal). Bulges this high cross
    nearly touching parts of some sources in some draws; the dataset draws such subjects again."""

    scale_spread: float = 0.2
    bulges: int = 8
    bulge_radius: float = 0.1
    bulge_amplitude: float = 0.008

    def __post_init__(self):
        if not 0 <= self.scale_spread < 1:
            raise ConfigError(f"data.subject.scale_spread must be in [0, 1) (a log-scale), got {self.scale_spread}")
        if self.bulges < 0:
            raise ConfigError(f"data.subject.bulges must be zero or more, got {self.bulges}")
        if not 0 < self.bulge_radius <= 1:
            raise ConfigError(
                f"data.subject.bulge_radius must be in (0, 1] of the bounding-box diagonal, got {self.bulge_radius}"
            )
        if not 0 <= self.bulge_amplitude < self.bulge_radius:
            raise ConfigError(
                f"data.subject.bulge_amplitude must be in [0, data.subject.bulge_radius="
                f"{self.bulge_radius}) so that bulges stay smooth, got {self.bulge_amplitude}"
            )


def vertex_normals(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """(n, 3): unit area-weighted vertex normals."""
    normals = np.zeros_like(V)
    np.add.at(normals, F.ravel(), np.repeat(face_normals(V, F), 3, axis=0))
    return normals / np.linalg.norm(normals, axis=1, keepdims=True)


def subject_shape(V: np.ndarray, F: np.ndarray, rng: np.random.Generator, params: SubjectParams) -> np.ndarray:
    """New vertex positions of (V, F) for a random subject (see SubjectParams), same connectivity."""
    log_scales = rng.normal(0.0, params.scale_spread, 3)
    centre = V.mean(0)
    U = centre + (V - centre) * np.exp(log_scales - log_scales.mean())
    diagonal = float(np.linalg.norm(V.max(0) - V.min(0)))
    centres = U[rng.integers(len(V), size=params.bulges)]
    heights = rng.uniform(-params.bulge_amplitude, params.bulge_amplitude, params.bulges) * diagonal
    squared = ((U[:, None, :] - centres[None]) ** 2).sum(2)
    offset = np.exp(-squared / (2 * (params.bulge_radius * diagonal) ** 2)) @ heights
    return U + offset[:, None] * vertex_normals(U, F)


def area_distortion(V0: np.ndarray, V1: np.ndarray, F: np.ndarray) -> float:
    """Mean relative change of face areas between two embeddings of one mesh (0: area-preserving)."""
    return float(np.mean(np.abs(face_areas(V1, F) / face_areas(V0, F) - 1)))


def flipped_faces(V0: np.ndarray, V1: np.ndarray, F: np.ndarray) -> np.ndarray:
    """(m,) bool: faces whose orientation the embedding V1 reverses against V0 once the local rotation is
    removed, so that rigid motions flip nothing. Each face's rotation is the Kabsch fit (no reflection) of the
    edges around its three vertices; a face is flipped where its V1 normal opposes its rotated V0 normal."""
    tails, heads = F.ravel(), np.roll(F, -1, axis=1).ravel()
    covariance = np.zeros((len(V0), 3, 3))
    edge_covariance = (V0[heads] - V0[tails])[:, :, None] * (V1[heads] - V1[tails])[:, None, :]
    np.add.at(covariance, tails, edge_covariance)
    np.add.at(covariance, heads, edge_covariance)
    U, _, Vt = np.linalg.svd(covariance[F].sum(1))
    # The rotation V·diag(1, 1, ±1)·Uᵀ taking V0's edges to V1's, the sign excluding reflections.
    Vt[:, 2] *= np.sign(np.linalg.det(U) * np.linalg.det(Vt))[:, None]
    rotations = Vt.transpose(0, 2, 1) @ U.transpose(0, 2, 1)
    rotated = np.einsum("fij,fj->fi", rotations, face_normals(V0, F))
    return np.einsum("fi,fi->f", face_normals(V1, F), rotated) <= 0


def _segments_cross_triangles(start: np.ndarray, end: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """(k,) bool: whether each segment start→end crosses the interior of its triangle (k, 3, 3), by
    Möller–Trumbore; segments parallel to their triangle's plane do not cross it."""
    direction = end - start
    side1, side2 = corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]
    p = np.cross(direction, side2)
    determinant = np.einsum("ij,ij->i", side1, p)
    scale = np.linalg.norm(direction, axis=1) * np.linalg.norm(side1, axis=1) * np.linalg.norm(side2, axis=1)
    parallel = np.abs(determinant) <= 1e-12 * scale
    inverse = 1.0 / np.where(parallel, 1.0, determinant)
    offset = start - corners[:, 0]
    u = np.einsum("ij,ij->i", offset, p) * inverse
    q = np.cross(offset, side1)
    v = np.einsum("ij,ij->i", direction, q) * inverse
    t = np.einsum("ij,ij->i", side2, q) * inverse
    return ~parallel & (u > 0) & (v > 0) & (u + v < 1) & (t > 0) & (t < 1)


def self_intersecting_faces(V: np.ndarray, F: np.ndarray, chunk: int = 20_000) -> np.ndarray:
    """(m,) bool: faces that cross another face, i.e. whose interior an edge sharing no vertex with them
    crosses, or that own such an edge (two triangles without a common vertex intersect, in the generic
    case, exactly when an edge of one crosses the other). Candidate edge-face pairs come from a k-d tree of
    face centroids, `chunk` edges at a time to bound memory."""
    edges, edge_of_face_edge = np.unique(face_edges(F), axis=0, return_inverse=True)
    centroids = V[F].mean(1)
    reach = float(np.linalg.norm(V[F] - centroids[:, None], axis=2).max())  # of a centroid over its face
    start, end = V[edges[:, 0]], V[edges[:, 1]]
    # A crossing point lies within half the edge's length of its midpoint and within `reach` of the centroid.
    radii = 0.5 * np.linalg.norm(end - start, axis=1) + reach
    tree = cKDTree(centroids)
    crossed_faces = np.zeros(len(F), dtype=bool)
    crossing_edges = np.zeros(len(edges), dtype=bool)
    for first in range(0, len(edges), chunk):
        block = slice(first, first + chunk)
        near = tree.query_ball_point(0.5 * (start[block] + end[block]), radii[block])
        counts = np.fromiter(map(len, near), dtype=np.int64, count=len(near))
        pair_edges = first + np.repeat(np.arange(len(near)), counts)
        pair_faces = np.concatenate(near).astype(np.int64)
        shared = (edges[pair_edges, :, None] == F[pair_faces, None, :]).any((1, 2))
        pair_edges, pair_faces = pair_edges[~shared], pair_faces[~shared]
        hit = _segments_cross_triangles(start[pair_edges], end[pair_edges], V[F[pair_faces]])
        crossed_faces[pair_faces[hit]] = True
        crossing_edges[pair_edges[hit]] = True
    return crossed_faces | crossing_edges[edge_of_face_edge.reshape(-1, 3)].any(1)
