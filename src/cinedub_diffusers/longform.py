"""Long videos: the planner and the joiner of `CineDubLongFormPipeline`, pure functions over segment times and
waveforms (subtitle files are read in `transcript`):

- `place_segments`: times for the segments that have none (a speaking-rate estimate between their timed neighbours).
- `plan_windows`: windows of at most `max_window_seconds`, overlapping by `overlap_seconds`, cut in the pauses between
  segments where there are any and never inside a segment; every segment goes whole to exactly one window.
- `join_windows`: equal-power crossfades over the overlaps, loudness matched between windows, exactly the video's
  length.
"""

from __future__ import annotations

import math
import os
import re
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np

from .media import SAMPLE_RATE
from .transcript import BundledTranscript, TranscriptSegment

if TYPE_CHECKING:  # the pipelines import diffusers: the CLI plans before it loads them
    pass

DEFAULT_OVERLAP_SECONDS = 1.0
WORDS_PER_SECOND = 2.5  # ~150 words a minute, conversational English
MIN_WINDOW_SECONDS = 1.0  # a window holds at least one Synchformer segment (0.64 s) with room to spare
VOICE_SECONDS = 3.0  # the released reference prompt
MAX_GAIN_DB = 6.0  # loudness matching never moves a window by more than this

# ----------------------------------------------------------------------------------------------------------------------
# Segments
# ----------------------------------------------------------------------------------------------------------------------


def _words(text: str) -> float:
    """Spoken units of `text`: words, a CJK character counting half a word."""
    cjk = len(re.findall(r"[\u3040-\u30ff\u3400-\u9fff\uac00-\ud7af]", text))
    words = len(re.findall(r"\w+", re.sub(r"[\u3040-\u30ff\u3400-\u9fff\uac00-\ud7af]", " ", text)))
    return max(words + cjk / 2, 1.0)


def place_segments(
    segments: Sequence[TranscriptSegment], duration: float, words_per_second: float = WORDS_PER_SECOND
) -> list[TranscriptSegment]:
    """Every segment with times: timed ones kept (cut to the video; ones starting after its end dropped, with a
    warning); each run of untimed ones spread evenly between its timed neighbours (or the video's start and end),
    each lasting its words at `words_per_second`, squeezed where they do not fit. Returns them in order of start."""
    if not (isinstance(words_per_second, int | float) and words_per_second > 0):
        raise ValueError(f"`words_per_second` must be a positive number, got {words_per_second!r}")
    kept = []
    for segment in segments:
        if segment.timed and segment.start >= duration:
            warnings.warn(
                f"segment {segment.text!r} starts at {segment.start:.2f} s, after the video's end "
                f"({duration:.2f} s): dropped",
                stacklevel=2,
            )
            continue
        if (segment.start is None) != (segment.end is None):
            raise ValueError(f"segment {segment.text!r}: give both `start` and `end`, or neither")
        kept.append(replace(segment, end=min(segment.end, duration)) if segment.timed else segment)
    placed, k = [], 0
    while k < len(kept):
        if kept[k].timed:
            placed.append(kept[k])
            k += 1
            continue
        run = k
        while k < len(kept) and not kept[k].timed:
            k += 1
        low = max((s.end for s in placed), default=0.0)
        high = kept[k].start if k < len(kept) else duration
        if not high > low:
            raise ValueError(
                f"segment {kept[run].text!r} has no time and no room between its neighbours "
                f"({low:.2f} s to {high:.2f} s): give it `start` and `end`"
            )
        lengths = [_words(s.text) / words_per_second for s in kept[run:k]]
        scale = min(1.0, (high - low) / sum(lengths))
        gap = (high - low - scale * sum(lengths)) / (len(lengths) + 1)
        at = low + gap
        for segment, length in zip(kept[run:k], lengths):
            placed.append(replace(segment, start=at, end=min(at + scale * length, high)))
            at += scale * length + gap
    return sorted(placed, key=lambda s: s.start)


def speaker_key(segment: TranscriptSegment) -> str | None:
    """Who speaks: the segment's `speaker`, else its description (segments described alike share a voice)."""
    return segment.speaker or segment.description.strip() or None


