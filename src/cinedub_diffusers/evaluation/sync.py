"""Offline synchrony PROXIES. They are not the paper's Desync (Synchformer's audio-visual offset classifier) nor
LSE-C/D (SyncNet), which need models this package does not ship; they measure timing against CineDub-Synth's exact
ground truth (or, for lip lag, any video) and say nothing the paper's numbers say.

- `speech_iou`: IoU of the 10 ms frames where the generated audio is active and where the truth audio is active,
  with the same energy detector on both (so the truth against itself scores 1); `speech_iou_words` the same against
  the true word spans (the detector's own floor on the truth is about 0.9).
- `onset_f1`: F1 of sound-event onsets detected in the generated audio against the true effect onsets, each true
  onset matched at most once within +-40 ms. In a mixture, onsets inside true speech (+-40 ms) are left out on both
  sides, where speech onsets would count as effects.
- `lip_lag_ms`: the lag that maximises the normalised cross-correlation between mouth opening (dark pixels in
  CineDub-Synth's mouth boxes; without boxes, the mean absolute frame difference) and the generated speech envelope,
  within +-500 ms at 10 ms steps; positive when the audio comes late. `lip_corr` is the correlation at that lag.
"""

from __future__ import annotations

import os

import numpy as np

from .audio import HOP_SECONDS, SAMPLE_RATE

ONSET_TOLERANCE = 0.04
MAX_LAG = 0.5
MOUTH_RGB = np.array([28, 8, 8])  # CineDub-Synth's mouth colour (synthetic/render.py)


def iou(a: np.ndarray, b: np.ndarray) -> float:
    n = max(len(a), len(b))
    a, b = np.pad(a, (0, n - len(a))), np.pad(b, (0, n - len(b)))
    union = int((a | b).sum())
    return float((a & b).sum() / union) if union else 1.0


def detect_onsets(
    audio: np.ndarray,
    sample_rate: int = SAMPLE_RATE,
    rise_db: float = 12.0,
    floor_db: float = 40.0,
    refractory: float = 0.05,
) -> np.ndarray:
    """Onset times (s): 2 ms peak-envelope frames whose level rises by `rise_db` over the quietest of the previous
    20 ms, within `floor_db` of the loudest frame; the first of each `refractory` seconds."""
    hop = max(1, int(round(0.002 * sample_rate)))
    env = np.abs(audio[: len(audio) // hop * hop]).reshape(-1, hop).max(axis=1)
    if not len(env):
        return np.zeros(0)
    level = 20 * np.log10(env + 1e-9)
    back = 10
    padded = np.concatenate([np.full(back, level[0]), level])
    before = np.lib.stride_tricks.sliding_window_view(padded[:-1], back)[: len(level)].min(axis=1)
    candidates = np.flatnonzero((level - before > rise_db) & (level > level.max() - floor_db))
    onsets: list[float] = []
    for k in candidates:
        t = k * hop / sample_rate
        if not onsets or t - onsets[-1] >= refractory:
            onsets.append(t)
    return np.array(onsets)


def merge_close(times, within: float = 0.05) -> np.ndarray:
    """Sorted times with those closer than `within` to the previous kept one dropped (simultaneous sounds)."""
    kept: list[float] = []
    for t in sorted(float(x) for x in times):
        if not kept or t - kept[-1] >= within:
            kept.append(t)
    return np.array(kept)


def match_onsets(detected, truth, tolerance: float = ONSET_TOLERANCE) -> dict:
    """Precision, recall and F1 with one-to-one matching, closest pairs first. True onsets closer than 50 ms count
    once: sounds that start together are one onset to a detector."""
    detected, truth = np.asarray(detected, float), merge_close(truth)
    if not len(truth) and not len(detected):
        return {"precision": 1.0, "recall": 1.0, "f1": 1.0}
    pairs = sorted((abs(d - t), i, j) for i, d in enumerate(detected) for j, t in enumerate(truth))
    used_d, used_t = set(), set()
    for distance, i, j in pairs:
        if distance <= tolerance and i not in used_d and j not in used_t:
            used_d.add(i)
            used_t.add(j)
    hits = len(used_d)
    precision = hits / len(detected) if len(detected) else 0.0
    recall = hits / len(truth) if len(truth) else 0.0
    f1 = 2 * precision * recall / (precision + recall) if hits else 0.0
    return {"precision": precision, "recall": recall, "f1": f1}


def outside_spans(times, spans, margin: float = ONSET_TOLERANCE) -> np.ndarray:
    times = np.asarray(times, float)
    keep = np.ones(len(times), bool)
    for start, end in spans:
        keep &= ~((times >= start - margin) & (times <= end + margin))
    return times[keep]


def mouth_opening(video: str | os.PathLike, shots: list[dict] | None = None) -> tuple[np.ndarray, float]:
    """(per-frame mouth opening, fps): the dark fraction of every visible mouth box summed over characters, or,
    without `shots` with mouth boxes, the mean absolute difference to the previous frame."""
    import av

    with av.open(str(video)) as container:
        stream = container.streams.video[0]
        fps = float(stream.average_rate)
        frames = [f.to_ndarray(format="rgb24") for f in container.decode(stream)]
    boxes = [
        (s["start"], s["end"], [v["mouth_box"] for v in s.get("visible", {}).values() if "mouth_box" in v])
        for s in shots or []
    ]
    if not any(b for _, _, b in boxes):
        gray = np.stack([f.mean(axis=2) for f in frames]).astype(np.float32)
        return np.concatenate([[0.0], np.abs(np.diff(gray, axis=0)).mean(axis=(1, 2))]), fps
    opening = np.zeros(len(frames))
    for i, frame in enumerate(frames):
        t = i / fps
        for start, end, mouths in boxes:
            if start <= t < end:
                for x0, y0, x1, y1 in mouths:
                    patch = frame[y0:y1, x0:x1].astype(int)
                    opening[i] += float((np.abs(patch - MOUTH_RGB).sum(-1) < 90).mean()) if patch.size else 0.0
    return opening, fps


def speech_envelope(audio: np.ndarray, sample_rate: int = SAMPLE_RATE) -> np.ndarray:
    """RMS per 10 ms frame."""
    hop = int(round(HOP_SECONDS * sample_rate))
    frames = audio[: len(audio) // hop * hop].reshape(-1, hop).astype(np.float64)
    return np.sqrt((frames**2).mean(axis=1))


def lip_lag(opening: np.ndarray, fps: float, envelope: np.ndarray) -> tuple[float, float]:
    """(lag in ms, correlation at that lag) of the envelope (10 ms frames) against the mouth opening (at `fps`)."""
    n = len(envelope)
    t = np.arange(n) * HOP_SECONDS
    mouth = np.interp(t, np.arange(len(opening)) / fps, opening, right=0.0)

    def z(x):
        return (x - x.mean()) / (x.std() + 1e-12)

    mouth, env = z(mouth), z(envelope)
    best = (0, -np.inf)
    max_lag = int(MAX_LAG / HOP_SECONDS)
    for lag in range(-max_lag, max_lag + 1):  # envelope[k + lag] against mouth[k]
        a, b = (mouth[: n - lag], env[lag:]) if lag >= 0 else (mouth[-lag:], env[: n + lag])
        corr = float(np.mean(a * b)) if len(a) else -np.inf
        if corr > best[1]:
            best = (lag, corr)
    return best[0] * HOP_SECONDS * 1000.0, best[1]
