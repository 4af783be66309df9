"""The operators a block can mix its features with, one file each. A file of this package that
defines an Operator subclass with a `name` adds that operator: importing the package imports
every file, and the subclass registers itself in OPERATORS."""

import importlib
import pkgutil

from sn.nn.operators.base import OPERATORS, FaceStream, Operator, PerMesh

for _module in pkgutil.iter_modules(__path__):
    importlib.import_module(f"{__name__}.{_module.name}")

__all__ = ["OPERATORS", "FaceStream", "Operator", "PerMesh"]