def describe(segment: TranscriptSegment, descriptions: Mapping[str, str] | None = None) -> str:
    """The bundled description of a segment: its own, else `descriptions[speaker]` ("a woman with a low voice" ->
    "A woman with a low voice says:"), else "NAME says:", else none."""
    if segment.description.strip():
        return segment.description.strip()
    text = (descriptions or {}).get(segment.speaker or "", "").strip() or (segment.speaker or "").strip()
    if not text:
        return ""
    text = text[0].upper() + text[1:]
    return text if text.endswith(":") else f"{text} says:"


# ----------------------------------------------------------------------------------------------------------------------
# Planning
# ----------------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Window:
    """One model window: `start` / `end` seconds on the video's timeline, and the segments it speaks."""

    index: int
    start: float
    end: float
    segments: tuple[TranscriptSegment, ...] = ()

    @property
    def duration(self) -> float:
        return self.end - self.start

    def transcript(self, descriptions: Mapping[str, str] | None = None) -> str | None:
        """The window's segments as a semantic-bundled transcript (None without any)."""
        if not self.segments:
            return None
        return str(BundledTranscript(tuple(replace(s, description=describe(s, descriptions)) for s in self.segments)))

    def speakers(self) -> list[str]:
        """Speaker keys in order of first appearance."""
        return list(dict.fromkeys(k for k in map(speaker_key, self.segments) if k is not None))


def _allowed(forbidden: list[tuple[float, float]], low: float, high: float) -> list[tuple[float, float, float, float]]:
    """The closed intervals of [low, high] outside the open `forbidden` ones, each with the bounds of the free stretch
    it is part of (-inf / inf where that stretch is unbounded): (lo, hi, free_lo, free_hi)."""
    out, at = [], -math.inf
    for a, b in sorted(forbidden) + [(math.inf, math.inf)]:
        if a >= at:  # touching segments leave the point between them
            lo, hi = max(at, low), min(a, high)
            if lo <= hi:
                out.append((lo, hi, at, a))
        at = max(at, b)
    return out


def _best_cut(spans: list[tuple[float, float]], overlap: float, low: float, high: float) -> float | None:
    """Where to cut in [low, high]: in a pause with the whole crossfade clear of speech if there is one, else at a
    point no segment crosses; in the latest such stretch, at its middle (as near it as [low, high] allows)."""
    for margin in (overlap / 2, 0.0):
        free = _allowed([(a - margin, b + margin) for a, b in spans], low, high)
        if free:
            lo, hi, free_lo, free_hi = free[-1]
            if math.isinf(free_lo) or math.isinf(free_hi):
                return hi
            return min(max((free_lo + free_hi) / 2, lo), hi)
    return None


def plan_windows(
    duration: float,
    segments: Sequence[TranscriptSegment] = (),
    max_window_seconds: float = 10.0,
    overlap_seconds: float = DEFAULT_OVERLAP_SECONDS,
) -> list[Window]:
    """Cut `[0, duration]` into windows of at most `max_window_seconds`, neighbours overlapping by `overlap_seconds`
    around each cut. Cuts fall where the crossfade is clear of speech where possible, else between segments, never
    inside one; each window is as long as that allows. Every (timed) segment goes whole to the one window whose
    stretch between cuts holds it."""
    if not (isinstance(duration, int | float) and math.isfinite(duration) and duration > 0):
        raise ValueError(f"`duration` must be a positive number of seconds, got {duration!r}")
    if not (isinstance(max_window_seconds, int | float) and max_window_seconds >= 2 * MIN_WINDOW_SECONDS):
        raise ValueError(
            f"`max_window_seconds` must be at least {2 * MIN_WINDOW_SECONDS:g}, got {max_window_seconds!r}"
        )
    if not (isinstance(overlap_seconds, int | float) and 0 <= overlap_seconds <= max_window_seconds / 4):
        raise ValueError(
            f"`overlap_seconds` must be between 0 and a quarter of the window "
            f"({max_window_seconds / 4:g} s), got {overlap_seconds!r}"
        )
    window, overlap = float(max_window_seconds), float(overlap_seconds)
    untimed = [s for s in segments if not s.timed]
    if untimed:
        raise ValueError(f"segment {untimed[0].text!r} has no times: place it first (`place_segments`)")
    longest = window - 2 * overlap - 0.02
    for s in segments:
        if s.end - s.start > longest:
            raise ValueError(
                f"segment {s.text!r} ({s.start:.2f}-{s.end:.2f} s) lasts {s.end - s.start:.2f} s; a "
                f"window holds segments of at most {longest:.2f} s: split it, or lower "
                "`overlap_seconds`"
            )
    spans = [(s.start, s.end) for s in segments]
    cuts, start = [], 0.0
    while start + window < duration - 1e-9:
        high = min(start + window - overlap / 2, duration + overlap / 2 - MIN_WINDOW_SECONDS)
        cut = _best_cut(spans, overlap, start + window / 2, high)
        if cut is None:
            cut = _best_cut(spans, overlap, start + 1.5 * overlap + 0.01, high)
        if cut is None:
            raise ValueError(
                f"segments overlap without a break from {start:.2f} s to {start + window:.2f} s: no "
                "cut point outside a segment; shorten or split them"
            )
        cuts.append(cut)
        start = cut - overlap / 2
    bounds = [0.0, *cuts, duration]
    windows = [
        Window(
            k,
            max(0.0, bounds[k] - overlap / 2) if k else 0.0,
            bounds[k + 1] + overlap / 2 if k < len(cuts) else duration,
        )
        for k in range(len(bounds) - 1)
    ]
    owned: list[list[TranscriptSegment]] = [[] for _ in windows]
    for s in segments:
        k = sum(c <= s.start for c in cuts)
        assert windows[k].start <= s.start + 1e-9 and s.end <= windows[k].end + 1e-9, (s, windows[k])
        owned[k].append(s)
    return [replace(w, segments=tuple(o)) for w, o in zip(windows, owned)]


