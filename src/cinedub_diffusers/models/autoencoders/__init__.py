from .autoencoder_cinedub import CineDubAutoencoderOobleck

__all__ = ["CineDubAutoencoderOobleck"]
