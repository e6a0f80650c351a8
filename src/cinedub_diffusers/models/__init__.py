from .autoencoder_cinedub import CineDubAutoencoderOobleck
from .transformer_cinedub import CineDubConditions, CineDubTransformer1DModel

__all__ = ["CineDubAutoencoderOobleck", "CineDubConditions", "CineDubTransformer1DModel"]
