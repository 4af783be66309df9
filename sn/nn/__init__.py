from sn.nn.backbone import (
    TABLE_1,
    SurfaceNetwork,
    count_parameters,
    model_label,
    paper_rank,
    shipped_model,
    with_declared_pattern,
)
from sn.nn.blocks import SurfaceBlock
from sn.nn.operators import OPERATORS

__all__ = [
    "OPERATORS",
    "TABLE_1",
    "SurfaceBlock",
    "SurfaceNetwork",
    "count_parameters",
    "model_label",
    "paper_rank",
    "shipped_model",
    "with_declared_pattern",
]
