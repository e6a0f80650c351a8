"""What `dub` and `batch` share: argument types, the generation options (an argparse parent), the outputs."""

from __future__ import annotations

import argparse
import contextlib
import math

from ..validation import DEFAULT_MODEL


def at_least(minimum: int):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be a whole number, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be at least {minimum}, got {value}")
        return value

    parse.__name__ = "int"
    return parse


def guidance_scale(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
    if not math.isfinite(value) or value < 0:
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0 (1 turns guidance off), got {text}")
    return value


def seed_value(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a whole number, got {text!r}") from None
    if not 0 <= value < 2**64:
        raise argparse.ArgumentTypeError(f"must be within 0 to 2**64 - 1 = {2**64 - 1}, got {value}")
    return value


def add_lora_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--lora",
        action="append",
        metavar="PATH[:WEIGHT]",
        help="a LoRA adapter (folder, .safetensors file or hub "
        "repo id) and its weight (default 1; 0 leaves it out); repeat for several adapters at once",
    )


def lora_specs(args: argparse.Namespace) -> list[tuple[str, float]]:
    """The checked (path, weight) of each --lora, before the model loads."""
    if not getattr(args, "lora", None):
        return []
    from ..loaders import parse_lora_spec

    return [parse_lora_spec(text) for text in args.lora]


def text_argument(value: str | None, name: str) -> str | None:
    """A literal, or @FILE for the file's contents."""
    if value is None or not value.startswith("@"):
        return value
    from pathlib import Path

    path = Path(value[1:])
    if not path.is_file():
        raise FileNotFoundError(f"--{name}: no such file: {path}")
    return path.read_text().strip()


def generation_options() -> argparse.ArgumentParser:
    """The options `dub` and `batch` share (an argparse parent): the model, the sampler and the visual features."""
    parser = argparse.ArgumentParser(add_help=False)
    parser.add_argument(
        "--model",
        default=DEFAULT_MODEL,
        help="converted folder, hub repo id, 'synth-tiny' (the default: bundled, trained on CineDub-Synth only, "
        "for trying the pipeline on `cinedub synth` clips) or 'tiny-random' (random weights: noise, for smoke tests)",
    )
    parser.add_argument(
        "--steps", type=at_least(1), default=100, help="denoising steps (default 100, as the released demo)"
    )
    parser.add_argument(
        "--guidance",
        type=guidance_scale,
        help="CFG scale >= 0 (default: the model's; as released 2.5 for v2a, 7.0 with speech)",
    )
    parser.add_argument("--seed", type=seed_value, default=0, help="random seed, 0 to 2**64 - 1")
    parser.add_argument("--device", default="cpu", help="torch device, e.g. cuda")
    parser.add_argument(
        "--dtype",
        default="float32",
        choices=["float32", "bfloat16", "float16"],
        help="dtype of the transformer and the visual encoders (the VAE stays float32); bfloat16 is fast on GPUs and "
        "on CPUs with AMX / AVX512-BF16 (its error: docs/benchmarks.md)",
    )
    parser.add_argument(
        "--crop",
        choices=["center_crop", "pad"],
        help="Synchformer framing: center_crop (released) or pad (letterbox); default: the model's own",
    )
    parser.add_argument(
        "--container",
        default="auto",
        choices=["auto", "mp4", "mkv", "webm", "mov"],
        help="container of the dubbed copy (default auto: mp4 when it holds the input's video stream, else webm for "
        "VP8/VP9, mkv or mov; chosen before the model loads)",
    )
    parser.add_argument(
        "--feature-batch-size",
        type=at_least(1),
        metavar="N",
        help="Synchformer segments / CLIP frames per encoder pass (default 8 / 16); more is faster where memory allows",
    )
    parser.add_argument(
        "--feature-cache",
        metavar="DIR",
        help="keep the visual features in DIR, keyed by the video's content, crop and encoders: dubbing the same "
        "video again (another transcript or voice) skips the encoders",
    )
    add_lora_argument(parser)
    return parser


def check_encoders(info, has_transcript: bool, has_prompt: bool, encode_video: bool, hint: str) -> None:
    """Refuse, before loading, a request the model's folder has no encoder for."""
    needs = [
        (has_transcript, ("text_encoder", "tokenizer"), "the transcript", "--text-encoder"),
        (has_prompt, ("audio_text_encoder", "audio_tokenizer"), "the sound prompt", "--audio-text-encoder"),
        (encode_video, ("image_encoder", "video_encoder"), "the video frames", "--image-encoder and --video-encoder"),
    ]
    for needed, components, what, flag in needs:
        lacking = info.lacks(*components) if needed else []
        if lacking:
            raise ValueError(
                f"--model {info.name} has no {' / '.join(lacking)} to encode {what}: convert it with {flag}{hint}"
            )


def write_outputs(video, samples, sample_rate: int, wav_path, mp4_path, duration: float | None = None) -> None:
    """The wav and (when there is a video) the dubbed copy, both or neither: the wav is renamed into place only after
    the mux succeeded, and a failed write leaves what was there before.

    Without a requested `duration` the clip is the video, so the wav holds what the dub holds (as long as the video's
    decodable frames: a file cut short gets a wav as short as its picture); with one, the wav is that long."""
    import os

    from ..media import mux_audio, write_wav

    created = not wav_path.parent.exists()
    wav_path.parent.mkdir(parents=True, exist_ok=True)
    partial = wav_path.with_name(f".{wav_path.name}.partial")
    try:
        if video is None or duration is not None:
            write_wav(partial, samples, sample_rate)
        if video is not None:
            mux_audio(video, samples, mp4_path, sample_rate=sample_rate, wav_path=partial if duration is None else None)
        os.replace(partial, wav_path)
    except BaseException:
        partial.unlink(missing_ok=True)
        if created and not any(wav_path.parent.iterdir()):
            wav_path.parent.rmdir()
        raise


@contextlib.contextmanager
def quiet_warnings(model: str):
    """Silence warnings that say nothing about the user's input: tiny-random's byte-level tokenizer counts bytes, so
    its truncation warning fires on ordinary transcripts (the real T5Gemma tokenizer reads them whole)."""
    import warnings

    with warnings.catch_warnings():
        if model == "tiny-random":
            warnings.filterwarnings("ignore", message=r"the transcript is \d+ tokens long", category=UserWarning)
        yield


def feature_options(args: argparse.Namespace, prefix: str = "feature_") -> dict:
    """--feature-batch-size / --feature-cache as keyword arguments of the pipeline (`prefix=""`: of encode_video)."""
    return {f"{prefix}batch_size": args.feature_batch_size, "feature_cache": args.feature_cache}
