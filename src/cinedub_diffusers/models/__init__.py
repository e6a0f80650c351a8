# Every component class is imported with the package's models: diffusers resolves a saved component's module
# (`model_index.json` names e.g. `cinedub_diffusers.models.synchformer`) only if the process has imported it.
import sys

from .autoencoders import autoencoder_cinedub
from .autoencoders.autoencoder_cinedub import CineDubAutoencoderOobleck
from .autoencoders.autoencoder_mel import CineDubMelAutoencoder
from .hifigan import UniversalHifiGan
from .synchformer import SynchformerVisionModel
from .transformers import transformer_cinedub
from .transformers.conditioning_cinedub import CineDubConditions
from .transformers.transformer_cinedub import CineDubTransformer1DModel

# Folders saved before the models moved to transformers/ and autoencoders/ name the old modules in model_index.json,
# and diffusers looks a component's module up in `sys.modules`: those names resolve to the modules that hold the
# classes now.
sys.modules.setdefault(f"{__name__}.transformer_cinedub", transformer_cinedub)
sys.modules.setdefault(f"{__name__}.autoencoder_cinedub", autoencoder_cinedub)

__all__ = [
    "CineDubAutoencoderOobleck",
    "CineDubConditions",
    "CineDubMelAutoencoder",
    "CineDubTransformer1DModel",
    "SynchformerVisionModel",
    "UniversalHifiGan",
]
