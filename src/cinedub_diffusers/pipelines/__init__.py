"""The pipelines. Imported lazily (like the package root), so that `pipelines.loading` costs no torch import."""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

_LAZY = {
    "CineDubPipeline": ".pipeline_cinedub",
    "CineDubLongFormPipeline": ".pipeline_cinedub_longform",
    "CineDubPipelineOutput": ".pipeline_output",
}
__all__ = ["CineDubLongFormPipeline", "CineDubPipeline", "CineDubPipelineOutput"]

if TYPE_CHECKING:  # pragma: no cover
    from .pipeline_cinedub import CineDubPipeline
    from .pipeline_cinedub_longform import CineDubLongFormPipeline
    from .pipeline_output import CineDubPipelineOutput


def __getattr__(name: str):
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name], __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
