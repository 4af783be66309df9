"""Mesh I/O and differential operators (numpy/scipy only; no torch here)."""
from sn.geometry.mesh import MeshError, load_mesh, normalise, validate_mesh
from sn.geometry.operators import dirac, face_areas, laplacian, vertex_areas
