"""Perturbations of test meshes (sn.evaluate's `perturb=` group): new connectivity, fewer vertices,
noise along the normals, rigid motions.

A perturbation plans a `Resampling` of one mesh: where each new vertex lies on the old surface (a
face and barycentric coordinates), the new faces, an offset along the normal per new vertex and a
rotation. The plan is made once, on the mesh at rest, and applied to every frame of a sequence, so a
falling patch keeps one connectivity and one rigid motion, and anything that lives on the old
vertices (positions of later frames, correspondence locations) follows by location.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from sn.errors import ConfigError
from sn.geometry.correspondence import (
    ROTATIONS,
    located_points,
    random_rotation,
    remesh,
    surface_locations,
    vertex_locations,
)
from sn.geometry.mesh import mean_edge_length, validate_mesh
from sn.geometry.patches import decimated
from sn.geometry.subjects import vertex_normals


@dataclass(frozen=True)
class Resampling:
    """A planned perturbation of one mesh of n vertices into one of m vertices (see the module)."""

    faces: np.ndarray  # (f, 3) int64, the new connectivity
    located_face: np.ndarray  # (m,) the old face that each new vertex lies on
    located_bary: np.ndarray  # (m, 3) its barycentric coordinates there
    normal_offsets: np.ndarray  # (m,) displacement along the vertex normal, in the mesh's units
    rotation: np.ndarray  # (3, 3), about the rest mesh's centroid
    centre: np.ndarray  # (3,) that centroid

    @property
    def vertices(self) -> int:
        return len(self.located_face)

    def located(self, values: np.ndarray, old_faces: np.ndarray) -> np.ndarray:
        """Per-vertex values of the old mesh (n, ...) carried to the new vertices by location."""
        return located_points(self.located_face, self.located_bary, values, old_faces)

    def positions(self, V: np.ndarray, old_faces: np.ndarray) -> np.ndarray:
        """The perturbed positions (m, 3) of one frame V (n, 3) of the old mesh: located, offset
        along this frame's normals (so noise moves with the material), then turned."""
        U = self.located(V, old_faces)
        if self.normal_offsets.any():
            U = U + self.normal_offsets[:, None] * vertex_normals(U, self.faces)
        return (U - self.centre) @ self.rotation.T + self.centre

    def frames(self, frames: np.ndarray, old_faces: np.ndarray) -> np.ndarray:
        """Every frame (n, T, 3) of a sequence, perturbed alike: (m, T, 3)."""
        return np.stack([self.positions(frames[:, t], old_faces) for t in range(frames.shape[1])], axis=1)


def _unchanged(V: np.ndarray, F: np.ndarray) -> Resampling:
    faces, bary = vertex_locations(F, len(V))
    return Resampling(F, faces, bary, np.zeros(len(V)), np.eye(3), V.mean(0))


def _relocated(V: np.ndarray, F: np.ndarray, U: np.ndarray, G: np.ndarray) -> Resampling:
    """A new mesh (U, G) lying on (V, F), its vertices located on it by their closest points."""
    faces, bary, _ = surface_locations(U, V, F)
    return Resampling(G, faces, bary, np.zeros(len(U)), np.eye(3), V.mean(0))


class Perturbation:
    """One kind of perturbation; `plan` draws it for one mesh at rest from `rng`. `up_axis` is the
    data's vertical (z for the falling patches, data.up_axis for the shapes)."""

    name = "none"
    changes_geometry = True  # False: intrinsic quantities (HKS, geodesics) are unchanged
    changes_connectivity = False  # True: new vertices, whose geodesics the clean shape's cannot give

    def __init__(self, seed: int = 0):
        if int(seed) < 0:
            raise ConfigError(f"perturb.seed={seed}: give a seed of 0 or more (numpy's generators take no other)")
        self.seed = int(seed)

    def plan(self, V: np.ndarray, F: np.ndarray, rng: np.random.Generator, up_axis: str) -> Resampling:
        raise NotImplementedError

    def record(self) -> dict:
        """What results.json records: the name and every parameter."""
        return {"name": self.name, **vars(self)}


class Remesh(Perturbation):
    """Isotropic remeshing onto the same surface (gpytoolbox's remesh_botsch, boundaries kept): new
    connectivity at about `vertices` vertices, or at each mesh's own count when null. Each mesh's
    remeshing is deterministic; the seed is recorded for symmetry with the others."""

    name = "remesh"
    changes_connectivity = True

    def __init__(self, vertices: int | None = None, seed: int = 0):
        super().__init__(seed)
        if vertices is not None and vertices < 20:
            raise ConfigError(f"perturb.vertices={vertices}: remesh to 20 vertices or more, or null for each one's own")
        self.vertices = vertices

    def plan(self, V, F, rng, up_axis):
        U, G = remesh(V, F, self.vertices or len(V), name="the test mesh")
        return _relocated(V, F, U, G)


class Decimate(Perturbation):
    """Shortest-edge collapses to the edges' midpoints (libigl's decimate) to about `fraction` of the
    vertices. The new vertices sit where the collapses put them, near but not always on the old
    surface: they are located at their closest points."""

    name = "decimate"
    changes_connectivity = True

    def __init__(self, fraction: float = 0.5, seed: int = 0):
        super().__init__(seed)
        if not 0.05 <= fraction < 1:
            raise ConfigError(f"perturb.fraction={fraction}: keep between 0.05 and 1 (exclusive) of the vertices")
        self.fraction = float(fraction)

    def plan(self, V, F, rng, up_axis):
        U, G = decimated(V, F, self.fraction * len(V))
        validate_mesh(U, G, name="the test mesh after decimation")
        return _relocated(V, F, U, G)


class Noise(Perturbation):
    """Gaussian offsets along the vertex normals, of standard deviation `sigma` mean edge lengths."""

    name = "noise"

    def __init__(self, sigma: float = 0.2, seed: int = 0):
        super().__init__(seed)
        if not sigma > 0:
            raise ConfigError(f"perturb.sigma={sigma}: give a positive standard deviation, in mean edge lengths")
        self.sigma = float(sigma)

    def plan(self, V, F, rng, up_axis):
        offsets = rng.standard_normal(len(V)) * self.sigma * mean_edge_length(V, F)
        return replace(_unchanged(V, F), normal_offsets=offsets)


class Rotation(Perturbation):
    """A rigid turn about the mesh's centroid: about the data's up axis (`vertical`) or uniform over
    SO(3) (`so3`), drawn per mesh."""

    name = "rotation"
    changes_geometry = False

    def __init__(self, kind: str = "so3", seed: int = 0):
        super().__init__(seed)
        if kind not in ROTATIONS or kind == "none":
            raise ConfigError(f"perturb.kind={kind!r}: choose vertical or so3")
        self.kind = kind

    def plan(self, V, F, rng, up_axis):
        return replace(_unchanged(V, F), rotation=random_rotation(rng, self.kind, up_axis))
