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

import math
import re
import warnings
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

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
