# Copyright 2026 The cinedub-diffusers authors. Licensed under the Apache License, Version 2.0.
"""A small autoencoder of HiFi-GAN's log mel, at the pipeline's latent rate (issue 23).

16 kHz audio -> 22.05 kHz (`reference_audio.resample_as_released`, torchaudio's sinc) -> `hifigan_log_mel` (80 bands,
hop 256) -> a conv encoder -> a Gaussian latent of 640 samples a frame at 16 kHz (25 frames/s), the Oobleck VAE's
rate; the decoder gives the log mel back, for the universal HiFi-GAN (`conversion.load_universal_hifigan`) to vocode.
A latent frame is 882 samples at 22.05 kHz, 3.4453 mel frames: the two rates meet by linear interpolation at the
frames' exact centres, so a frame's features do not depend on the clip's length.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F
from diffusers.configuration_utils import ConfigMixin, register_to_config
from diffusers.models.autoencoders.autoencoder_oobleck import OobleckDiagonalGaussianDistribution
from diffusers.models.autoencoders.vae import AutoencoderMixin, DecoderOutput
from diffusers.models.modeling_outputs import AutoencoderKLOutput
from diffusers.models.modeling_utils import ModelMixin
from diffusers.utils.accelerate_utils import apply_forward_hook

from ...reference_audio import resample_as_released
from .mel import HIFIGAN_SAMPLE_RATE, HOP_LENGTH, NUM_MELS, hifigan_log_mel

SAMPLE_RATE = 16000
LATENT_HOP = 640  # samples of 16 kHz audio per latent frame (25 frames/s)
LATENT_HOP_22K = LATENT_HOP * HIFIGAN_SAMPLE_RATE // SAMPLE_RATE  # 882: the same frame at 22.05 kHz
# A mel frame (not centred, reflect-padded by 384) is centred on sample 256 f + 128 of the 22.05 kHz audio; a latent
# frame t on sample 882 t + 441.
_MEL_CENTRE = HOP_LENGTH // 2
_LATENT_CENTRE = LATENT_HOP_22K / 2


def mel_frames(latent_frames: int) -> int:
    """The log-mel frames of `latent_frames` latents: `ceil(T * 882 / 256)`, the vocoder's frames covering exactly
    `T * 640` samples at 16 kHz (their last `F * 256 - T * 882` samples at 22.05 kHz are trimmed after vocoding)."""
    return -(-latent_frames * LATENT_HOP_22K // HOP_LENGTH)


def latent_frames(mel_frames: int) -> int:
    """The inverse of `mel_frames` (`F * 256 // 882`: F grows by 3 or 4 a latent frame, never by less than 1)."""
    return mel_frames * HOP_LENGTH // LATENT_HOP_22K


def _interpolate_frames(x: torch.Tensor, positions: torch.Tensor) -> torch.Tensor:
    """`x` `[B, C, L]` read at fractional frame `positions` `[L']` (linear, clamped to the ends) -> `[B, C, L']`."""
    positions = positions.clamp(0, x.shape[-1] - 1)
    low = positions.floor().long()
    high = (low + 1).clamp(max=x.shape[-1] - 1)
    weight = (positions - low).to(x.dtype)
    return x[..., low] * (1 - weight) + x[..., high] * weight


def _posterior(
    parameters: torch.Tensor, return_dict: bool
) -> AutoencoderKLOutput | tuple[OobleckDiagonalGaussianDistribution]:
    posterior = OobleckDiagonalGaussianDistribution(parameters)
    return AutoencoderKLOutput(latent_dist=posterior) if return_dict else (posterior,)


class _ResidualBlock(nn.Module):
    """GELU -> dilated conv (kernel 3) -> GELU -> 1x1 conv, added to the input."""

    def __init__(self, channels: int, dilation: int):
        super().__init__()
        self.conv = nn.Conv1d(channels, channels, 3, padding=dilation, dilation=dilation)
        self.mix = nn.Conv1d(channels, channels, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.mix(F.gelu(self.conv(F.gelu(x))))


def _stage(channels: int, num_blocks: int) -> nn.Sequential:
    return nn.Sequential(*(_ResidualBlock(channels, 3**i) for i in range(num_blocks)))


class CineDubMelAutoencoder(ModelMixin, AutoencoderMixin, ConfigMixin):
    r"""
    An autoencoder of HiFi-GAN's 80-band log mel: 16 kHz mono audio in, a Gaussian latent of `latent_channels` at 25
    frames/s (640 samples a frame, as the CineDub Oobleck VAE), the log mel out. The vocoder is not part of the model
    (it is the pipeline's to hold, as AudioLDM's `vocoder`): `mel_to_waveform` vocodes a decoded mel to 16 kHz.

    Args:
        latent_channels (`int`, *optional*, defaults to 16):
            Channels of the latent (the transformer's `in_channels`).
        hidden_channels (`int`, *optional*, defaults to 128):
            Width of the encoder's and the decoder's convs.
        num_blocks (`int`, *optional*, defaults to 3):
            Residual blocks (dilations 1, 3, 9, ...) at the mel rate, in the encoder and in the decoder; half as many
            (at least one) at the latent rate.
        mel_mean (`float`, *optional*, defaults to -6.0):
            Subtracted from the log mel before the encoder (and added to the decoder's output).
        mel_std (`float`, *optional*, defaults to 2.5):
            The log mel is divided by it before the encoder (and the decoder's output multiplied).
        sampling_rate (`int`, *optional*, defaults to 16000):
            The audio's rate; only 16 kHz (CineDub's) is supported.
    """

    _supports_gradient_checkpointing = False

    @register_to_config
    def __init__(
        self,
        latent_channels: int = 16,
        hidden_channels: int = 128,
        num_blocks: int = 3,
        mel_mean: float = -6.0,
        mel_std: float = 2.5,
        sampling_rate: int = SAMPLE_RATE,
    ):
        super().__init__()
        if sampling_rate != SAMPLE_RATE:
            raise ValueError(f"CineDubMelAutoencoder: sampling_rate must be {SAMPLE_RATE}, got {sampling_rate}")
        latent_blocks = max(1, num_blocks // 2)
        self.encoder = nn.ModuleDict(
            {
                "conv_in": nn.Conv1d(NUM_MELS, hidden_channels, 5, padding=2),
                "mel_blocks": _stage(hidden_channels, num_blocks),
                "latent_blocks": _stage(hidden_channels, latent_blocks),
                "conv_out": nn.Conv1d(hidden_channels, 2 * latent_channels, 1),
            }
        )
        self.decoder = nn.ModuleDict(
            {
                "conv_in": nn.Conv1d(latent_channels, hidden_channels, 3, padding=1),
                "latent_blocks": _stage(hidden_channels, latent_blocks),
                "mel_blocks": _stage(hidden_channels, num_blocks),
                "conv_out": nn.Conv1d(hidden_channels, NUM_MELS, 5, padding=2),
            }
        )
        self.hop_length = LATENT_HOP
        self.use_slicing = False

    def log_mel(self, waveform: torch.Tensor) -> torch.Tensor:
        """16 kHz audio `[B, 1, N]` -> the target log mel `[B, 80, mel_frames(N // 640)]`: the first `N // 640 * 640`
        samples (the Oobleck VAE's latent length rule) at 22.05 kHz, zero-padded to whole mel frames."""
        if waveform.dim() != 3 or waveform.shape[1] != 1:
            raise ValueError(f"CineDubMelAutoencoder takes mono audio [batch, 1, samples], got {tuple(waveform.shape)}")
        frames = waveform.shape[-1] // LATENT_HOP
        if frames == 0:
            raise ValueError(f"CineDubMelAutoencoder needs at least {LATENT_HOP} samples, got {waveform.shape[-1]}")
        wave = resample_as_released(waveform[:, 0, : frames * LATENT_HOP].float(), SAMPLE_RATE, HIFIGAN_SAMPLE_RATE)
        return hifigan_log_mel(F.pad(wave, (0, mel_frames(frames) * HOP_LENGTH - wave.shape[-1])))

    def _encode_mel(self, mel: torch.Tensor) -> torch.Tensor:
        frames = latent_frames(mel.shape[-1])
        x = (mel.to(self.dtype) - self.config.mel_mean) / self.config.mel_std
        x = self.encoder["mel_blocks"](self.encoder["conv_in"](x))
        t = torch.arange(frames, device=x.device, dtype=torch.float64)
        x = _interpolate_frames(x, (t * LATENT_HOP_22K + _LATENT_CENTRE - _MEL_CENTRE) / HOP_LENGTH)
        return self.encoder["conv_out"](F.gelu(self.encoder["latent_blocks"](x)))

    @apply_forward_hook
    def encode_log_mel(
        self, log_mel: torch.Tensor, return_dict: bool = True
    ) -> AutoencoderKLOutput | tuple[OobleckDiagonalGaussianDistribution]:
        """`encode` from the log mel `[B, 80, mel_frames(T)]` that `log_mel` computes -> the posterior of `T` frames."""
        if latent_frames(log_mel.shape[-1]) == 0 or mel_frames(latent_frames(log_mel.shape[-1])) != log_mel.shape[-1]:
            raise ValueError(f"{log_mel.shape[-1]} mel frames are no mel_frames(T) of a whole number T of latents")
        if self.use_slicing and log_mel.shape[0] > 1:
            parameters = torch.cat([self._encode_mel(row) for row in log_mel.split(1)])
        else:
            parameters = self._encode_mel(log_mel)
        return _posterior(parameters, return_dict)

    def _decode(self, z: torch.Tensor) -> torch.Tensor:
        x = self.decoder["latent_blocks"](self.decoder["conv_in"](z))
        f = torch.arange(mel_frames(z.shape[-1]), device=x.device, dtype=torch.float64)
        x = _interpolate_frames(x, (f * HOP_LENGTH + _MEL_CENTRE - _LATENT_CENTRE) / LATENT_HOP_22K)
        x = self.decoder["conv_out"](F.gelu(self.decoder["mel_blocks"](x)))
        return x * self.config.mel_std + self.config.mel_mean

    def decode_context(self, vocoder_reach: float = 0.0) -> int:
        """Latent frames to decode past the last one a cut needs, so that its samples are those of the whole decode:
        this decoder's reach (conv_in, the latent-rate blocks, the interpolation, the mel-rate blocks and conv_out)
        plus `vocoder_reach` mel frames (`hifigan_reach`) and one for the 16 kHz resampling (9 samples at 22.05
        kHz), rounded up to whole latent frames."""
        num_blocks = self.config.num_blocks
        latent = 2 + sum(3**i for i in range(max(1, num_blocks // 2)))
        mel = 2 + sum(3**i for i in range(num_blocks)) + vocoder_reach + 1
        return latent + math.ceil(mel * HOP_LENGTH / LATENT_HOP_22K)

    @apply_forward_hook
    def encode(
        self, x: torch.Tensor, return_dict: bool = True
    ) -> AutoencoderKLOutput | tuple[OobleckDiagonalGaussianDistribution]:
        r"""
        Encode 16 kHz audio into the latent's posterior.

        Args:
            x (`torch.Tensor` of shape `(batch_size, 1, num_samples)`):
                Mono audio at 16 kHz; `num_samples // 640` latent frames are made (the tail is dropped).
            return_dict (`bool`, *optional*, defaults to `True`):
                Whether to return an [`~models.modeling_outputs.AutoencoderKLOutput`] instead of a plain tuple.

        Returns:
            [`~models.modeling_outputs.AutoencoderKLOutput`] or `tuple`: the posterior, an
            `OobleckDiagonalGaussianDistribution` (mean and softplus scale, as the CineDub Oobleck VAE's, so the
            pipeline's reference-audio path can rebuild it from its `parameters`), of shape
            `(batch_size, latent_channels, num_samples // 640)`.
        """
        if self.use_slicing and x.shape[0] > 1:  # the front end too: a row is the same in a batch as alone
            parameters = torch.cat([self._encode_mel(self.log_mel(row)) for row in x.split(1)])
        else:
            parameters = self._encode_mel(self.log_mel(x))
        return _posterior(parameters, return_dict)

    @apply_forward_hook
    def decode(self, z: torch.Tensor, return_dict: bool = True) -> DecoderOutput | tuple[torch.Tensor]:
        r"""
        Decode latents into HiFi-GAN's log mel (deterministic).

        Args:
            z (`torch.Tensor` of shape `(batch_size, latent_channels, num_frames)`):
                Latents at 25 frames/s.
            return_dict (`bool`, *optional*, defaults to `True`):
                Whether to return a [`~models.autoencoders.vae.DecoderOutput`] instead of a plain tuple.

        Returns:
            [`~models.autoencoders.vae.DecoderOutput`] or `tuple`: the log mel, of shape
            `(batch_size, 80, mel_frames(num_frames))`; `mel_to_waveform` vocodes it to `num_frames * 640` samples.
        """
        if self.use_slicing and z.shape[0] > 1:
            decoded = torch.cat([self._decode(row) for row in z.split(1)])
        else:
            decoded = self._decode(z)
        if not return_dict:
            return (decoded,)
        return DecoderOutput(sample=decoded)

    def forward(
        self,
        sample: torch.Tensor,
        sample_posterior: bool = False,
        return_dict: bool = True,
        generator: torch.Generator | None = None,
    ) -> DecoderOutput | tuple[torch.Tensor]:
        r"""
        Encode and decode: 16 kHz audio `(batch_size, 1, num_samples)` -> its reconstructed log mel.

        Args:
            sample (`torch.Tensor`): Mono 16 kHz audio.
            sample_posterior (`bool`, *optional*, defaults to `False`):
                Whether to sample from the posterior (else its mode, the mean).
            return_dict (`bool`, *optional*, defaults to `True`):
                Whether to return a [`~models.autoencoders.vae.DecoderOutput`] instead of a plain tuple.
            generator (`torch.Generator`, *optional*):
                A [`torch.Generator`](https://pytorch.org/docs/stable/generated/torch.Generator.html) for the posterior
                sample.
        """
        posterior = self.encode(sample).latent_dist
        z = posterior.sample(generator=generator) if sample_posterior else posterior.mode()
        return self.decode(z, return_dict=return_dict)

    @staticmethod
    def mel_to_waveform(log_mel: torch.Tensor, vocoder: nn.Module) -> torch.Tensor:
        """A decoded log mel `[B, 80, mel_frames(T)]` -> 16 kHz audio `[B, 1, T * 640]`: `vocoder` (a
        `SpeechT5HifiGan`, e.g. `load_universal_hifigan()`) gives `F * 256` samples at 22.05 kHz, trimmed to `T * 882`
        and resampled (`resample_as_released`)."""
        frames = latent_frames(log_mel.shape[-1])
        if frames == 0 or mel_frames(frames) != log_mel.shape[-1]:
            raise ValueError(f"{log_mel.shape[-1]} mel frames are no mel_frames(T) of a whole number T of latents")
        parameter = next(vocoder.parameters())
        audio = vocoder(log_mel.transpose(1, 2).to(device=parameter.device, dtype=parameter.dtype))
        audio = audio.reshape(log_mel.shape[0], -1)[:, : frames * LATENT_HOP_22K]
        return resample_as_released(audio.float(), HIFIGAN_SAMPLE_RATE, SAMPLE_RATE)[:, None]
