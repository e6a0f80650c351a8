from .conditioning_cinedub import CineDubConditionEmbedder, CineDubConditions
from .transformer_cinedub import CineDubPreparedConditions, CineDubTransformer1DModel

__all__ = [
    "CineDubConditionEmbedder",
    "CineDubConditions",
    "CineDubPreparedConditions",
    "CineDubTransformer1DModel",
]
