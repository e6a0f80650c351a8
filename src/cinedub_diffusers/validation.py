"""Rows of the released inference JSONL (`video_path`, `trans_cap`, `text_prompt`, optional `ref_wav`, ...), and the
checks a request passes before any model loads.

`validate_request` applies the released CLI's rules: v2a needs `none_speech` and a real caption, v2s needs a
`<S>...<E>` transcript and `clean speech`, v2sa needs both a transcript and a caption. The `check_*` functions read
what the request points at (video, reference voices, precomputed features, the model's own config) cheaply and
raise ValueError / FileNotFoundError naming the argument, so bad input is reported in a second, not after the model
has loaded. None of them imports torch or diffusers.
"""

from __future__ import annotations

import json
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path

from ._files import is_hub_repo_id
from .transcript import BundledTranscript, is_no_sound_prompt, is_no_transcript

TASKS = ("v2a", "v2s", "v2sa")
VIDEO_SUFFIXES = (".mp4", ".mov", ".mkv", ".m4v", ".webm", ".avi")
CLIP_RATE, SYNC_RATE = 8, 24  # precomputed features per second: CLIP frames, Synchformer tokens
MAX_REFERENCE_VOICES = 2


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


def resolve_task(
    has_transcript: bool,
    has_caption: bool,
    task: str | None = None,
    transcript: str = "trans_cap",
    caption: str = "text_prompt",
) -> str:
    """The task given, or the one inferred from what is there; raise ValueError when they do not fit together.

    `transcript` / `caption` name the two inputs in the messages (JSONL keys or command line flags).
    """
    if task is None:
        if not (has_transcript or has_caption):
            raise ValueError(f"give a transcript ({transcript}), a sound caption ({caption}), or both")
        task = "v2sa" if has_transcript and has_caption else "v2s" if has_transcript else "v2a"
    if task not in TASKS:
        raise ValueError(f"task must be one of {', '.join(TASKS)}, got {task!r}")
    if task == "v2a" and (has_transcript or not has_caption):
        raise ValueError(
            f"a v2a request needs no transcript ({transcript} 'none_speech') and a sound caption in {caption}"
        )
    if task == "v2s" and (not has_transcript or has_caption):
        raise ValueError(f"a v2s request needs a <S>...<E> transcript in {transcript} and no sound caption ({caption})")
    if task == "v2sa" and not (has_transcript and has_caption):
        raise ValueError(
            f"a v2sa request needs both a <S>...<E> transcript ({transcript}) and a sound caption ({caption})"
        )
    return task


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
    task = resolve_task(has_transcript, has_caption, task)
    if "ref_wav" in row:
        ref = row["ref_wav"]
        entries = ref if isinstance(ref, list) and not _is_ref_entry(ref) else [ref]
        if not entries or not all(_is_ref_entry(e) for e in entries):
            raise ValueError(f"`ref_wav` must be a path, a list of paths or of [path, start_s, end_s], got {ref!r}")
    if "id" in row:
        output_name(row, 0)
    return task


_UNSAFE_NAME = re.compile(r"[/\\\x00-\x1f]")


def output_name(row: dict, line: int) -> str:
    """The file name stem of a row's outputs: its `id`, else `line<N>-<video stem>`, unique within a file."""
    value = row.get("id")
    if value is None or value == "":
        return f"line{line}-{Path(str(row.get('video_path', ''))).stem or 'clip'}"
    if isinstance(value, bool) or not isinstance(value, str | int):
        raise ValueError(f"`id` must be a string, got {type(value).__name__}")
    name = str(value)
    if _UNSAFE_NAME.search(name) or name.startswith(".") or len(name) > 200:
        raise ValueError(f"`id` {name!r} must be a plain file name (no /, \\ or leading dot) to name the outputs")
    return name


