from .autoencoder_cinedub import CineDubAutoencoderOobleck
from .autoencoder_mel import CineDubMelAutoencoder

__all__ = ["CineDubAutoencoderOobleck", "CineDubMelAutoencoder"]
