# Copyright 2026 The cinedub-diffusers authors. Licensed under the Apache License, Version 2.0.
"""The log mel spectrogram HiFi-GAN was trained on (jik876/hifi-gan `meldataset.mel_spectrogram`, V1 settings).

22.05 kHz audio, n_fft 1024, hop 256, Hann window 1024, 80 Slaney mel bands (librosa's `filters.mel`, htk False,
norm "slaney") from 0 to 8 kHz, natural log clamped at 1e-5. The audio is reflect-padded by (n_fft - hop) / 2 on each
side and not centred, so `n` samples give `n // 256` frames and the vocoder gives `256` samples per frame back.
"""

from __future__ import annotations

import functools

import numpy as np
import torch
from transformers.audio_utils import mel_filter_bank

HIFIGAN_SAMPLE_RATE = 22050
N_FFT = 1024
HOP_LENGTH = 256
NUM_MELS = 80
F_MAX = 8000.0
LOG_FLOOR = 1e-5  # the clamp before the log: log(1e-5) = -11.51 is the mel of silence


@functools.lru_cache(maxsize=1)
def hifigan_mel_filterbank() -> np.ndarray:
    """librosa.filters.mel(sr=22050, n_fft=1024, n_mels=80, fmin=0, fmax=8000) (Slaney): float32 `[80, 513]`."""
    bank = mel_filter_bank(N_FFT // 2 + 1, NUM_MELS, 0.0, F_MAX, HIFIGAN_SAMPLE_RATE, norm="slaney", mel_scale="slaney")
    return bank.T.astype(np.float32)  # computed in float64 and cast, as librosa does


def hifigan_log_mel(wave: torch.Tensor) -> torch.Tensor:
    """22.05 kHz audio `[batch, samples]` (or `[samples]`) -> HiFi-GAN's log mel `[batch, 80, samples // 256]`.

    `SpeechT5HifiGan` takes its transpose, `[batch, frames, 80]`.
    """
    wave = wave.float()
    if wave.dim() == 1:
        wave = wave.unsqueeze(0)
    pad = (N_FFT - HOP_LENGTH) // 2
    wave = torch.nn.functional.pad(wave.unsqueeze(1), (pad, pad), mode="reflect").squeeze(1)
    window = torch.hann_window(N_FFT, device=wave.device)
    spec = torch.stft(wave, N_FFT, HOP_LENGTH, N_FFT, window, center=False, onesided=True, return_complex=True)
    magnitude = torch.sqrt(spec.real.square() + spec.imag.square() + 1e-9)
    mel = torch.from_numpy(hifigan_mel_filterbank()).to(wave.device) @ magnitude
    return torch.log(torch.clamp(mel, min=LOG_FLOOR))
