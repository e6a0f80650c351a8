"""Packing one or two reference voices into the released 3 s prompt (the released inference loader's rules).

Each file is peak-normalised as a whole (`x / (max|x| + 1e-8)`), then cut to samples
`[max(0, int(start * 16000)), int(end * 16000))` if `(start, end)` seconds are given.
One speaker: the first 48,000 samples (3 s at 16 kHz), zero-padded. Two speakers: each is capped at 32,000 samples;
if both caps reach the even split they get it each; if the caps fit in 48,000 each keeps its cap; otherwise the
shorter keeps its cap and the longer fills to 48,000. Lengths are floored to multiples of 640 (one latent frame), taken
from the start, concatenated `[speaker 1][speaker 2]` and zero-padded to 48,000. Entries past the second are ignored.

Every budget is a whole number of 640-sample blocks, computed as released: `int(seconds * 16000 / 640) * 640`. So
the even split of 1.5 s is 37 blocks, 23,680 samples (not 24,000): two speakers of 23,680 and 30,000 samples get
23,680 each, not 23,680 and 24,320.

Files are read as the released loader reads them: float32 channels at the file's own rate (soundfile, the released
fallback reader; formats it cannot read through PyAV), resampled to 16 kHz with the released resampler (torchaudio's
`functional.resample` defaults, reimplemented here: lengths `ceil(16000 * n / rate)` as torchaudio rounds it, and its
filter), then averaged over channels. Waveform entries are taken as 16 kHz mono already.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from .media import SAMPLE_RATE

HOP = 640  # one latent frame of the VAE


def _blocks(seconds: float) -> int:
    """A budget of `seconds`, in whole 640-sample blocks at 16 kHz (the released constants' rule)."""
    return int(seconds * SAMPLE_RATE / HOP) * HOP


PROMPT_SAMPLES = _blocks(3.0)  # 48000
SPEAKER_CAP = _blocks(2.0)  # 32000
SPLIT = _blocks(1.5)  # 23680: the even split of two speakers (1.5 s is 37.5 blocks, truncated)

ReferenceEntry = str | os.PathLike | np.ndarray | tuple | list

ZERO_CROSSINGS, ROLLOFF = 6, 0.99  # the released resampler's filter: Hann-windowed sinc, 6 zero crossings a side


def resampled_length(length: int, source_rate: int, target_rate: int = SAMPLE_RATE) -> int:
    """Samples the released resampler returns: `ceil(new * n / orig)` on the gcd-reduced rates, the quotient rounded
    to float32 first (as torchaudio's `torch.as_tensor` does), so a long 44.1 kHz file can come out one sample short
    of the exact ceiling."""
    common = math.gcd(source_rate, target_rate)
    return int(math.ceil(np.float32(target_rate // common * length / (source_rate // common))))


def resample_as_released(waves: torch.Tensor, source_rate: int, target_rate: int = SAMPLE_RATE) -> torch.Tensor:
    """`[C, T]` float -> `[C, resampled_length(T)]` by band-limited windowed-sinc interpolation with the defaults of
    the released loader's `torchaudio.functional.resample`: rates reduced by their gcd, cut-off at 0.99 of the lower
    Nyquist, a Hann window over 6 zero crossings, the polyphase filter built in the waveform's dtype and applied as one
    strided convolution. The operations run in the same order, so the result is torchaudio's to the bit."""
    if source_rate == target_rate:
        return waves
    common = math.gcd(source_rate, target_rate)
    down, up = source_rate // common, target_rate // common
    cutoff = min(down, up) * ROLLOFF
    reach = math.ceil(ZERO_CROSSINGS * down / cutoff)  # input samples each side of an output sample
    offsets = torch.arange(-reach, reach + down, dtype=waves.dtype, device=waves.device)[None, None] / down
    phases = torch.arange(0, -up, -1, dtype=waves.dtype, device=waves.device)[:, None, None] / up
    t = ((phases + offsets) * cutoff).clamp(-ZERO_CROSSINGS, ZERO_CROSSINGS)  # zero crossings from the output sample
    window = torch.cos(t * math.pi / ZERO_CROSSINGS / 2) ** 2
    t = t * math.pi
    taps = torch.where(t == 0, torch.tensor(1.0).to(t), t.sin() / t) * (window * (cutoff / down))  # [up, 1, K]
    flat = waves.reshape(-1, waves.shape[-1])
    out = F.conv1d(F.pad(flat, (reach, reach + down))[:, None], taps, stride=down)  # [C, up, blocks]
    out = out.transpose(1, 2).reshape(flat.shape[0], -1)
    return out[:, : resampled_length(waves.shape[-1], source_rate, target_rate)].reshape(*waves.shape[:-1], -1)


def _file_channels(path: Path) -> tuple[torch.Tensor, int]:
    """Float32 `[C, T]` at the file's own rate: soundfile (the released fallback reader), else PyAV."""
    import soundfile as sf

    try:
        data, rate = sf.read(str(path), dtype="float32", always_2d=True)
        return torch.from_numpy(np.ascontiguousarray(data.T)), int(rate)
    except sf.SoundFileError:
        pass
    import av

    try:
        with av.open(str(path)) as container:
            if not container.streams.audio:
                raise ValueError(f"reference_audio: {path} has no audio track")
            stream = container.streams.audio[0]
            rate = stream.rate
            planar = av.AudioResampler(format="fltp", layout=stream.layout.name, rate=rate)  # a format change only
            chunks = [f.to_ndarray() for frame in container.decode(stream) for f in planar.resample(frame)]
            chunks += [f.to_ndarray() for f in planar.resample(None)]
    except (av.error.FFmpegError, UnicodeDecodeError):
        raise ValueError(f"reference_audio: {path} is not a media file PyAV can read") from None
    if not chunks:
        raise ValueError(f"reference_audio: {path} holds no audio samples")
    return torch.from_numpy(np.concatenate(chunks, axis=1).astype(np.float32)), int(rate)


def load_reference(path: str | os.PathLike) -> np.ndarray:
    """A reference file as the released loader has it before normalising: 16 kHz float32 mono, resampled per channel
    then averaged."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"reference_audio: no such file: {path}")
    waves, rate = _file_channels(path)
    waves = resample_as_released(waves, rate)
    if waves.shape[0] > 1:
        waves = waves.mean(dim=0, keepdim=True)
    return waves[0].numpy()


def _load_entry(entry: ReferenceEntry) -> np.ndarray:
    """A path, a waveform, or (path_or_waveform, start_s, end_s): peak-normalised over the whole file, then cut."""
    start = end = None
    if isinstance(entry, tuple | list) and len(entry) == 3 and not isinstance(entry[0], int | float):
        entry, start, end = entry
    audio = load_reference(entry) if isinstance(entry, str | os.PathLike) else np.asarray(entry)
    audio = np.asarray(audio, dtype=np.float32).reshape(-1)
    audio = audio / (np.abs(audio).max() + 1e-8)
    if start is not None:
        audio = audio[max(0, int(float(start) * SAMPLE_RATE)) : int(float(end) * SAMPLE_RATE)]
    return audio


def _floor(n: int) -> int:
    return n // HOP * HOP


def pack_single(entry: ReferenceEntry) -> np.ndarray:
    """The released single-speaker prompt `[48000]` (no flooring to 640)."""
    audio = _load_entry(entry)[:PROMPT_SAMPLES]
    return np.pad(audio, (0, PROMPT_SAMPLES - len(audio)))


def pack_multi(entries: ReferenceEntry | Sequence[ReferenceEntry]) -> np.ndarray:
    """The released multi-speaker prompt `[48000]` from one or two speakers."""
    if isinstance(entries, str | os.PathLike | np.ndarray) or (
        isinstance(entries, tuple | list) and len(entries) == 3 and isinstance(entries[1], int | float)
    ):
        entries = [entries]
    voices = [_load_entry(e) for e in list(entries)[:2]]
    if not voices:
        raise ValueError("reference_audio: give one or two reference voices")
    if len(voices) == 1:
        lengths = [min(len(voices[0]), PROMPT_SAMPLES)]
    else:
        caps = [min(len(v), SPEAKER_CAP) for v in voices]
        if min(caps) >= SPLIT:
            lengths = [SPLIT, SPLIT]
        elif sum(caps) <= PROMPT_SAMPLES:
            lengths = caps
        else:
            short = int(np.argmin(caps))
            lengths = [0, 0]
            lengths[short] = caps[short]
            lengths[1 - short] = min(caps[1 - short], PROMPT_SAMPLES - caps[short])
    packed = np.concatenate([v[: _floor(n)] for v, n in zip(voices, lengths)])
    return np.pad(packed, (0, PROMPT_SAMPLES - len(packed))).astype(np.float32)
