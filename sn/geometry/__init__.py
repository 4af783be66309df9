"""Mesh I/O and differential operators (numpy/scipy only; no torch here)."""
from sn.geometry.mesh import MeshError, load_mesh, normalise, triangle_quality, validate_mesh
from sn.geometry.operators import dirac, face_areas, laplacian, vertex_areas
from sn.geometry.patches import grow_ring_patch, random_patch
from sn.geometry.simulate import FallParams, fall_sequence, simulate_fall
from sn.geometry.sources import load_cgal_mesh, load_cgal_meshes, prepare_source
