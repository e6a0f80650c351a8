"""The semantic-bundled transcript: `description <S>utterance<E>` repeated, in chronological order.

    >>> t = BundledTranscript.parse("A woman says angrily: <S>You're late!<E> A man replies: <S>Traffic.<E>")
    >>> [s.text for s in t.segments]
    ["You're late!", 'Traffic.']
    >>> str(t)
    "A woman says angrily: <S>You're late!<E> A man replies: <S>Traffic.<E>"

Narration outside the utterances (before, between, and after the last one) is part of the released format:

    >>> t = BundledTranscript.parse("A woman exclaims: <S>So good!<E> Over audience applause.")
    >>> t.trailing
    'Over audience applause.'

`str()` of a parsed transcript is the text exactly as written (what the encoder reads, as released); a transcript
built from segments is formatted `description <S>text<E> ...`.

The released sentinels mean "absent": `none_speech` (no transcript) and `clean speech` (no sound prompt), compared
after `strip().lower()` as the released code does.
"""

from __future__ import annotations

import html
import math
import os
import re
import warnings
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

START, END = "<S>", "<E>"
NO_TRANSCRIPT = "none_speech"
NO_SOUND_PROMPT = "clean speech"
_DELIMITER = re.compile(r"<S>|<E>")
_SEGMENT_KEYS = {"description", "text", "start", "end", "speaker"}


def is_no_transcript(value: str | None) -> bool:
    """True for `None`, an empty string or the released `none_speech` sentinel."""
    return value is None or value.strip().lower() in ("", NO_TRANSCRIPT)


def is_no_sound_prompt(value: str | None) -> bool:
    """True for `None`, an empty string or the released `clean speech` sentinel."""
    return value is None or value.strip().lower() in ("", NO_SOUND_PROMPT)


@dataclass(frozen=True)
class TranscriptSegment:
    """One utterance: who speaks and how (`description`), and what is said (`text`).

    For long videos (`cinedub_diffusers.longform`) a segment may also say when it is spoken (`start` / `end`, seconds
    on the video's timeline) and by whom (`speaker`, a name that keys reference voices and descriptions). The encoder
    never reads them: `str()` is the same with or without.
    """

    description: str
    text: str
    start: float | None = None
    end: float | None = None
    speaker: str | None = None

    def __post_init__(self):
        if not self.text.strip():
            raise ValueError(f"empty utterance after {self.description!r}: every <S>...<E> needs text")
        for part, name in ((self.description, "description"), (self.text, "text")):
            if START in part or END in part:
                raise ValueError(f"the {name} {part!r} contains a <S> or <E> delimiter")
        for name in ("start", "end"):
            value = getattr(self, name)
            if value is not None and not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                raise ValueError(f"segment {self.text!r}: `{name}` must be seconds >= 0, got {value!r}")
        if self.start is not None and self.end is not None and not self.end > self.start:
            raise ValueError(f"segment {self.text!r}: `end` ({self.end}) must be after `start` ({self.start})")

    @property
    def timed(self) -> bool:
        """Whether the segment says when it is spoken (both `start` and `end`)."""
        return self.start is not None and self.end is not None

    def __str__(self) -> str:
        prefix = f"{self.description.strip()} " if self.description.strip() else ""
        return f"{prefix}{START}{self.text.strip()}{END}"


