from sn.nn.backbone import PATTERNS, SurfaceNetwork, count_parameters
from sn.nn.blocks import OPERATORS, SurfaceBlock

__all__ = ["OPERATORS", "PATTERNS", "SurfaceBlock", "SurfaceNetwork", "count_parameters"]