# ----------------------------------------------------------------------------------------------------------------------
# Joining
# ----------------------------------------------------------------------------------------------------------------------


def loudness(audio: np.ndarray, sample_rate: int = SAMPLE_RATE) -> float:
    """Integrated loudness (ITU-R BS.1770-4: K-weighted, gated; pyloudnorm) as a linear level, `10 ** (LUFS / 20)`
    (a 997 Hz sine of amplitude `a` reads about `a / sqrt(2)`); 0 for silence and for audio shorter than one 400 ms
    gating block."""
    import pyloudnorm

    audio = np.asarray(audio, np.float64).reshape(-1)
    if len(audio) < int(0.4 * sample_rate) or not np.any(audio):
        return 0.0
    lufs = pyloudnorm.Meter(sample_rate).integrated_loudness(audio)
    return float(10 ** (lufs / 20)) if np.isfinite(lufs) else 0.0


def window_gains(audios: Sequence[np.ndarray], max_gain_db: float = MAX_GAIN_DB) -> list[float]:
    """A gain per window bringing its loudness to the median of the non-silent windows' (one common level, so a quiet
    window does not drag the ones after it down), by at most `max_gain_db` up or down; 1 for silent windows."""
    levels = [loudness(audio) for audio in audios]
    heard = [level for level in levels if level > 0]
    if not heard:
        return [1.0] * len(levels)
    target, limit = float(np.median(heard)), 10 ** (max_gain_db / 20)
    return [float(np.clip(target / level, 1 / limit, limit)) if level > 0 else 1.0 for level in levels]


def window_samples(windows: Sequence[Window], total_samples: int, sample_rate: int = SAMPLE_RATE) -> list[range]:
    """The output samples each window covers: `round(start * rate)` up to `round(end * rate)`, the last window up to
    `total_samples`."""
    out = []
    for k, w in enumerate(windows):
        begin = round(w.start * sample_rate)
        end = total_samples if k == len(windows) - 1 else min(round(w.end * sample_rate), total_samples)
        out.append(range(begin, end))
    return out


def join_windows(
    audios: Sequence[np.ndarray],
    windows: Sequence[Window],
    total_samples: int,
    sample_rate: int = SAMPLE_RATE,
    gains: Sequence[float] | None = None,
) -> np.ndarray:
    """One waveform of exactly `total_samples` from each window's audio (trimmed or zero-padded to its span), scaled
    by `gains` (default: `window_gains`), with equal-power (sine / cosine) crossfades over the overlaps."""
    if len(audios) != len(windows):
        raise ValueError(f"{len(audios)} window audios for {len(windows)} windows")
    gains = window_gains(audios) if gains is None else gains
    spans = window_samples(windows, total_samples, sample_rate)
    out = np.zeros(total_samples, np.float32)
    for k, (audio, span, gain) in enumerate(zip(audios, spans, gains)):
        x = np.zeros(len(span), np.float32)
        audio = np.asarray(audio, np.float32).reshape(-1)[: len(span)]
        x[: len(audio)] = audio * gain
        if k > 0:  # fade in over the overlap with the window before
            n = max(0, min(spans[k - 1].stop - span.start, len(x)))
            x[:n] *= np.sin(np.pi / 2 * (np.arange(n) + 0.5) / n).astype(np.float32)
        if k < len(windows) - 1:  # fade out over the overlap with the window after
            n = max(0, min(span.stop - spans[k + 1].start, len(x)))
            x[len(x) - n :] *= np.cos(np.pi / 2 * (np.arange(n) + 0.5) / n).astype(np.float32)
        out[span.start : span.stop] += x
    return out


