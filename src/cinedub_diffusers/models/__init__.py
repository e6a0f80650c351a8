# Every component class is imported with the package's models: diffusers resolves a saved component's module
# (`model_index.json` names e.g. `cinedub_diffusers.models.synchformer`) only if the process has imported it.
from .autoencoders.autoencoder_cinedub import CineDubAutoencoderOobleck
from .synchformer import SynchformerVisionModel
from .transformers.conditioning_cinedub import CineDubConditions
from .transformers.transformer_cinedub import CineDubTransformer1DModel

__all__ = ["CineDubAutoencoderOobleck", "CineDubConditions", "CineDubTransformer1DModel", "SynchformerVisionModel"]
