"""Packing one or two reference voices into the released 3 s prompt (OFFICIAL_REFERENCE section 7).

Each file is peak-normalised as a whole (`x / (max|x| + 1e-8)`), then cut to samples
`[max(0, int(start * 16000)), int(end * 16000))` if `(start, end)` seconds are given.
One speaker: the first 48,000 samples (3 s at 16 kHz), zero-padded. Two speakers: each is capped at 32,000 samples;
if both caps reach the even split they get it each; if the caps fit in 48,000 each keeps its cap; otherwise the
shorter keeps its cap and the longer fills to 48,000. Lengths are floored to multiples of 640 (one latent frame), taken
from the start, concatenated `[speaker 1][speaker 2]` and zero-padded to 48,000. Entries past the second are ignored.

Every budget is a whole number of 640-sample blocks, computed as released: `int(seconds * 16000 / 640) * 640`. So
the even split of 1.5 s is 37 blocks, 23,680 samples (not 24,000): two speakers of 23,680 and 30,000 samples get
23,680 each, not 23,680 and 24,320.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import numpy as np

from .media import SAMPLE_RATE, load_audio

HOP = 640  # one latent frame of the VAE


def _blocks(seconds: float) -> int:
    """A budget of `seconds`, in whole 640-sample blocks at 16 kHz (the released constants' rule)."""
    return int(seconds * SAMPLE_RATE / HOP) * HOP


PROMPT_SAMPLES = _blocks(3.0)  # 48000
SPEAKER_CAP = _blocks(2.0)  # 32000
SPLIT = _blocks(1.5)  # 23680: the even split of two speakers (1.5 s is 37.5 blocks, truncated)

ReferenceEntry = str | os.PathLike | np.ndarray | tuple | list


def _load_entry(entry: ReferenceEntry) -> np.ndarray:
    """A path, a waveform, or (path_or_waveform, start_s, end_s): peak-normalised over the whole file, then cut."""
    start = end = None
    if isinstance(entry, tuple | list) and len(entry) == 3 and not isinstance(entry[0], int | float):
        entry, start, end = entry
    audio = load_audio(entry, argument="reference_audio") if isinstance(entry, str | os.PathLike) else np.asarray(entry)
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
