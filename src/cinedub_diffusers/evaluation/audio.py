"""Reading wavs at a given rate, the paper's trimming, and an energy speech-activity detector."""

from __future__ import annotations

import os

import numpy as np
import soundfile as sf

from ..media import SAMPLE_RATE
from ..utils import import_optional

__all__ = ["SAMPLE_RATE", "active_runs", "load_audio", "resample_for_metrics", "speech_activity"]
HOP_SECONDS = 0.01


def resample_for_metrics(audio: np.ndarray, source_rate: int, target_rate: int) -> np.ndarray:
    """soxr's HQ resampling, what `librosa.load(sr=...)` uses in the released evaluation (the policy: `media`)."""
    soxr = import_optional("soxr")
    return soxr.resample(np.asarray(audio, np.float32), source_rate, target_rate, quality="HQ").astype(np.float32)


def load_audio(path: str | os.PathLike, sample_rate: int = SAMPLE_RATE, seconds: float | None = None) -> np.ndarray:
    """Mono float32 at `sample_rate`. With `seconds`, the file is first cut to `int(seconds * its rate)` samples, as
    the released harness trims a generated wav to the truth's `dur` (a shorter file is left as it is). Resampling is
    soxr's HQ, what `librosa.load(sr=...)` uses there."""
    audio, rate = sf.read(str(path), dtype="float32", always_2d=True)
    audio = audio.mean(axis=1)
    if seconds is not None:
        audio = audio[: int(seconds * rate)]
    if rate != sample_rate:
        audio = resample_for_metrics(audio, rate, sample_rate)
    return np.ascontiguousarray(audio, dtype=np.float32)


def speech_activity(
    audio: np.ndarray, sample_rate: int = SAMPLE_RATE, floor_db: float = 35.0, bridge_seconds: float = 0.04
) -> np.ndarray:
    """Active 10 ms frames: energy within `floor_db` of the loudest frame (and above -70 dBFS), dilated by
    `bridge_seconds` each side so stop closures inside a word do not split it."""
    hop = int(round(HOP_SECONDS * sample_rate))
    frames = audio[: len(audio) // hop * hop].reshape(-1, hop).astype(np.float64)
    if not len(frames):
        return np.zeros(0, bool)
    energy_db = 10 * np.log10(np.mean(frames**2, axis=1) + 1e-12)
    active = (energy_db > energy_db.max() - floor_db) & (energy_db > -70)
    width = 2 * int(round(bridge_seconds / HOP_SECONDS)) + 1
    return np.convolve(active, np.ones(width), mode="same") > 0


def active_runs(active: np.ndarray) -> list[tuple[int, int]]:
    """(first, past-the-last) frame indices of each run of True frames."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], active.astype(np.int8), [0]])))
    return list(zip(edges[::2].tolist(), edges[1::2].tolist()))


def segments_from_activity(active: np.ndarray, min_gap: float = 0.1, min_length: float = 0.2) -> list[tuple]:
    """(start, end) seconds of active runs; runs closer than `min_gap` are joined, shorter than `min_length` dropped."""
    runs = [[a * HOP_SECONDS, b * HOP_SECONDS] for a, b in active_runs(active)]
    joined: list[list[float]] = []
    for run in runs:
        if joined and run[0] - joined[-1][1] < min_gap:
            joined[-1][1] = run[1]
        else:
            joined.append(run)
    return [(round(a, 3), round(b, 3)) for a, b in joined if b - a >= min_length]


def spans_activity(spans, num_frames: int) -> np.ndarray:
    """10 ms frames covered by (start, end) second spans, e.g. the true word spans."""
    mask = np.zeros(num_frames, bool)
    for start, end in spans:
        mask[max(0, int(start / HOP_SECONDS)) : int(np.ceil(end / HOP_SECONDS))] = True
    return mask
