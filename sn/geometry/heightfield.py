"""Height-field meshes of images (Sec. 6.1, MeshMNIST): Poisson-disk points on the image's
square, their Delaunay triangulation, and heights interpolated from the grey values."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import Delaunay

from sn.errors import ConfigError
from sn.geometry.mesh import MeshError, triangle_quality, validate_mesh


@dataclass(frozen=True)
class TriangulationParams:
    """How the flat meshes are drawn. Sec. 6.1: Poisson-disk radius r = 1 on [0, 27]², about
    500 points. `min_quality` rejects slivers (sn.geometry.mesh.triangle_quality; 1 is
    equilateral), in 2D here and in 3D once heights are set."""

    side: float = 27.0
    radius: float = 1.0
    candidates: int = 30  # Bridson's k: tries around each active point
    min_quality: float = 0.2
    max_tries: int = 20

    def __post_init__(self):
        if not 0 < self.radius <= self.side / 4:
            raise ConfigError(
                f"data.triangulation.radius must be in (0, side / 4 = {self.side / 4}], got {self.radius}"
            )
        if self.candidates < 1 or self.max_tries < 1:
            raise ConfigError(
                f"data.triangulation.candidates and max_tries must be positive, got "
                f"{self.candidates} and {self.max_tries}"
            )
        if not 0 <= self.min_quality < 1:
            raise ConfigError(f"data.triangulation.min_quality must be in [0, 1), got {self.min_quality}")


def poisson_disk(side: float, radius: float, rng: np.random.Generator, candidates: int = 30) -> np.ndarray:
    """Points of [0, side]² no two closer than `radius` (Bridson 2007), (n, 2) float64.

    The square's edges are seeded first with points `radius` apart, corners included, so
    the convex hull is the square itself and Delaunay makes no slivers along it."""
    per_edge = max(1, int(np.floor(side / radius)))
    t = np.linspace(0.0, side, per_edge + 1)[:-1]
    boundary = np.concatenate(
        [
            np.stack([t, np.zeros_like(t)], 1),
            np.stack([np.full_like(t, side), t], 1),
            np.stack([side - t, np.full_like(t, side)], 1),
            np.stack([np.zeros_like(t), side - t], 1),
        ]
    )
    cell = radius / np.sqrt(2.0)  # at most one point per grid cell
    cells = int(np.ceil(side / cell)) + 1
    grid = np.full((cells + 4, cells + 4), -1, dtype=np.int64)  # two empty cells of margin around
    points = np.empty((cells * cells + len(boundary) + 1, 2))
    count = 0

    def insert(p) -> None:
        nonlocal count
        grid[int(p[0] / cell) + 2, int(p[1] / cell) + 2] = count
        points[count] = p
        count += 1

    for p in boundary:
        insert(p)
    insert(rng.uniform(radius, side - radius, size=2))
    active = [count - 1]
    window = np.arange(-2, 3)
    while active:
        pick = int(rng.integers(len(active)))
        angle = rng.uniform(0.0, 2 * np.pi, candidates)
        distance = radius * np.sqrt(rng.uniform(1.0, 4.0, candidates))  # uniform over the annulus [r, 2r]
        trial = points[active[pick]] + distance[:, None] * np.stack([np.cos(angle), np.sin(angle)], 1)
        trial = trial[(trial > 0).all(1) & (trial < side).all(1)]
        if not len(trial):
            active[pick] = active[-1]
            active.pop()
            continue
        # Every trial against the points of its 5 x 5 cells at once; the first free one is kept.
        i = (trial[:, 0] / cell).astype(np.int64) + 2
        j = (trial[:, 1] / cell).astype(np.int64) + 2
        near = grid[i[:, None, None] + window[None, :, None], j[:, None, None] + window[None, None, :]]
        near = near.reshape(len(trial), -1)
        gaps = ((points[np.maximum(near, 0)] - trial[:, None]) ** 2).sum(-1)
        free = np.flatnonzero(((gaps >= radius**2) | (near < 0)).all(1))
        if len(free):
            insert(trial[free[0]])
            active.append(count - 1)
        else:
            active[pick] = active[-1]
            active.pop()
    return points[:count].copy()


def delaunay_faces(points: np.ndarray) -> np.ndarray:
    """Delaunay triangles of 2D points, (m, 3) int64, counter-clockwise seen from +z."""
    faces = Delaunay(points).simplices.astype(np.int64)
    a, b, c = points[faces[:, 0]], points[faces[:, 1]], points[faces[:, 2]]
    clockwise = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0]) < 0
    faces[clockwise] = faces[clockwise][:, [0, 2, 1]]
    return faces


def flat_vertices(points: np.ndarray) -> np.ndarray:
    return np.concatenate([points, np.zeros((len(points), 1))], axis=1)


def random_triangulation(
    rng: np.random.Generator, params: TriangulationParams = TriangulationParams()
) -> tuple[np.ndarray, np.ndarray]:
    """A flat Poisson-disk Delaunay mesh (V (n, 3) with z = 0, F (m, 3)), redrawn while any
    triangle's quality is below params.min_quality."""
    for _ in range(params.max_tries):
        points = poisson_disk(params.side, params.radius, rng, params.candidates)
        faces = delaunay_faces(points)
        V = flat_vertices(points)
        if triangle_quality(V, faces).min() < params.min_quality:
            continue
        try:
            validate_mesh(V, faces, name="flat Poisson-disk triangulation")
        except MeshError:  # e.g. a point Qhull left out of every triangle: draw again
            continue
        return V, faces
    raise MeshError(
        f"no Poisson-disk triangulation of radius {params.radius} reached min_quality="
        f"{params.min_quality} in {params.max_tries} tries; lower data.triangulation.min_quality"
    )


def bilinear(image: np.ndarray, points: np.ndarray) -> np.ndarray:
    """The image (H, W) bilinearly interpolated at points (n, 2) given as (column x, row y) in
    pixel units, pixel (row i, column j) sitting at (j, i); clamped at the border."""
    h, w = image.shape
    x = np.clip(points[:, 0], 0.0, w - 1.0)
    y = np.clip(points[:, 1], 0.0, h - 1.0)
    x0, y0 = np.minimum(np.floor(x).astype(np.int64), w - 2), np.minimum(np.floor(y).astype(np.int64), h - 2)
    fx, fy = x - x0, y - y0
    image = np.asarray(image, dtype=np.float64)
    top = (1 - fx) * image[y0, x0] + fx * image[y0, x0 + 1]
    bottom = (1 - fx) * image[y0 + 1, x0] + fx * image[y0 + 1, x0 + 1]
    return (1 - fy) * top + fy * bottom


def height_field(image: np.ndarray, V_flat: np.ndarray, height: float) -> np.ndarray:
    """The flat mesh's vertices lifted to z = height · grey value in [0, 1] (image in 0..255).

    The image is flipped vertically so that rows run down the y axis as they are read: the
    digit reads upright seen from +z."""
    grey = bilinear(np.asarray(image)[::-1] / 255.0, V_flat[:, :2])
    return np.concatenate([V_flat[:, :2], (height * grey)[:, None]], axis=1)