def row_duration(row: dict) -> float | None:
    """The row's `dur` (or `seconds_total`): seconds, a list summed as released, or None when absent."""
    value = row.get("dur", row.get("seconds_total"))
    if value is None:
        return None
    if isinstance(value, list):
        value = sum(value) if all(isinstance(x, int | float) and not isinstance(x, bool) for x in value) else None
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value) or value <= 0:
        raise ValueError(
            f"`dur` must be a positive number of seconds, got {row.get('dur', row.get('seconds_total'))!r}"
        )
    return float(value)


def resolve_path(value: str, base: Path | None, argument: str) -> Path:
    """A path as given when absolute; else from `base` (the requests file's folder), else from the current folder
    (the released examples name paths from their repository's root). FileNotFoundError names both places."""
    path = Path(value)
    if path.is_absolute() or base is None:
        if not path.exists():
            raise FileNotFoundError(f"{argument}: no such file: {path}")
        return path
    for candidate in (base / path, path):
        if candidate.exists():
            return candidate
    where = f"in {base}" if base.resolve() == Path.cwd().resolve() else f"in {base} nor in the current folder"
    raise FileNotFoundError(f"{argument}: no such file: {value} (looked {where})")


# ----------------------------------------------------------------------------------------------------------------------
# What the model says about itself, from its folder (no weights read)
# ----------------------------------------------------------------------------------------------------------------------

COMPONENTS = (
    "transformer",
    "vae",
    "scheduler",
    "text_encoder",
    "tokenizer",
    "audio_text_encoder",
    "audio_tokenizer",
    "image_encoder",
    "video_encoder",
)


@dataclass(frozen=True)
class ModelInfo:
    """What `--model` states before it loads; None where it is not known (a hub repo not in the local cache)."""

    name: str
    window_seconds: float | None = None
    clip_embed_dim: int | None = None
    sync_embed_dim: int | None = None
    components: frozenset[str] | None = None

    def lacks(self, *components: str) -> list[str]:
        """Those of `components` the model is known not to have."""
        return [] if self.components is None else [c for c in components if c not in self.components]


# `cinedub_diffusers.testing.tiny_pipeline()`: the released 10 s window, tiny widths (a test checks they agree)
TINY_RANDOM = ModelInfo("tiny-random", 10.0, 32, 24, frozenset(COMPONENTS))


BUNDLED_MODELS = {
    "synth-tiny": "trained from scratch on CineDub-Synth (benchmarks.training_studies.learning_synth): dubs that "
    "world only",
}
DEFAULT_MODEL = "synth-tiny"


def resolve_model(model: str) -> str:
    """The folder of a model bundled with the package (`BUNDLED_MODELS`), else `model` unchanged."""
    if model not in BUNDLED_MODELS:
        return model
    folder = Path(__file__).resolve().parent / "pretrained" / model
    if not (folder / "model_index.json").is_file():
        raise FileNotFoundError(
            f"--model {model}: the bundled folder {folder} is missing; reinstall "
            "cinedub-diffusers, or give a converted folder"
        )
    return str(folder)


def model_info(model: str) -> ModelInfo:
    """Read `model_index.json` and `transformer/config.json` of a converted folder (or of a cached hub repo)."""
    if model == "tiny-random":
        return TINY_RANDOM
    folder = Path(resolve_model(model))
    if not folder.is_dir():
        if not is_hub_repo_id(model):
            raise FileNotFoundError(f"--model: no such folder: {model} (nor a hub repo id like org/name)")
        try:
            from huggingface_hub import try_to_load_from_cache

            cached = try_to_load_from_cache(model, "model_index.json")
        except Exception:  # noqa: BLE001 - an unusable cache only means "not known yet"
            cached = None
        if not isinstance(cached, str):
            return ModelInfo(model)
        folder = Path(cached).parent
    index_path = folder / "model_index.json"
    if not index_path.is_file():
        raise ValueError(
            f"--model: {folder} is not a converted CineDub folder (no model_index.json); "
            "make one with `cinedub convert`"
        )
    try:
        index = json.loads(index_path.read_text())
        config_path = folder / "transformer" / "config.json"
        config = json.loads(config_path.read_text()) if config_path.is_file() else {}
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise ValueError(f"--model: {folder} has a broken JSON file ({error})") from None
    components = frozenset(
        k for k, v in index.items() if not k.startswith("_") and isinstance(v, list) and v and v[0] is not None
    )
    window = None
    if config.get("sample_frames") and config.get("latent_frame_rate"):
        window = config["sample_frames"] / config["latent_frame_rate"]
    return ModelInfo(model, window, config.get("clip_embed_dim"), config.get("sync_embed_dim"), components)


