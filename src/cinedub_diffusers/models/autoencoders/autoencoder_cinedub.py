# Copyright 2026 The cinedub-diffusers authors. Licensed under the Apache License, Version 2.0.
"""The CineDub waveform VAE is `diffusers.AutoencoderOobleck`; this file only widens its last encoder conv.

diffusers' Oobleck encoder always ends in `encoder_hidden_size` channels (mean | scale). The released model fits
that (128 channels, 2 x 64 latents) and converts to a plain `AutoencoderOobleck`. A stable-audio-tools config whose
encoder `latent_dim` differs from its `channels` (the tiny golden fixture: 4 channels, 2 x 8 latents) needs the one
extra setting below; everything else is diffusers' own code.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterator
from contextlib import contextmanager

import torch.nn as nn
from diffusers import AutoencoderOobleck
from diffusers.configuration_utils import register_to_config
from diffusers.models.modeling_utils import ModelMixin  # noqa: F401  (diffusers looks this name up in the module)
from torch.nn.utils import weight_norm


@contextmanager
def legacy_weight_norm() -> Iterator[None]:
    """Silence torch's FutureWarning about the legacy `weight_norm` while building an Oobleck VAE.

    diffusers' `AutoencoderOobleck` builds its convs with it (its checkpoints store weight_g / weight_v): the warning
    fires on every build or load and is nothing a user can act on.
    """
    with warnings.catch_warnings():
        warnings.filterwarnings(
            "ignore", message=r"`torch\.nn\.utils\.weight_norm` is deprecated", category=FutureWarning
        )
        yield


class CineDubAutoencoderOobleck(AutoencoderOobleck):
    r"""
    `AutoencoderOobleck` whose encoder outputs `encoder_output_channels` (= 2 x latent channels); the other arguments
    are `AutoencoderOobleck`'s.

    Args:
        encoder_output_channels (`int`, *optional*):
            Width of the encoder's final conv; `None` means `encoder_hidden_size`, i.e. exactly `AutoencoderOobleck`.
    """

    @register_to_config
    def __init__(
        self,
        encoder_hidden_size: int = 128,
        downsampling_ratios: list[int] = (2, 2, 4, 4, 10),
        channel_multiples: list[int] = (1, 2, 4, 8, 16),
        decoder_channels: int = 128,
        decoder_input_channels: int = 64,
        audio_channels: int = 1,
        sampling_rate: int = 16000,
        encoder_output_channels: int | None = None,
    ):
        with legacy_weight_norm():
            super().__init__(
                encoder_hidden_size=encoder_hidden_size,
                downsampling_ratios=list(downsampling_ratios),
                channel_multiples=list(channel_multiples),
                decoder_channels=decoder_channels,
                decoder_input_channels=decoder_input_channels,
                audio_channels=audio_channels,
                sampling_rate=sampling_rate,
            )
            if encoder_output_channels not in (None, encoder_hidden_size):
                last = self.encoder.conv2
                self.encoder.conv2 = weight_norm(nn.Conv1d(last.in_channels, encoder_output_channels, 3, padding=1))
