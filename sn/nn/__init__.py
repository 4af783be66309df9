from sn.nn.backbone import MODELS, SurfaceNetwork, count_parameters, model_label, paper_rank
from sn.nn.blocks import OPERATORS, SurfaceBlock

__all__ = ["MODELS", "OPERATORS", "SurfaceBlock", "SurfaceNetwork", "count_parameters", "model_label", "paper_rank"]
