from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from diffusers.utils import BaseOutput


@dataclass
class CineDubPipelineOutput(BaseOutput):
    """Output of `CineDubPipeline`.

    Args:
        audios: `[B, 1, samples]` waveforms (numpy or torch), `samples` the longest row's; each row is its clip's
            duration long (`audio_lengths`) and zero after it. With `output_type="latent"`, the latents `[B, C, T]`.
        sample_rate: samples per second of `audios`.
        audio_lengths: samples of each row's clip (`audios[i, :, :audio_lengths[i]]` is row i trimmed).
        windows: for a long video with `return_windows=True`, what each window made (`longform.WindowOutput`s).
    """

    audios: np.ndarray | torch.Tensor
    sample_rate: int
    audio_lengths: list[int] | None = None
    windows: list | None = None
