"""Long videos: any length, dubbed window by window around the unchanged one-window pipeline call.

A planner (pure functions over segment times: where to cut, which segments go where) and a joiner (crossfades,
loudness, exact length):

- `read_subtitles` / `parse_srt` / `parse_vtt`: timed segments from subtitle files (speakers from WebVTT voice tags
  `<v Anna>` or a `NAME:` prefix).
- `place_segments`: times for the segments that have none (a speaking-rate estimate between their timed neighbours).
- `plan_windows`: windows of at most `max_window_seconds`, overlapping by `overlap_seconds`, cut in the pauses between
  segments where there are any and never inside a segment; every segment goes whole to exactly one window.
- `join_windows`: equal-power crossfades over the overlaps, loudness matched between windows, exactly the video's
  length.
- `run_long_form`: the run (`CineDubPipeline.__call__` routes long clips here): each window gets its segments as a
  semantic-bundled transcript, its own visual features (decoded window by window in one pass), its own duration, and
  each speaker's voice (their reference, else 3 s of their own speech generated in an earlier window).
"""

from __future__ import annotations

import html
import math
import os
import re
import warnings
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .media import SAMPLE_RATE, probed_duration, read_frame_windows, video_frame_rate
from .transcript import BundledTranscript, TranscriptSegment, is_no_sound_prompt, is_no_transcript

if TYPE_CHECKING:  # the pipelines import diffusers: the CLI plans before it loads them
    from .pipelines.pipeline_output import CineDubPipelineOutput

DEFAULT_OVERLAP_SECONDS = 1.0
WORDS_PER_SECOND = 2.5  # ~150 words a minute, conversational English
MIN_WINDOW_SECONDS = 1.0  # a window holds at least one Synchformer segment (0.64 s) with room to spare
VOICE_SECONDS = 3.0  # the released reference prompt
MAX_GAIN_DB = 6.0  # loudness matching never moves a window by more than this

# ----------------------------------------------------------------------------------------------------------------------
# Subtitles
# ----------------------------------------------------------------------------------------------------------------------

_TIME = r"(?:(\d+):)?(\d{1,2}):(\d{2})[,.](\d{1,3})"
_TIMING = re.compile(rf"^\s*{_TIME}\s*-->\s*{_TIME}(?:\s+.*)?$")
_NAME_PREFIX = re.compile(r"^\s*-?\s*([A-Za-z][\w.'\-]*(?: [A-Za-z][\w.'\-]*){0,2})\s*:\s+(\S.*)$")
_VOICE = re.compile(r"<v(?:\.[\w.\-]+)?\s+([^>]+)>(.*?)(?:</v>|(?=<v[\s.])|$)", re.S)
_TAG = re.compile(r"<[^>]*>")


def _seconds(groups: Sequence[str | None]) -> float:
    hours, minutes, seconds, fraction = groups
    return int(hours or 0) * 3600 + int(minutes) * 60 + int(seconds) + int(fraction.ljust(3, "0")) / 1000


def _timing(line: str, number: int, source: str, example: str) -> tuple[float, float]:
    match = _TIMING.match(line)
    if match is None:
        raise ValueError(f"{source}: line {number}: expected a timing line like {example!r}, got {line.strip()!r}")
    start, end = _seconds(match.groups()[:4]), _seconds(match.groups()[4:])
    if not end > start:
        raise ValueError(f"{source}: line {number}: the cue ends ({end:.3f} s) before it starts ({start:.3f} s)")
    return start, end


def _plain(text: str) -> str:
    return " ".join(html.unescape(_TAG.sub("", text)).split())


def _cue_segments(parts: list[tuple[str | None, str]], start: float, end: float) -> list[TranscriptSegment]:
    """Segments of one cue: one per speaker turn, the cue's time shared out by the length of each turn's text."""
    parts = [(speaker, text) for speaker, text in parts if text]
    total = sum(len(text) for _, text in parts)
    segments, at = [], start
    for k, (speaker, text) in enumerate(parts):
        until = end if k == len(parts) - 1 else at + (end - start) * len(text) / total
        segments.append(TranscriptSegment("", text, start=at, end=until, speaker=speaker))
        at = until
    return segments