# ----------------------------------------------------------------------------------------------------------------------
# Media
# ----------------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class VideoInfo:
    duration: float
    fps: float


def check_video(path: str | os.PathLike, argument: str) -> VideoInfo:
    """Open the video and decode its first frame; its duration (as the pipeline takes it when a request gives none)
    and frame rate. ValueError names `argument`."""
    import av

    from .media import probed_duration, video_frame_rate

    duration = probed_duration(path, argument)  # exists, is media, has a video stream, states its length
    fps = video_frame_rate(path, argument)
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        codec = stream.codec_context.name if stream.codec_context is not None else "undecodable"
        try:
            next(container.decode(stream))
        except StopIteration:
            raise ValueError(f"{argument}: {path} has no decodable video frames") from None
        except av.error.FFmpegError as error:
            raise ValueError(f"{argument}: cannot decode the {codec} video of {path} ({error})") from None
    return VideoInfo(duration, fps)


def check_duration(duration: float, fps: float, window: float | None, argument: str, needs_frames: bool = True) -> None:
    """The clip fits the model's window (one source frame of slack) and, when frames are encoded, holds at least
    one Synchformer segment (16 frames at 25 fps)."""
    from .media import SYNCHFORMER_SEGMENT_SECONDS

    if window is not None and duration > window + 1 / fps + 1e-6:
        raise ValueError(
            f"{argument}: the clip lasts {duration:.2f} s but the model generates {window:g} s at a time; cut it into "
            f"clips of at most {window:g} s"
        )
    if needs_frames and int(duration * 25 + 1e-9) < round(SYNCHFORMER_SEGMENT_SECONDS * 25):
        raise ValueError(
            f"{argument}: the clip lasts {duration:.2f} s, shorter than one Synchformer segment "
            f"({SYNCHFORMER_SEGMENT_SECONDS:g} s); use a longer clip"
        )


def check_reference_audio(entries: list, argument: str) -> tuple[list, list[str]]:
    """Decode each voice (a path or `(path, start_s, end_s)`); return the entries the model uses (the first two)
    and warnings: voices dropped, and a voice prompt that is partly silence because the voices are short."""
    import numpy as np

    from .media import SAMPLE_RATE
    from .reference_audio import PROMPT_SAMPLES, load_reference, pack_multi, pack_single

    warnings = []
    if len(entries) > MAX_REFERENCE_VOICES:
        dropped = ", ".join(str(e if isinstance(e, str) else e[0]) for e in entries[MAX_REFERENCE_VOICES:])
        warnings.append(f"{argument}: the model clones at most {MAX_REFERENCE_VOICES} voices; ignoring {dropped}")
        entries = entries[:MAX_REFERENCE_VOICES]
    spans, lengths = [], []
    for entry in entries:
        path, start, end = (entry, None, None) if isinstance(entry, str) else entry
        try:
            samples = len(load_reference(path))  # read as the pipeline will read it
        except (ValueError, FileNotFoundError) as error:
            raise type(error)(f"{argument}: {str(error).removeprefix('reference_audio: ')}") from None
        if start is not None:
            cut = max(0, min(samples, int(end * SAMPLE_RATE)) - min(samples, int(start * SAMPLE_RATE)))
            if cut == 0:
                raise ValueError(
                    f"{argument}: {path} lasts {samples / SAMPLE_RATE:.2f} s, so [{start}, {end}] is empty"
                )
            samples = cut
        spans.append(np.ones(samples, np.float32))
        lengths.append(samples)
    # pack all-ones stand-ins with the real packer: the zeros it leaves are the silence the prompt gets
    packed = pack_single(spans[0]) if len(spans) == 1 else pack_multi(spans)
    silence = (PROMPT_SAMPLES - int(np.count_nonzero(packed))) / SAMPLE_RATE
    if silence >= 0.5:
        voices = " and ".join(f"{n / SAMPLE_RATE:.2f} s" for n in lengths)
        warnings.append(
            f"{argument}: the voice{'s' if len(lengths) > 1 else ''} ({voices}) fill only "
            f"{PROMPT_SAMPLES / SAMPLE_RATE - silence:.2f} s of the {PROMPT_SAMPLES / SAMPLE_RATE:g} s voice prompt; "
            f"the other {silence:.2f} s are silence, which weakens the cloning: give 3 s of clean speech"
        )
    return entries, warnings