# ----------------------------------------------------------------------------------------------------------------------
# Voices
# ----------------------------------------------------------------------------------------------------------------------


def speaker_speech(
    audio: np.ndarray, window: Window, sample_rate: int = SAMPLE_RATE, seconds: float = VOICE_SECONDS
) -> dict[str, np.ndarray]:
    """Each speaker's own speech in a window's audio: their segments' samples, in order, up to `seconds`."""
    audio = np.asarray(audio, np.float32).reshape(-1)
    limit = int(seconds * sample_rate)
    voices: dict[str, list[np.ndarray]] = {}
    for segment in window.segments:
        key = speaker_key(segment)
        if key is None:
            continue
        begin = max(0, round((segment.start - window.start) * sample_rate))
        piece = audio[begin : round((segment.end - window.start) * sample_rate)]
        voices.setdefault(key, []).append(piece)
    out = {key: np.concatenate(pieces)[:limit] for key, pieces in voices.items()}
    return {key: wave for key, wave in out.items() if len(wave) and np.abs(wave).max() > 0}


def window_references(
    window: Window, given: Mapping[str, object], generated: Mapping[str, tuple[int, np.ndarray]]
) -> tuple[object | None, dict[str, str | int]]:
    """The reference voice(s) of a window's row and where each comes from ("reference", or the index of the window
    that generated it): for its first two speakers in order, their given voice, else their speech from the latest
    earlier window, stopping at the first speaker with neither (the released packing is positional). One voice is
    returned as is, two as a list, none as None."""
    entries, sources = [], {}
    for key in window.speakers()[:2]:
        if key in given:
            entries.append(given[key])
            sources[key] = "reference"
        elif key in generated:
            entries.append(generated[key][1])
            sources[key] = generated[key][0]
        else:
            break
    return (None if not entries else entries[0] if len(entries) == 1 else entries), sources


def _is_voice(value) -> bool:
    """One voice entry: a path, a waveform, or (path_or_waveform, start_s, end_s)."""
    if isinstance(value, str | os.PathLike | np.ndarray):
        return True
    return isinstance(value, tuple | list) and len(value) == 3 and isinstance(value[1], int | float)


def given_voices(reference_audio, speakers: Sequence[str]) -> dict[str, object]:
    """Reference voices by speaker: a dict as it is; one voice, or a list of voices, for the speakers in order of
    first appearance."""
    if reference_audio is None:
        return {}
    if isinstance(reference_audio, Mapping):
        unknown = [k for k in reference_audio if k not in speakers]
        if unknown:
            raise ValueError(
                f"`reference_audio` names {unknown}, who speak no segment; the speakers are {list(speakers)}"
            )
        return dict(reference_audio)
    voices = [reference_audio] if _is_voice(reference_audio) else list(reference_audio)
    if len(voices) > len(speakers):
        raise ValueError(
            f"`reference_audio` gives {len(voices)} voices for {len(speakers)} speakers "
            f"({list(speakers)}): give one per speaker, or a dict by speaker"
        )
    return dict(zip(speakers, voices))


# ----------------------------------------------------------------------------------------------------------------------
# The run
# ----------------------------------------------------------------------------------------------------------------------


@dataclass
class WindowOutput:
    """What one window made: its audio (its own span, before gain and crossfade), the gain the join gave it, the
    transcript it was given, and where each speaker's reference voice came from."""

    window: Window
    audio: np.ndarray
    gain: float = 1.0
    transcript: str | None = None
    task: str | None = None
    reference_sources: dict[str, str | int] = field(default_factory=dict)
