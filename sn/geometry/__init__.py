"""Mesh I/O, the cotangent Laplacian Δ and Dirac D (differential.py) and the mesh fields an operator
reads (fields/). numpy/scipy only; no torch here."""

from sn.geometry.mesh import MeshError, load_mesh, normalise, triangle_quality, validate_mesh
from sn.geometry.differential import dirac, face_areas, laplacian, vertex_areas
from sn.geometry.patches import grow_ring_patch, random_patch
from sn.geometry.simulate import FallParams, fall_sequence, simulate_fall
from sn.geometry.sources import load_cgal_mesh, load_cgal_meshes, prepare_source

__all__ = [
    "FallParams",
    "MeshError",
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