@dataclass(frozen=True)
class FeatureFile:
    """A precomputed feature checked by its header: `[frames, dim]` at `rate` per second, optional masked ranges."""

    path: Path
    frames: int
    rate: float
    ranges: list[tuple[float, float]] | None = None

    @property
    def seconds(self) -> float:
        return self.frames / self.rate

    def load(self):
        """The feature as a float32 tensor, with its masked ranges zeroed (the released snapping)."""
        import numpy as np
        import torch

        from .models.transformers.conditioning_cinedub import zero_time_ranges

        features = torch.from_numpy(np.load(self.path)).float()
        return zero_time_ranges(features, snap_mask_ranges(self.ranges), self.rate) if self.ranges else features


def check_features(value, base: Path | None, rate: float, dim: int | None, argument: str, kind: str) -> FeatureFile:
    """A `.npy` path, or `[path, [[start_s, end_s], ...]]` with ranges to mask: its header must say `[T, dim]`."""
    import numpy as np

    if isinstance(value, str):
        path, ranges = value, None
    elif (
        isinstance(value, list)
        and len(value) == 2
        and isinstance(value[0], str)
        and isinstance(value[1], list)
        and all(isinstance(r, list) and len(r) == 2 and all(isinstance(x, int | float) for x in r) for r in value[1])
    ):
        path, ranges = value[0], [tuple(r) for r in value[1]]
    else:
        raise ValueError(f"{argument}: give a .npy path or [path, [[start_s, end_s], ...]], got {value!r}")
    path = resolve_path(path, base, argument)
    try:
        array = np.load(path, mmap_mode="r")  # the header only
    except (ValueError, OSError) as error:
        raise ValueError(f"{argument}: {path} is not a .npy array ({error})") from None
    if not isinstance(array, np.ndarray) or array.ndim != 2 or (dim is not None and array.shape[1] != dim):
        shape = list(getattr(array, "shape", []))
        width = dim if dim is not None else "D"
        raise ValueError(
            f"{argument}: {path} is {shape}, but the model takes [T, {width}] {kind} features ({rate:g} per second)"
        )
    if not np.issubdtype(array.dtype, np.floating):
        raise ValueError(f"{argument}: {path} holds {array.dtype}, not floating-point features")
    return FeatureFile(path, int(array.shape[0]), rate, ranges)


def snap_mask_ranges(ranges, block: float = 8 / 24) -> list[tuple[float, float]]:
    """The released snapping of masked time ranges to Synchformer blocks (8 frames at 24 fps), widened by one block
    on each side: `[floor(s / b) - 1, ceil(e / b) + 1] * b`, clamped at 0."""
    return [(max(0.0, (math.floor(s / block) - 1) * block), (math.ceil(e / block) + 1) * block) for s, e in ranges]
