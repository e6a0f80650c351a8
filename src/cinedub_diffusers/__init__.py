"""cinedub-diffusers: the diffusers-native implementation of CineDub video dubbing.

Public names are imported lazily so that `cinedub --help` does not pay for importing torch and diffusers.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

__version__ = "0.1.0"

_LAZY = {
    # diffusers resolves a component's loading methods by looking this name up in the component's library module
    "ModelMixin": "diffusers.models.modeling_utils",
    "CineDubPipeline": "cinedub_diffusers.pipelines.pipeline_cinedub",
    "CineDubLongFormPipeline": "cinedub_diffusers.pipelines.pipeline_cinedub_longform",
    "CineDubPipelineOutput": "cinedub_diffusers.pipelines.pipeline_output",
    "BundledTranscript": "cinedub_diffusers.transcript",
    "SynchformerVisionModel": "cinedub_diffusers.models.synchformer",
    "TranscriptSegment": "cinedub_diffusers.transcript",
    "CineDubTransformer1DModel": "cinedub_diffusers.models.transformers.transformer_cinedub",
    "CineDubConditions": "cinedub_diffusers.models.transformers.conditioning_cinedub",
    "CineDubAutoencoderOobleck": "cinedub_diffusers.models.autoencoders.autoencoder_cinedub",
    "CineDubMelAutoencoder": "cinedub_diffusers.models.autoencoders.autoencoder_mel",
    "UniversalHifiGan": "cinedub_diffusers.models.hifigan",
}

__all__ = [
    "BundledTranscript",
    "CineDubAutoencoderOobleck",
    "CineDubConditions",
    "CineDubLongFormPipeline",
    "CineDubMelAutoencoder",
    "CineDubPipeline",
    "CineDubPipelineOutput",
    "CineDubTransformer1DModel",
    "SynchformerVisionModel",
    "TranscriptSegment",
    "UniversalHifiGan",
]

if TYPE_CHECKING:  # pragma: no cover
    from .models.autoencoders.autoencoder_cinedub import CineDubAutoencoderOobleck
    from .models.autoencoders.autoencoder_mel import CineDubMelAutoencoder
    from .models.hifigan import UniversalHifiGan
    from .models.synchformer import SynchformerVisionModel
    from .models.transformers.conditioning_cinedub import CineDubConditions
    from .models.transformers.transformer_cinedub import CineDubTransformer1DModel
    from .pipelines.pipeline_cinedub import CineDubPipeline
    from .pipelines.pipeline_cinedub_longform import CineDubLongFormPipeline
    from .pipelines.pipeline_output import CineDubPipelineOutput
    from .transcript import BundledTranscript, TranscriptSegment


def __getattr__(name: str):
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'cinedub_diffusers' has no attribute {name!r}")