def _turns(lines: list[str]) -> list[tuple[str | None, str]]:
    """(speaker, text) turns of a cue's lines: a `NAME:` prefix or a dialogue dash starts a turn."""
    turns: list[tuple[str | None, str]] = []
    for line in lines:
        text = _plain(line)
        named = _NAME_PREFIX.match(text)
        if named:
            turns.append((named.group(1), named.group(2)))
        elif text.startswith("-") or not turns:
            turns.append((None, text.lstrip("- ").strip()))
        else:
            turns[-1] = (turns[-1][0], f"{turns[-1][1]} {text}")
    return turns


def _blocks(text: str) -> list[list[tuple[int, str]]]:
    """Blank-line separated blocks of (line number, line)."""
    blocks, block = [], []
    for number, line in enumerate(text.splitlines(), 1):
        if line.strip():
            block.append((number, line.rstrip("\r")))
        elif block:
            blocks.append(block)
            block = []
    return blocks + ([block] if block else [])


def parse_srt(text: str, source: str = "transcript") -> list[TranscriptSegment]:
    """Segments of a SubRip file, in order of their start; raise ValueError naming the line of a malformed cue."""
    segments = []
    for block in _blocks(text.lstrip("\ufeff")):
        (number, first), rest = block[0], block[1:]
        if _TIMING.match(first) is None:
            if not first.strip().isdigit():
                raise ValueError(f"{source}: line {number}: expected a cue number, got {first.strip()!r}")
            if not rest:
                raise ValueError(f"{source}: line {number}: cue {first.strip()} has no timing line")
            (number, first), rest = rest[0], rest[1:]
        start, end = _timing(first, number, source, "00:00:01,000 --> 00:00:04,000")
        if not rest:
            raise ValueError(f"{source}: line {number}: the cue has no text")
        segments += _cue_segments(_turns([line for _, line in rest]), start, end)
    if not segments:
        raise ValueError(f"{source}: no subtitle cues")
    return sorted(segments, key=lambda s: s.start)


def parse_vtt(text: str, source: str = "transcript") -> list[TranscriptSegment]:
    """Segments of a WebVTT file (speakers from `<v Name>` voice spans, else a `NAME:` prefix), in order of their
    start; NOTE, STYLE and REGION blocks are skipped. Raise ValueError naming the line of a malformed part."""
    blocks = _blocks(text.lstrip("\ufeff"))
    if not blocks or not re.match(r"^WEBVTT(?:[ \t].*)?$", blocks[0][0][1]):
        raise ValueError(f"{source}: line 1: a WebVTT file starts with 'WEBVTT'")
    segments = []
    for block in blocks[1:]:
        (number, first), rest = block[0], block[1:]
        if re.match(r"^(NOTE|STYLE|REGION)\b", first):
            continue
        if _TIMING.match(first) is None:  # a cue identifier first
            if not rest or "-->" not in rest[0][1]:
                raise ValueError(f"{source}: line {number}: expected a cue timing like '00:01.000 --> 00:04.000' "
                                 f"(or a cue identifier, then its timing), got {first.strip()!r}")  # fmt: skip
            (number, first), rest = rest[0], rest[1:]
        start, end = _timing(first, number, source, "00:01.000 --> 00:04.000")
        payload = "\n".join(line for _, line in rest)
        if not payload.strip():
            raise ValueError(f"{source}: line {number}: the cue has no text")
        voices = [(name.strip(), _plain(body)) for name, body in _VOICE.findall(payload)]
        segments += _cue_segments(voices if voices else _turns(payload.split("\n")), start, end)
    if not segments:
        raise ValueError(f"{source}: no subtitle cues")
    return sorted(segments, key=lambda s: s.start)


