from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from diffusers.utils import BaseOutput


@dataclass
class CineDubPipelineOutput(BaseOutput):
    """Output of `CineDubPipeline`.

    Args:
        audios: `[B, 1, samples]` waveforms trimmed to each row's duration (a list of `[1, samples_i]` when the rows'
            durations differ), or the latents `[B, C, T]` with `output_type="latent"`.
        sample_rate: samples per second of `audios`.
    """

    audios: np.ndarray | torch.Tensor | list
    sample_rate: int
