"""Rows of the released inference JSONL (`video_path`, `trans_cap`, `text_prompt`, optional `ref_wav`, ...).

`validate_request` applies the released CLI's rules: v2a needs `none_speech` and a real caption, v2s needs a
`<S>...<E>` transcript and `clean speech`, v2sa needs both a transcript and a caption.
"""

from __future__ import annotations

from .transcript import BundledTranscript, is_no_sound_prompt, is_no_transcript

TASKS = ("v2a", "v2s", "v2sa")


def _is_ref_entry(value) -> bool:
    if isinstance(value, str):
        return bool(value)
    return (
        isinstance(value, list | tuple)
        and len(value) == 3
        and isinstance(value[0], str)
        and all(isinstance(x, int | float) for x in value[1:])
        and 0 <= value[1] < value[2]
    )


def validate_request(row: dict, task: str | None = None) -> str:
    """Check one request row; return its task (given, or inferred from what the row carries). Raises ValueError."""
    if not isinstance(row, dict):
        raise ValueError(f"a request row must be a JSON object, got {type(row).__name__}")
    video = row.get("video_path")
    if not isinstance(video, str) or not video:
        raise ValueError("`video_path` is required: the clip to dub")
    trans_cap, text_prompt = row.get("trans_cap", "none_speech"), row.get("text_prompt", "clean speech")
    for name, value in (("trans_cap", trans_cap), ("text_prompt", text_prompt)):
        if not isinstance(value, str):
            raise ValueError(f"`{name}` must be a string, got {type(value).__name__}")
    has_transcript, has_caption = not is_no_transcript(trans_cap), not is_no_sound_prompt(text_prompt)
    if has_transcript:
        BundledTranscript.parse(trans_cap)  # raises on malformed delimiters
    if task is None:
        task = "v2sa" if has_transcript and has_caption else "v2s" if has_transcript else "v2a"
    if task not in TASKS:
        raise ValueError(f"task must be one of {', '.join(TASKS)}, got {task!r}")
    if task == "v2a" and (has_transcript or not has_caption):
        raise ValueError("a v2a row needs trans_cap 'none_speech' and a sound caption in text_prompt")
    if task == "v2s" and (not has_transcript or has_caption):
        raise ValueError("a v2s row needs a <S>...<E> transcript in trans_cap and text_prompt 'clean speech'")
    if task == "v2sa" and not (has_transcript and has_caption):
        raise ValueError("a v2sa row needs both a <S>...<E> transcript and a sound caption")
    if "ref_wav" in row:
        ref = row["ref_wav"]
        entries = ref if isinstance(ref, list) and not _is_ref_entry(ref) else [ref]
        if not entries or not all(_is_ref_entry(e) for e in entries):
            raise ValueError(f"`ref_wav` must be a path, a list of paths or of [path, start_s, end_s], got {ref!r}")
    return task


def snap_mask_ranges(ranges, block: float = 8 / 24) -> list[tuple[float, float]]:
    """The released snapping of masked time ranges to Synchformer blocks (8 frames at 24 fps), widened by one block
    on each side: `[floor(s / b) - 1, ceil(e / b) + 1] * b`, clamped at 0."""
    import math

    return [(max(0.0, (math.floor(s / block) - 1) * block), (math.ceil(e / block) + 1) * block) for s, e in ranges]
