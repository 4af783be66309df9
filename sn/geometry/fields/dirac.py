"""The Dirac network's fields (sn.nn.operators.dirac): D and its adjoint D_adj (sn.geometry.differential.dirac)."""

from sn.geometry.differential import dirac
from sn.geometry.fields import FieldFamily, register_fields

register_fields(FieldFamily(("dirac", "dirac_adj"), dirac))
