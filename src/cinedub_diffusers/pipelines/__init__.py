from .pipeline_cinedub import CineDubPipeline
from .pipeline_output import CineDubPipelineOutput

__all__ = ["CineDubPipeline", "CineDubPipelineOutput"]