def read_subtitles(path: str | os.PathLike, argument: str = "--transcript-file") -> list[TranscriptSegment]:
    """Timed segments of a `.srt` or `.vtt` file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{argument}: no such file: {path}")
    parsers = {".srt": parse_srt, ".vtt": parse_vtt}
    parser = parsers.get(path.suffix.lower())
    if parser is None:
        raise ValueError(f"{argument}: {path}: give a SubRip (.srt) or WebVTT (.vtt) file")
    try:
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError:
        raise ValueError(f"{argument}: {path} is not UTF-8 text; save it as UTF-8") from None
    return parser(text, f"{argument}: {path}")


# ----------------------------------------------------------------------------------------------------------------------
# Segments
# ----------------------------------------------------------------------------------------------------------------------


def _words(text: str) -> float:
    """Spoken units of `text`: words, a CJK character counting half a word."""
    cjk = len(re.findall(r"[\u3040-\u30ff\u3400-\u9fff\uac00-\ud7af]", text))
    words = len(re.findall(r"\w+", re.sub(r"[\u3040-\u30ff\u3400-\u9fff\uac00-\ud7af]", " ", text)))
    return max(words + cjk / 2, 1.0)


def to_segments(transcript) -> list[TranscriptSegment]:
    """The segments of a transcript value: a semantic-bundled string, a `BundledTranscript`, a `.srt` / `.vtt` path
    (`os.PathLike`), or a list of `TranscriptSegment`s, (description, text) pairs or dicts."""
    if transcript is None or (isinstance(transcript, str) and is_no_transcript(transcript)):
        return []
    if isinstance(transcript, os.PathLike):
        return read_subtitles(transcript, "transcript")
    return list(BundledTranscript.from_value(transcript).segments)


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
            warnings.warn(f"segment {segment.text!r} starts at {segment.start:.2f} s, after the video's end "
                          f"({duration:.2f} s): dropped", stacklevel=2)  # fmt: skip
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
            raise ValueError(f"segment {kept[run].text!r} has no time and no room between its neighbours "
                             f"({low:.2f} s to {high:.2f} s): give it `start` and `end`")  # fmt: skip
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
        raise ValueError(f"`overlap_seconds` must be between 0 and a quarter of the window "
                         f"({max_window_seconds / 4:g} s), got {overlap_seconds!r}")  # fmt: skip
    window, overlap = float(max_window_seconds), float(overlap_seconds)
    untimed = [s for s in segments if not s.timed]
    if untimed:
        raise ValueError(f"segment {untimed[0].text!r} has no times: place it first (`place_segments`)")
    longest = window - 2 * overlap - 0.02
    for s in segments:
        if s.end - s.start > longest:
            raise ValueError(f"segment {s.text!r} ({s.start:.2f}-{s.end:.2f} s) lasts {s.end - s.start:.2f} s; a "
                             f"window holds segments of at most {longest:.2f} s: split it, or lower "
                             "`overlap_seconds`")  # fmt: skip
    spans = [(s.start, s.end) for s in segments]
    cuts, start = [], 0.0
    while start + window < duration - 1e-9:
        high = min(start + window - overlap / 2, duration + overlap / 2 - MIN_WINDOW_SECONDS)
        cut = _best_cut(spans, overlap, start + window / 2, high)
        if cut is None:
            cut = _best_cut(spans, overlap, start + 1.5 * overlap + 0.01, high)
        if cut is None:
            raise ValueError(f"segments overlap without a break from {start:.2f} s to {start + window:.2f} s: no "
                             "cut point outside a segment; shorten or split them")  # fmt: skip
        cuts.append(cut)
        start = cut - overlap / 2
    bounds = [0.0, *cuts, duration]
    windows = [
        Window(k, max(0.0, bounds[k] - overlap / 2) if k else 0.0, bounds[k + 1] + overlap / 2 if k < len(cuts) else
               duration)
        for k in range(len(bounds) - 1)
    ]  # fmt: skip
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
    """Gated RMS level (linear): 400 ms blocks every 100 ms, blocks under -70 dBFS dropped, then blocks 10 dB under
    the mean of the rest (ITU-R BS.1770's gating, without its K-weighting, on mono). 0 for silence."""
    audio = np.asarray(audio, np.float64).reshape(-1)
    size, hop = int(0.4 * sample_rate), int(0.1 * sample_rate)
    if len(audio) <= size:
        powers = np.array([np.mean(audio**2)]) if len(audio) else np.zeros(0)
    else:
        squares = np.concatenate([[0.0], np.cumsum(audio**2)])
        starts = np.arange(0, len(audio) - size + 1, hop)
        powers = (squares[starts + size] - squares[starts]) / size
    powers = powers[powers > 1e-7]
    if not len(powers):
        return 0.0
    powers = powers[powers > powers.mean() * 0.1]
    return float(np.sqrt(powers.mean()))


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
        raise ValueError(f"`reference_audio` gives {len(voices)} voices for {len(speakers)} speakers "
                         f"({list(speakers)}): give one per speaker, or a dict by speaker")  # fmt: skip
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


LONG_FORM_OPTIONS = ("max_window_seconds", "overlap_seconds", "window_batch", "speaker_descriptions",
                     "return_windows", "words_per_second")  # fmt: skip


def needs_long_form(pipe, video, transcript, duration, clip_embeds, sync_embeds, options: Mapping) -> bool:
    """Whether a call goes to `run_long_form`: a long-form option is set, or a single video file (not features)
    comes with timed segments or lasts longer than the model's window plus one frame."""
    defaults = {"window_batch": 1, "return_windows": False}
    if any(options.get(k) not in (None, defaults.get(k)) for k in LONG_FORM_OPTIONS):
        return True
    if not isinstance(video, str | os.PathLike) or clip_embeds is not None or sync_embeds is not None:
        return False
    if isinstance(transcript, os.PathLike):
        return True
    if not isinstance(transcript, str | type(None)):
        items = transcript.segments if isinstance(transcript, BundledTranscript) else transcript
        if isinstance(items, Iterable) and any(
            (isinstance(s, TranscriptSegment) and s.timed) or (isinstance(s, dict) and "start" in s) for s in items
        ):
            return True
    if duration is not None and not isinstance(duration, int | float):
        return False
    seconds = probed_duration(video) if duration is None else float(duration)
    return seconds > pipe.window_seconds + 1 / video_frame_rate(video) + 1e-6


_UNSUPPORTED = {
    "latents": None, "sync_embeds": None, "clip_embeds": None, "transcript_embeds": None,
    "transcript_attention_mask": None, "audio_prompt_embeds": None, "audio_prompt_attention_mask": None,
    "feature_cache": None, "num_waveforms_per_prompt": 1, "seconds_start": None,
}  # fmt: skip


def _frame_transforms(pipe, crop: str) -> dict:
    from .video_processor import resize_for_clip, resize_for_synchformer

    clip_size, sync_size = pipe.image_encoder.config.image_size, pipe.video_encoder.config.image_size
    return {25: lambda f: resize_for_synchformer(f, sync_size, crop), 8: lambda f: resize_for_clip(f, clip_size)}


def run_long_form(
    pipe,
    video,
    transcript=None,
    audio_prompt=None,
    reference_audio=None,
    task: str | None = None,
    duration: float | None = None,
    max_window_seconds: float | None = None,
    overlap_seconds: float | None = None,
    window_batch: int = 1,
    speaker_descriptions: Mapping[str, str] | None = None,
    return_windows: bool = False,
    words_per_second: float | None = None,
    generator=None,
    output_type: str = "np",
    return_dict: bool = True,
    crop: str | None = None,
    feature_batch_size: int | None = None,
    **call_kwargs,
) -> CineDubPipelineOutput | tuple:
    """Dub one video of any length: plan windows on the segments' times, run each batch of `window_batch` windows
    through the one-window pipeline call, join. See `CineDubPipeline.__call__` for the shared arguments.

    `reference_audio`: a dict of voices by speaker, or one voice / a list of voices for the speakers in order of first
    appearance. A speaker without one takes 3 s of their own speech from the latest earlier batch of windows.
    """
    import torch

    from .pipelines.pipeline_output import CineDubPipelineOutput
    from .requests import resolve_task
    from .video_processor import clip_pixel_values, synchformer_pixel_values

    for name, default in _UNSUPPORTED.items():
        if call_kwargs.pop(name, default) is not default:
            raise ValueError(f"`{name}` is not supported for long videos (more than one window): leave it out")
    if not isinstance(video, str | os.PathLike):
        raise ValueError("long videos are dubbed one at a time: give `video` as one path")
    if output_type not in ("np", "pt"):
        raise ValueError(f"`output_type` must be 'np' or 'pt' for a long video, got {output_type!r}")
    crop = pipe.default_crop(crop)
    if isinstance(generator, list):
        raise ValueError("`generator`: give one generator for a long video (its windows draw from it in turn)")
    if isinstance(window_batch, bool) or not isinstance(window_batch, int) or window_batch < 1:
        raise ValueError(f"`window_batch` must be a positive integer, got {window_batch!r}")
    if pipe.image_encoder is None or pipe.video_encoder is None:
        raise ValueError("a long video needs the pipeline's image_encoder and video_encoder (its frames are encoded "
                         "window by window)")  # fmt: skip
    max_window = pipe.window_seconds if max_window_seconds is None else max_window_seconds
    if max_window > pipe.window_seconds + 1e-9:
        raise ValueError(f"`max_window_seconds` ({max_window}) exceeds the model's window ({pipe.window_seconds:g} s)")
    overlap = DEFAULT_OVERLAP_SECONDS if overlap_seconds is None else overlap_seconds
    total = probed_duration(video) if duration is None else float(duration)
    rate = WORDS_PER_SECOND if words_per_second is None else words_per_second
    segments = place_segments(to_segments(transcript), total, rate)
    has_prompt = not is_no_sound_prompt(audio_prompt)
    try:
        task = resolve_task(bool(segments), has_prompt, task, "`transcript`", "`audio_prompt`")
    except ValueError as error:
        raise ValueError(str(error)) from None
    windows = plan_windows(total, segments if task != "v2a" else [], max_window, overlap)
    speakers = list(dict.fromkeys(k for k in map(speaker_key, segments) if k is not None))
    given = given_voices(reference_audio, speakers)
    descriptions = dict(speaker_descriptions or {})
    unknown = [k for k in descriptions if k not in speakers]
    if unknown:
        raise ValueError(f"`speaker_descriptions` names {unknown}, who speak no segment; the speakers are {speakers}")

    device = pipe._execution_device
    frames = read_frame_windows(video, (25, 8), [(w.start, w.end) for w in windows],
                                transforms=_frame_transforms(pipe, crop))  # fmt: skip
    sync_size, clip_size = pipe.video_encoder.config.image_size, pipe.image_encoder.config.image_size
    generated: dict[str, tuple[int, np.ndarray]] = {}
    results: list[WindowOutput] = []
    try:
        with pipe._progress(len(windows), "Windows") as bar:
            for first in range(0, len(windows), window_batch):
                chunk = windows[first : first + window_batch]
                rows, clips, syncs, references = [], [], [], []
                for window in chunk:
                    picture = next(frames)
                    text = window.transcript(descriptions) if task != "v2a" else None
                    row_task = task if text is not None or task == "v2a" else "v2a" if has_prompt else None
                    voice, sources = window_references(window, given, generated) if text else (None, {})
                    results.append(WindowOutput(window, np.zeros(0, np.float32), transcript=text, task=row_task,
                                                reference_sources=sources))  # fmt: skip
                    if row_task is None:  # speech only, and no one speaks here: silence
                        continue
                    rows.append(results[-1])
                    sync_pixels = synchformer_pixel_values(picture[25], sync_size, crop)
                    syncs.append(pipe._encode_synchformer(sync_pixels, device, feature_batch_size))
                    clips.append(
                        pipe._encode_clip(clip_pixel_values(picture[8], clip_size), device, feature_batch_size)
                    )
                    references.append(voice)
                    del picture
                if rows:
                    out = pipe(
                        clip_embeds=clips, sync_embeds=syncs, duration=[r.window.duration for r in rows],
                        seconds_start=[r.window.start for r in rows],
                        transcript=[r.transcript for r in rows], task=[r.task for r in rows],
                        audio_prompt=[audio_prompt if has_prompt else None for _ in rows],
                        reference_audio=None if all(v is None for v in references) else references if len(rows) > 1
                        else references[0],
                        generator=generator, output_type="np", **call_kwargs,
                    )  # fmt: skip
                    for row, audio, length in zip(rows, out.audios, out.audio_lengths):
                        row.audio = audio[0, :length].astype(np.float32)
                for result in results[first:]:
                    if result.task is None:
                        result.audio = np.zeros(round(result.window.duration * pipe.sample_rate), np.float32)
                    for key, wave in speaker_speech(result.audio, result.window, pipe.sample_rate).items():
                        generated[key] = (result.window.index, wave)
                bar.update(len(chunk))
    finally:
        frames.close()  # the video file, at once
    total_samples = int(total * pipe.sample_rate)
    gains = window_gains([r.audio for r in results])
    for result, gain in zip(results, gains):
        result.gain = gain
    audio = join_windows([r.audio for r in results], windows, total_samples, pipe.sample_rate, gains)
    pipe.maybe_free_model_hooks()
    audios = audio[None, None]
    if output_type == "pt":
        audios = torch.from_numpy(audios)
    if not return_dict:
        return (audios,)
    return CineDubPipelineOutput(audios=audios, sample_rate=pipe.sample_rate, audio_lengths=[total_samples],
                                 windows=results if return_windows else None)  # fmt: skip