@dataclass(frozen=True)
class BundledTranscript:
    """A speaker-annotated transcript: segments in chronological order, then any narration after the last one.

    `raw` is the text it was parsed from (None when built from segments): `str()` returns it unchanged.
    """

    segments: tuple[TranscriptSegment, ...]
    trailing: str = ""
    raw: str | None = field(default=None, compare=False, repr=False)

    def __post_init__(self):
        if START in self.trailing or END in self.trailing:
            raise ValueError(f"the trailing narration {self.trailing!r} contains a <S> or <E> delimiter")

    @classmethod
    def parse(cls, text: str) -> BundledTranscript:
        """Parse `description <S>utterance<E> ...`; raise ValueError quoting the malformed part."""
        if not isinstance(text, str):
            raise TypeError(f"a transcript must be a string, got {type(text).__name__}")
        segments, position, description_start = [], 0, 0
        open_at = None
        for match in _DELIMITER.finditer(text):
            if match.group() == START:
                if open_at is not None:
                    raise ValueError(f"nested <S>: {_quote(text, open_at, match.end())}")
                open_at = match.start()
                description = text[description_start : match.start()]
            else:
                if open_at is None:
                    raise ValueError(f"<E> without a matching <S>: {_quote(text, position, match.end())}")
                utterance = text[open_at + len(START) : match.start()]
                if not utterance.strip():
                    raise ValueError(f"empty utterance: {_quote(text, open_at, match.end())}")
                segments.append(TranscriptSegment(description.strip(), utterance.strip()))
                open_at, description_start = None, match.end()
            position = match.end()
        if open_at is not None:
            raise ValueError(f"<S> without a closing <E>: {_quote(text, open_at, len(text))}")
        trailing = text[description_start:].strip()
        if not segments:
            raise ValueError(
                f"no <S>...<E> utterance in {_quote(text, 0, len(text))}: wrap what is said in <S>...<E>, "
                "e.g. 'A man says: <S>Hello.<E>'"
            )
        return cls(tuple(segments), trailing, raw=text)

    @classmethod
    def from_value(
        cls, value: str | BundledTranscript | Iterable[TranscriptSegment | tuple[str, str] | dict]
    ) -> BundledTranscript:
        """Accept a string, a BundledTranscript, or a list of segments, (description, text) pairs or dicts with
        `text` and optionally `description`, `start`, `end`, `speaker`."""
        if isinstance(value, BundledTranscript):
            return value
        if isinstance(value, str):
            return cls.parse(value)
        segments = []
        for item in value:
            if isinstance(item, TranscriptSegment):
                segments.append(item)
            elif isinstance(item, Sequence) and len(item) == 2 and all(isinstance(x, str) for x in item):
                segments.append(TranscriptSegment(item[0].strip(), item[1].strip()))
            elif isinstance(item, dict) and isinstance(item.get("text"), str) and set(item) <= _SEGMENT_KEYS:
                segments.append(TranscriptSegment(**{"description": "", **item}))
            else:
                raise ValueError(
                    "transcript entries must be TranscriptSegment, (description, text) or a dict with 'text' (and "
                    f"optionally {', '.join(sorted(_SEGMENT_KEYS - {'text'}))}), got {item!r}"
                )
        return cls(tuple(segments))

    def __str__(self) -> str:
        if self.raw is not None:
            return self.raw
        return " ".join([str(segment) for segment in self.segments] + ([self.trailing] if self.trailing else []))

    def flat(self) -> str:
        """The utterances alone, in order (the paper's flat-transcript ablation: no speaker descriptions)."""
        return " ".join(segment.text for segment in self.segments)

    def warn_if_truncated(self, tokenizer, max_length: int = 196) -> int:
        """Warn when the tokenized transcript exceeds the encoder's `max_length`; return how many tokens are cut."""
        length = len(tokenizer(str(self)).input_ids)
        cut = max(0, length - max_length)
        if cut:
            warnings.warn(
                f"the transcript is {length} tokens long; the encoder reads {max_length}, so the last {cut} tokens "
                "are cut. Shorten the descriptions or split the clip.",
                stacklevel=2,
            )
        return cut


def _quote(text: str, start: int, end: int, context: int = 20) -> str:
    left, right = max(0, start - context), min(len(text), end + context)
    return repr(("..." if left else "") + text[left:right] + ("..." if right < len(text) else ""))


# ----------------------------------------------------------------------------------------------------------------------
# Subtitles
# ----------------------------------------------------------------------------------------------------------------------
# Our own parser, not pysubs2 or webvtt-py: both pass malformed files silently (pysubs2 merges a cue with a bad timing
# line into the text of the cue before it and keeps cues that end before they start; webvtt-py drops such a cue),
# where a user needs the line named; and neither splits a cue into speaker turns (`NAME:`, dialogue dashes, `<v>`).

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
                raise ValueError(
                    f"{source}: line {number}: expected a cue timing like '00:01.000 --> 00:04.000' "
                    f"(or a cue identifier, then its timing), got {first.strip()!r}"
                )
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


def to_segments(transcript) -> list[TranscriptSegment]:
    """The segments of a transcript value: a semantic-bundled string, a `BundledTranscript`, a `.srt` / `.vtt` path
    (`os.PathLike`), or a list of `TranscriptSegment`s, (description, text) pairs or dicts."""
    if transcript is None or (isinstance(transcript, str) and is_no_transcript(transcript)):
        return []
    if isinstance(transcript, os.PathLike):
        return read_subtitles(transcript, "transcript")
    return list(BundledTranscript.from_value(transcript).segments)


def has_timed_segments(transcript) -> bool:
    """Whether a transcript value places its speech on the video's timeline: a subtitle file (`os.PathLike`), or
    segments (`TranscriptSegment`s or dicts) that say when they are spoken."""
    if isinstance(transcript, os.PathLike):
        return True
    items = transcript.segments if isinstance(transcript, BundledTranscript) else transcript
    if isinstance(transcript, str) or not isinstance(items, Iterable):
        return False
    return any((isinstance(s, TranscriptSegment) and s.timed) or (isinstance(s, dict) and "start" in s) for s in items)
