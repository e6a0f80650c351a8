"""cinedub-diffusers: the diffusers-native implementation of CineDub video dubbing.

Public names are imported lazily so that `cinedub --help` does not pay for importing torch and diffusers.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

__version__ = "0.1.0"

_LAZY = {
    "CineDubTransformer1DModel": "cinedub_diffusers.models.transformer_cinedub",
    "CineDubConditions": "cinedub_diffusers.models.transformer_cinedub",
    "CineDubAutoencoderOobleck": "cinedub_diffusers.models.autoencoder_cinedub",
}

__all__ = ["CineDubAutoencoderOobleck", "CineDubConditions", "CineDubTransformer1DModel"]

if TYPE_CHECKING:  # pragma: no cover
    from .models.autoencoder_cinedub import CineDubAutoencoderOobleck
    from .models.transformer_cinedub import CineDubConditions, CineDubTransformer1DModel


def __getattr__(name: str):
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'cinedub_diffusers' has no attribute {name!r}")
