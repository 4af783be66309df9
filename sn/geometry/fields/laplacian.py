"""The Laplace network's field (sn.nn.operators.laplace): Δ, the cotangent Laplacian
(sn.geometry.differential.laplacian)."""

from sn.geometry.differential import laplacian
from sn.geometry.fields import FieldFamily, register_fields

register_fields(FieldFamily(("laplacian",), laplacian))
