from sn.nn.backbone import MODELS, SurfaceNetwork, count_parameters, model_label, paper_rank
from sn.nn.blocks import SurfaceBlock
from sn.nn.operators import OPERATORS

__all__ = ["MODELS", "OPERATORS", "SurfaceBlock", "SurfaceNetwork", "count_parameters", "model_label", "paper_rank"]
