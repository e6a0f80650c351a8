"""Each speaker's reference voice, taken from the video's own sound track (docs/voices_from_video.md).

A timed, speaker-labelled transcript already says who speaks when, so no diarization is needed: a speaker's voice is
taken only from inside their own cues, at least `guard_seconds` away from every other cue (another speaker's, or one
naming no speaker), and only from speech (an energy VAD) that is clean: its SNR over the track's noise floor, its
spectral flatness (speech is peaky, noise is flat) and its tonality (a beep or a hum puts its power in one tone). The
longest clean pieces are joined, in order of time, into up to `max_seconds` (the released prompt: 3 s at 16 kHz); a
speaker with less than `min_seconds` of clean speech is refused (`TooLittleSpeech`).

    >>> choices = voices_from_video("scene.mp4", Path("scene.srt"))
    >>> write_voices("out/voices", choices)  # out/voices/ANNA.wav, ..., out/voices/voices.json
    >>> pipe(video="scene.mp4", transcript=Path("scene.srt"), reference_audio={k: c.audio for k, c in choices.items()})
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ._files import staged_folder
from .evaluation.audio import HOP_SECONDS, active_runs, speech_activity
from .longform import VOICE_SECONDS, speaker_key
from .media import SAMPLE_RATE, load_audio, write_wav
from .transcript import TranscriptSegment, to_segments

GUARD_SECONDS = 0.2  # a voice is taken at least this far from any other speaker's cue
MIN_SECONDS = 1.5  # the least clean speech a speaker needs
MIN_PIECE_SECONDS = 0.15  # shorter clean runs are not used
MIN_SNR_DB = 10.0  # a clean frame is this far above the track's noise floor
MAX_FLATNESS = 0.35  # and this peaky (Wiener entropy: 1 for white noise, near 0 for a tone)
MAX_TONALITY = 0.75  # but not one tone (a beep, a hum): speech spreads its power over harmonics and formants
SMOOTH_FRAMES = 5  # flatness and tonality are judged on the running median of 5 frames (50 ms)
FADE_SECONDS = 0.01  # the raised-cosine fade at each end of a joined piece
BRIDGE_SECONDS = 0.04  # pauses in a word (stop closures) shorter than twice this do not split a piece

__all__ = ["VoiceChoice", "TooLittleSpeech", "choose_voices", "voices_from_video", "write_voices"]


class TooLittleSpeech(ValueError):
    """A speaker has less clean speech inside their cues than a reference voice needs."""

    def __init__(self, speaker: str, seconds: float, needed: float):
        self.speaker, self.seconds, self.needed = speaker, seconds, needed
        super().__init__(
            f"{speaker} has {seconds:.2f} s of clean speech inside their cues, away from other speakers' "
            f"(at least {needed:g} s needed)"
        )


@dataclass
class VoiceChoice:
    """A speaker's voice from the video: `audio` (16 kHz mono float32, the chosen pieces joined in order of time), the
    `spans` it was cut from (seconds on the video's timeline), each span's `scores` (`snr_db`, `flatness`), and the
    clean speech found inside the speaker's cues (`clean_seconds`)."""

    speaker: str
    audio: np.ndarray
    spans: list[tuple[float, float]]
    scores: list[dict[str, float]] = field(default_factory=list)
    clean_seconds: float = 0.0

    @property
    def seconds(self) -> float:
        return len(self.audio) / SAMPLE_RATE


def _frame_features(audio: np.ndarray, sample_rate: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per 10 ms frame: energy (dB), spectral flatness and tonality (the share of the power in the 3 strongest bins),
    the last two over a 25 ms Hann window centred on the frame."""
    hop = int(round(HOP_SECONDS * sample_rate))
    count = len(audio) // hop
    frames = audio[: count * hop].reshape(-1, hop).astype(np.float64)
    energy_db = 10 * np.log10(np.mean(frames**2, axis=1) + 1e-12)
    width = int(round(0.025 * sample_rate))
    padded = np.pad(audio.astype(np.float64), (width // 2, width))
    starts = np.arange(count) * hop + hop // 2
    windows = padded[starts[:, None] + np.arange(width)[None]] * np.hanning(width)
    power = np.abs(np.fft.rfft(windows, n=512, axis=1)) ** 2 + 1e-12
    flatness = np.exp(np.mean(np.log(power), axis=1)) / np.mean(power, axis=1)
    tonality = np.sort(power, axis=1)[:, -3:].sum(axis=1) / power.sum(axis=1)
    return energy_db, flatness, tonality


def _median(values: np.ndarray, width: int = SMOOTH_FRAMES) -> np.ndarray:
    """A running median over `width` frames: one odd frame inside a word does not split it."""
    padded = np.pad(values, width // 2, mode="edge")
    return np.median(np.lib.stride_tricks.sliding_window_view(padded, width), axis=1)


def _mask(spans: Iterable[tuple[float, float]], count: int, widen: float = 0.0) -> np.ndarray:
    """10 ms frames whose whole extent lies inside a span (widened by `widen` each side: touching it)."""
    mask = np.zeros(count, bool)
    for start, end in spans:
        if widen:
            lo, hi = int(np.floor((start - widen) / HOP_SECONDS)), int(np.ceil((end + widen) / HOP_SECONDS))
        else:
            lo, hi = int(np.ceil(start / HOP_SECONDS - 1e-6)), int(np.floor(end / HOP_SECONDS + 1e-6))
        mask[max(0, lo) : max(0, min(count, hi))] = True
    return mask


def _speech(audio: np.ndarray, sample_rate: int, count: int) -> np.ndarray:
    """The energy VAD (`evaluation.audio.speech_activity`), its pauses bridged but not widened at a run's ends."""
    active = speech_activity(audio, sample_rate, bridge_seconds=BRIDGE_SECONDS)[:count]
    width = 2 * int(round(BRIDGE_SECONDS / HOP_SECONDS)) + 1
    return ~(np.convolve(~active, np.ones(width), mode="same") > 0)  # closing: dilated, then eroded back


def _timed(segments) -> list[TranscriptSegment]:
    segments = to_segments(segments)
    if not segments:
        raise ValueError("the transcript has no segments")
    for segment in segments:
        if not segment.timed:
            raise ValueError(
                f"segment {segment.text!r} has no times: voices are taken from the video by the times of timed "
                "subtitles (.srt / .vtt)"
            )
    if all(speaker_key(s) is None for s in segments):
        raise ValueError("no segment names its speaker: label the cues with `NAME:` or WebVTT `<v Name>`")
    return segments


def choose_voices(
    audio: np.ndarray,
    segments,
    sample_rate: int = SAMPLE_RATE,
    speakers: Iterable[str] | None = None,
    guard_seconds: float = GUARD_SECONDS,
    max_seconds: float = VOICE_SECONDS,
    min_seconds: float = MIN_SECONDS,
) -> dict[str, VoiceChoice]:
    """Each named speaker's voice from `audio` (mono, at `sample_rate`; the video's track), by the times of
    `segments` (timed `TranscriptSegment`s, or anything `transcript.to_segments` reads). `speakers` limits which
    (default: all, in order of first appearance). Raise `TooLittleSpeech` for the first speaker with less than
    `min_seconds` of clean speech, ValueError for segments without times or speaker names."""
    segments = _timed(segments)
    audio = np.asarray(audio, np.float32).reshape(-1)
    named = list(dict.fromkeys(k for k in map(speaker_key, segments) if k is not None))
    wanted = named if speakers is None else list(speakers)
    unknown = [k for k in wanted if k not in named]
    if unknown:
        raise ValueError(f"{unknown} speak no segment; the speakers are {named}")
    energy_db, flatness, tonality = _frame_features(audio, sample_rate)
    count = len(energy_db)
    cued = _mask(((s.start, s.end) for s in segments), count, widen=guard_seconds)
    quiet = energy_db[~cued] if np.sum(~cued) >= 0.5 / HOP_SECONDS else energy_db
    noise_db = max(float(np.percentile(quiet, 20)) if len(quiet) else -100.0, -90.0)
    snr_db = energy_db - noise_db
    clean = (
        _speech(audio, sample_rate, count)
        & (snr_db >= MIN_SNR_DB)
        & (_median(flatness) <= MAX_FLATNESS)
        & (_median(tonality) <= MAX_TONALITY)
    )
    hop = int(round(HOP_SECONDS * sample_rate))
    want, shortest = int(round(max_seconds / HOP_SECONDS)), int(round(MIN_PIECE_SECONDS / HOP_SECONDS))
    choices = {}
    for key in wanted:
        own = _mask(((s.start, s.end) for s in segments if speaker_key(s) == key), count)
        others = _mask(((s.start, s.end) for s in segments if speaker_key(s) != key), count, widen=guard_seconds)
        pieces = [(a, b) for a, b in active_runs(clean & own & ~others) if b - a >= shortest]
        found = sum(b - a for a, b in pieces) * HOP_SECONDS
        if found < min_seconds - 1e-9:
            raise TooLittleSpeech(key, found, min_seconds)
        chosen, left = [], want
        # the longest first (few joins), then the cleanest
        for a, b in sorted(pieces, key=lambda p: (-min(p[1] - p[0], want), -float(np.mean(snr_db[p[0] : p[1]])))):
            if left < shortest:
                break
            if b - a > left:  # the cleanest stretch of what is left to fill
                sums = np.convolve(snr_db[a:b], np.ones(left), mode="valid")
                a = a + int(np.argmax(sums))
                b = a + left
            chosen.append((a, b))
            left -= b - a
        chosen.sort()
        fade = int(FADE_SECONDS * sample_rate)
        ramp = 0.5 - 0.5 * np.cos(np.pi * (np.arange(fade) + 0.5) / fade)
        parts = []
        for a, b in chosen:
            part = audio[a * hop : b * hop].copy()
            part[:fade] *= ramp
            part[len(part) - fade :] *= ramp[::-1]
            parts.append(part)
        choices[key] = VoiceChoice(
            key,
            np.concatenate(parts).astype(np.float32),
            [(round(a * HOP_SECONDS, 3), round(b * HOP_SECONDS, 3)) for a, b in chosen],
            [
                {
                    "snr_db": round(float(np.mean(snr_db[a:b])), 2),
                    "flatness": round(float(np.mean(flatness[a:b])), 4),
                }
                for a, b in chosen
            ],
            round(found, 3),
        )
    return choices


def voices_from_video(
    video: str | os.PathLike,
    segments,
    speakers: Iterable[str] | None = None,
    guard_seconds: float = GUARD_SECONDS,
    max_seconds: float = VOICE_SECONDS,
    min_seconds: float = MIN_SECONDS,
    argument: str = "video",
) -> dict[str, VoiceChoice]:
    """Each named speaker's voice from the audio track of `video` (decoded at 16 kHz, channels averaged) by the
    times of `segments`: `choose_voices` on the track. Raise ValueError (naming `argument`) for a file without an
    audio track, `TooLittleSpeech` for a speaker with too little clean speech."""
    segments = _timed(segments)  # before the track is decoded
    audio = load_audio(video, SAMPLE_RATE, argument)
    return choose_voices(audio, segments, SAMPLE_RATE, speakers, guard_seconds, max_seconds, min_seconds)


def voice_file_name(speaker: str) -> str:
    """`<speaker>.wav`, with characters a file name cannot hold replaced by `_`."""
    name = re.sub(r"[^\w.\- ]", "_", speaker).strip(" .") or "speaker"
    return f"{name}.wav"


def write_voices(
    folder: str | os.PathLike,
    choices: Mapping[str, VoiceChoice],
    given: Mapping[str, str | os.PathLike] | None = None,
) -> Path:
    """Write `folder/<speaker>.wav` for each choice and `folder/voices.json` (each speaker's file, source spans and
    scores; speakers whose voice was `given` instead, with its file), into a temporary folder renamed into place."""
    folder = Path(folder)
    names: dict[str, str] = {}
    for key in choices:
        name = voice_file_name(key)
        while name.lower() in {n.lower() for n in names.values()}:
            name = f"{name[:-4]}_.wav"
        names[key] = name
    summary = {
        "sample_rate": SAMPLE_RATE,
        "speakers": {
            key: {
                "file": names[key],
                "seconds": round(choice.seconds, 3),
                "clean_seconds": choice.clean_seconds,
                "spans": [{"start": a, "end": b, **s} for (a, b), s in zip(choice.spans, choice.scores)],
            }
            for key, choice in choices.items()
        },
        "given": {key: str(path) for key, path in (given or {}).items()},
    }
    with staged_folder(folder) as tmp:
        for key, choice in choices.items():
            write_wav(tmp / names[key], choice.audio)
        (tmp / "voices.json").write_text(json.dumps(summary, indent=2) + "\n")
    return folder
