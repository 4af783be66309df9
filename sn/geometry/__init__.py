"""Mesh I/O and differential operators (numpy/scipy only; no torch here)."""

from sn.geometry.mesh import MeshError, load_mesh, normalise, triangle_quality, validate_mesh
from sn.geometry.operators import corner_geometry, dirac, face_areas, laplacian, vertex_areas
from sn.geometry.patches import grow_ring_patch, random_patch
from sn.geometry.simulate import FallParams, fall_sequence, simulate_fall
from sn.geometry.sources import load_cgal_mesh, load_cgal_meshes, prepare_source

__all__ = [
    "FallParams",
    "MeshError",
    "corner_geometry",
    "dirac",
    "face_areas",
    "fall_sequence",
    "grow_ring_patch",
    "laplacian",
    "load_cgal_mesh",
    "load_cgal_meshes",
    "load_mesh",
    "normalise",
    "prepare_source",
    "random_patch",
    "simulate_fall",
    "triangle_quality",
    "validate_mesh",
    "vertex_areas",
]
