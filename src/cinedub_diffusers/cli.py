"""The `cinedub` command. Heavy libraries are imported only inside the subcommand that needs them."""

from __future__ import annotations

import argparse
import contextlib
import math
import sys

from .requests import BUNDLED_MODELS, DEFAULT_MODEL, resolve_model
from .utils.import_utils import MissingExtraError

DUB_EXIT_CODES = (
    "exit status: 0 written; 1 bad input or a failed run (an `error:` line says which argument and what to do); "
    "2 bad command line (usage); 130 interrupted (nothing half-written is left)"
)
BATCH_EXIT_CODES = (
    "exit status: 0 every row dubbed (or already done with --resume); 1 nothing ran (requests file, --out or "
    "--model unusable); 2 some rows failed (their errors are in results.jsonl), or a bad command line (usage); "
    "130 interrupted (the rows done are in results.jsonl: rerun with --resume)"
)


def _at_least(minimum: int):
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


def _guidance(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
    if not math.isfinite(value) or value < 0:
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0 (1 turns guidance off), got {text}")
    return value


def _seed(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a whole number, got {text!r}") from None
    if not 0 <= value < 2**64:
        raise argparse.ArgumentTypeError(f"must be within 0 to 2**64 - 1 = {2**64 - 1}, got {value}")
    return value


def _add_lora_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--lora", action="append", metavar="PATH[:WEIGHT]", help="a LoRA adapter (folder, .safetensors file or hub "
        "repo id) and its weight (default 1; 0 leaves it out); repeat for several adapters at once",
    )  # fmt: skip


def _loras(args: argparse.Namespace) -> list[tuple[str, float]]:
    """The checked (path, weight) of each --lora, before the model loads."""
    if not getattr(args, "lora", None):
        return []
    from .loaders import parse_lora_spec

    return [parse_lora_spec(text) for text in args.lora]


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    try:
        return _main(argv)
    except MissingExtraError as error:  # an optional package a command needs: one line naming the pip command
        print(f"error: {error}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("\ninterrupted", file=sys.stderr)
        return 130


class _Parser(argparse.ArgumentParser):
    """Usage errors as one line naming the command's --help, not the whole usage block."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see `{self.prog} --help`)\n")


def _main(argv: list[str]) -> int:
    parser = _Parser(
        prog="cinedub",
        description="CineDub video dubbing, the diffusers way.",
        epilog="Run `cinedub COMMAND --help` for the options of a command.",
    )
    commands = parser.add_subparsers(dest="command", metavar="COMMAND")
    commands.add_parser(
        "convert",
        help="convert the released stable-audio-tools checkpoint into a diffusers folder",
        add_help=False,
    )
    dub = commands.add_parser(
        "dub",
        help="dub a video: write <stem>.wav and <stem>.dubbed.mp4",
        description="Generate the audio of a video clip (speech from a semantic-bundled transcript, sound effects "
        "from a caption, or both) and mux it into a copy of the video. The input is never modified. Every input is "
        "checked before the model loads.",
        epilog=DUB_EXIT_CODES,
    )
    dub.add_argument("video", help="the video to dub, of any length (longer than the model's 10 s window: dubbed "
                     "window by window and joined)")  # fmt: skip
    dub.add_argument("--transcript", help="semantic-bundled transcript, e.g. 'A man says: <S>Hi.<E>', or @FILE")
    dub.add_argument("--transcript-file", metavar="SUBTITLES",
                     help="the transcript as timed subtitles, scene.srt or scene.vtt (speakers from WebVTT <v Name> "
                     "tags or a NAME: prefix); instead of --transcript")  # fmt: skip
    dub.add_argument(
        "--speaker-descriptions",
        metavar='NAME="DESCRIPTION"',
        action="append",
        default=[],
        help='how a speaker of the transcript sounds, e.g. Anna="a woman with a low voice" (repeatable)',
    )
    dub.add_argument("--window-batch", type=_at_least(1), default=1, metavar="N",
                     help="long videos: windows generated in one batch (faster on a GPU; voices then carry over from "
                     "earlier batches)")  # fmt: skip
    dub.add_argument(
        "--max-window-seconds", type=float, metavar="S", help="long videos: the longest window (default: the model's)"
    )
    dub.add_argument(
        "--overlap-seconds", type=float, metavar="S", help="long videos: the crossfade between windows (default 1)"
    )
    dub.add_argument(
        "--words-per-second", type=float, metavar="R",
        help="long videos: the speaking rate that places transcript lines without times (default 2.5)",
    )  # fmt: skip
    dub.add_argument("--sound-prompt", help="caption of the sound effects, or @FILE")
    dub.add_argument(
        "--reference-audio", help="voice(s) to clone: A.wav or A.wav,B.wav (packed into 3 s; at most two are used)"
    )
    dub.add_argument(
        "--clip-features",
        metavar="NPY",
        help="precomputed CLIP features [T, 1024] at 8 per second (.npy), with --sync-features: the video frames are "
        "then not encoded (the video is still muxed)",
    )
    dub.add_argument(
        "--sync-features", metavar="NPY", help="precomputed Synchformer features [T, 768] at 24 per second"
    )
    dub.add_argument("--task", choices=["v2a", "v2s", "v2sa"], help="default: inferred from what is given")
    dub.add_argument(
        "--model",
        default=DEFAULT_MODEL,
        help="converted folder, hub repo id, 'synth-tiny' (the default: bundled, trained on CineDub-Synth only, "
        "for trying the pipeline on `cinedub synth` clips) or 'tiny-random' (random weights: noise, for smoke tests)",
    )
    dub.add_argument(
        "--steps", type=_at_least(1), default=100, help="denoising steps (default 100, as the released demo)"
    )
    dub.add_argument("--guidance", type=_guidance, help="CFG scale >= 0 (default: 2.5 for v2a, 7.0 with speech)")
    dub.add_argument("--seed", type=_seed, default=0, help="random seed, 0 to 2**64 - 1")
    dub.add_argument("--device", default="cpu", help="torch device, e.g. cuda")
    dub.add_argument("--dtype", default="float32", choices=["float32", "bfloat16", "float16"],
                     help="dtype of the transformer and the visual encoders (the VAE stays float32); bfloat16 is fast "
                     "on GPUs and on CPUs with AMX / AVX512-BF16, its error is in the README")  # fmt: skip
    dub.add_argument("--crop", choices=["center_crop", "pad"],
                     help="Synchformer framing: center_crop (released) or pad (letterbox); default: the model's "
                     "own")  # fmt: skip
    dub.add_argument("--feature-batch-size", type=_at_least(1), metavar="N",
                     help="Synchformer segments / CLIP frames per encoder pass (default 8 / 16); more is faster where "
                     "memory allows")  # fmt: skip
    dub.add_argument("--feature-cache", metavar="DIR",
                     help="keep the visual features in DIR, keyed by the video's content, crop and encoders: dubbing "
                     "the same video again (another transcript or voice) skips the encoders")  # fmt: skip
    dub.add_argument(
        "--out",
        help="output folder for STEM.wav and STEM.dubbed.mp4 (default: the video's folder); or a file name for the "
        "dubbed video, NAME.mp4 (.mkv, .webm, .mov: its container), with NAME.wav beside it; or NAME.wav",
    )
    dub.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    dub.add_argument(
        "--container",
        default="auto",
        choices=["auto", "mp4", "mkv", "webm", "mov"],
        help="container of the dubbed copy (default auto: mp4 when it holds the input's video stream, else webm for "
        "VP8/VP9, mkv or mov; chosen before the model loads)",
    )
    _add_lora_argument(dub)
    batch = commands.add_parser(
        "batch",
        help="dub every row of a released-format REQUESTS.jsonl, with a results.jsonl of statuses",
        description="Rows use the released inference schema unchanged: video_path, trans_cap ('none_speech' or a "
        "<S>...<E> transcript), text_prompt ('clean speech' or a caption), optional ref_wav (path, [paths] or "
        "[[path, start_s, end_s]]), id, dur, task, clip_feature / sync_feature (.npy, optionally [path, ranges]). "
        "Every row is checked before the model loads; a bad row is reported (with its line and id) in results.jsonl "
        "and skipped, the others still run. results.jsonl grows row by row, so an interrupted batch keeps what is "
        "done. Outputs are named by the row's id, else line<N>-<video stem>.",
        epilog=BATCH_EXIT_CODES,
    )
    batch.add_argument(
        "requests",
        help="REQUESTS.jsonl (relative paths are resolved from its folder, else from the current folder, as the "
        "released examples name them from their repository's root)",
    )
    batch.add_argument("--out", required=True, help="output folder: <id>.wav, <id>.dubbed.mp4, results.jsonl")
    for flag in ("--model", "--steps", "--guidance", "--seed", "--device", "--dtype", "--crop", "--container",
                 "--feature-batch-size", "--feature-cache"):  # fmt: skip
        action = next(a for a in dub._actions if flag in a.option_strings)
        batch.add_argument(flag, default=action.default, type=action.type, choices=action.choices, help=action.help,
                           metavar=action.metavar)  # fmt: skip
    batch.add_argument("--overwrite", action="store_true", help="replace existing outputs and results.jsonl")
    _add_lora_argument(batch)
    batch.add_argument(
        "--resume", action="store_true", help="continue an earlier run: skip the rows results.jsonl has as done"
    )
    lora = commands.add_parser("lora", help="LoRA adapters: `lora fuse` merges them into a plain pipeline folder")
    fuse = lora.add_subparsers(dest="lora_command", metavar="COMMAND", required=True).add_parser(
        "fuse", help="fuse LoRA adapters into a pipeline and save it (no adapter attached)",
        description="Load BASE, load each LORA with its weight, fuse them into the transformer, unload the adapters "
        "and save the plain pipeline (with a model card) to OUT, renamed into place whole.",
    )  # fmt: skip
    fuse.add_argument("base", metavar="BASE",
                      help="the pipeline: converted folder, hub repo id, 'synth-tiny' or 'tiny-random'")  # fmt: skip
    fuse.add_argument("loras", nargs="+", metavar="LORA", help="PATH[:WEIGHT] of an adapter (default weight 1)")
    fuse.add_argument("out", metavar="OUT", help="output folder (must be empty unless --overwrite)")
    fuse.add_argument("--dtype", default="float32", choices=["float32", "bfloat16", "float16"],
                      help="transformer dtype of the fused folder")  # fmt: skip
    fuse.add_argument("--overwrite", action="store_true", help="replace a non-empty OUT")
    synth = commands.add_parser(
        "synth",
        help="generate CineDub-Synth, a procedural dialogue + sound-effect corpus with exact ground truth",
        description="Generate CineDub-Synth clips: drawn characters speaking (espeak-ng) with moving mouths, props "
        "whose sounds have exact onsets, and a manifest.jsonl in the released inference schema plus ground truth.",
    )
    synth.add_argument("--out", required=True, help="output folder (must be empty unless --overwrite)")
    synth.add_argument("--clips", type=int, required=True, help="number of clips")
    synth.add_argument("--seed", type=int, default=0, help="corpus seed: the same seed gives the same bytes")
    synth.add_argument("--speakers", default="1-3", help="speakers per speech clip, N or MIN-MAX within 1-3")
    synth.add_argument("--duration", default="2-10", help="clip length in seconds, S or MIN-MAX")
    synth.add_argument(
        "--sfx",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="include sound-effect clips (v2a, v2sa); --no-sfx makes speech-only (v2s) clips",
    )
    synth.add_argument(
        "--cuts",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="shot cuts between wide shots, two-shots and close-ups (off-screen speakers)",
    )
    synth.add_argument(
        "--ambience", action=argparse.BooleanOptionalAction, default=True, help="a quiet room hum under the effects"
    )
    synth.add_argument("--tasks", default="v2s,v2a,v2sa", help="comma-separated tasks to draw from")
    synth.add_argument("--fps", type=int, default=25, help="video frame rate")
    synth.add_argument("--size", default="384x216", help="frame size WxH (even numbers)")
    synth.add_argument(
        "--speech-to-effects-db",
        default="0-12",
        help="speech-to-effects energy ratio in dB for clips with both, DB or MIN-MAX",
    )
    synth.add_argument("--test-fraction", type=float, default=0.2, help="share of clips in the test split")
    synth.add_argument("--workers", type=int, default=None, help="worker processes (default: one per core)")
    synth.add_argument("--overwrite", action="store_true", help="replace a non-empty --out folder")
    from .evaluation.cli import add_evaluate_parser  # argparse only: the metrics load when the command runs

    add_evaluate_parser(commands)
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in commands.choices:
        parser.parse_args(argv or ["--help"])
        return 0
    if argv[0] == "convert":
        from .conversion import main as convert_main

        return convert_main(argv[1:], prog="cinedub convert")
    if argv[0] == "dub":
        return _dub(parser.parse_args(argv))
    if argv[0] == "synth":
        return _synth(parser.parse_args(argv))
    if argv[0] == "batch":
        return _batch(parser.parse_args(argv))
    if argv[0] == "evaluate":
        from .evaluation.cli import run_evaluate

        return run_evaluate(parser.parse_args(argv))
    if argv[0] == "lora":
        return _lora_fuse(parser.parse_args(argv))
    return 2  # pragma: no cover


def _text_argument(value: str | None, name: str) -> str | None:
    """A literal, or @FILE for the file's contents."""
    if value is None or not value.startswith("@"):
        return value
    from pathlib import Path

    path = Path(value[1:])
    if not path.is_file():
        raise FileNotFoundError(f"--{name}: no such file: {path}")
    return path.read_text().strip()


# The components --dtype sets. The VAE stays float32: it runs once per call, and in bfloat16 its decode is 1e-1 off
# float32 on the fixture (benchmarks/bf16_error.py) where the transformer is 2e-2.
DTYPE_COMPONENTS = ("transformer", "image_encoder", "video_encoder")


def load_pipeline(model: str, device: str = "cpu", dtype: str = "float32", loras: list[tuple[str, float]] = ()):
    """A converted folder, a hub repo id (downloaded with huggingface_hub), or "tiny-random", with `loras` ((path,
    weight) each) loaded and active.

    The transformer and the visual encoders (`DTYPE_COMPONENTS`) load in `dtype`, the VAE in float32. On a GPU the text
    encoders load as released (T5Gemma in bfloat16, flan-T5 in float16); on the CPU they stay float32.
    """
    import torch
    from transformers.utils import logging as transformers_logging

    from .pipelines.pipeline_cinedub import CineDubPipeline
    from .requests import model_info

    transformers_logging.disable_progress_bar()  # one "Loading pipeline components" bar, not one more per encoder
    if model == "tiny-random":
        from .testing import tiny_pipeline

        print(
            "note: --model tiny-random has random weights: the audio is noise (use a converted model)", file=sys.stderr
        )
        pipe = tiny_pipeline()
        if dtype != "float32":  # nn.Module.to: diffusers' own `to` warns about an empty list of float32 modules
            for name in DTYPE_COMPONENTS:
                if getattr(pipe, name, None) is not None:
                    torch.nn.Module.to(getattr(pipe, name), getattr(torch, dtype))
    else:
        model_info(model)  # a folder that is not a converted model, or neither a folder nor a hub repo id, fails here
        if model in BUNDLED_MODELS:
            print(f"note: using --model {model}: {BUNDLED_MODELS[model]}", file=sys.stderr)
        model = resolve_model(model)
        dtypes = {**dict.fromkeys(DTYPE_COMPONENTS, getattr(torch, dtype)), "default": torch.float32}
        if device.startswith("cuda"):
            dtypes.update(text_encoder=torch.bfloat16, audio_text_encoder=torch.float16)
        pipe = CineDubPipeline.from_pretrained(model, dtype=dtypes)
    if loras:
        from .loaders import apply_loras

        apply_loras(pipe, list(loras))
    pipe.to(device)
    return pipe


def check_device(name: str) -> str:
    """Refuse a torch device this machine cannot use, in one line, before anything loads."""
    import torch

    try:
        device = torch.device(name)
    except (RuntimeError, ValueError):
        raise ValueError(f"--device: {name!r} is not a torch device; use cpu, cuda, cuda:1 or mps") from None
    backends = {
        "cuda": ("CUDA", lambda: torch.cuda.is_available(), lambda: torch.cuda.device_count()),
        "mps": ("MPS", lambda: torch.backends.mps.is_available(), lambda: 1),
        "xpu": ("XPU", lambda: hasattr(torch, "xpu") and torch.xpu.is_available(), lambda: torch.xpu.device_count()),
    }
    if device.type == "cpu":
        return name
    if device.type not in backends:
        raise ValueError(f"--device {name}: cinedub runs on cpu, cuda, mps or xpu, not {device.type}")
    label, available, count = backends[device.type]
    if not available():
        build = " (this torch build has no CUDA support)" if device.type == "cuda" and not torch.version.cuda else ""
        fix = " install a CUDA build of torch (README, GPU install) or" if build else ""
        raise ValueError(f"--device {name}: {label} is not available here{build};{fix} use --device cpu")
    if device.index is not None and device.index >= count():
        raise ValueError(f"--device {name}: there are only {count()} {label} device(s) (0 to {count() - 1})")
    return name


def _dub_outputs(out: str | None, video):
    """(wav, dubbed video, whether --out named the video file) for `--out`: a folder (STEM.wav, STEM.dubbed.mp4),
    NAME.mp4 / .mkv / .webm / .mov (NAME.wav beside it), or NAME.wav (NAME.mp4 beside it)."""
    from pathlib import Path

    if out is not None and not Path(out).is_dir():
        path, suffix = Path(out), Path(out).suffix.lower()
        if suffix in (".mp4", ".mkv", ".webm", ".mov"):
            return path.with_suffix(".wav"), path, True
        if suffix == ".wav":
            return path, path.with_suffix(".mp4"), False
        if suffix in (".m4v", ".avi", ".flv", ".ts", ".mp3", ".flac", ".m4a", ".aac", ".ogg", ".opus"):
            raise ValueError(f"--out {out}: cinedub writes a WAV and a copy of the video in mp4, mkv, webm or mov; "
                             "give a folder, NAME.mp4 (.mkv, .webm, .mov) or NAME.wav")  # fmt: skip
    folder = Path(out) if out else video.parent
    return folder / f"{video.stem}.wav", folder / f"{video.stem}.dubbed.mp4", False


def _check_encoders(info, has_transcript: bool, has_prompt: bool, encode_video: bool, hint: str) -> None:
    """Refuse, before loading, a request the model's folder has no encoder for."""
    needs = [
        (has_transcript, ("text_encoder", "tokenizer"), "the transcript", "--text-encoder"),
        (has_prompt, ("audio_text_encoder", "audio_tokenizer"), "the sound prompt", "--audio-text-encoder"),
        (encode_video, ("image_encoder", "video_encoder"), "the video frames", "--image-encoder and --video-encoder"),
    ]
    for needed, components, what, flag in needs:
        lacking = info.lacks(*components) if needed else []
        if lacking:
            raise ValueError(f"--model {info.name} has no {' / '.join(lacking)} to encode {what}: convert it with "
                             f"{flag}{hint}")  # fmt: skip


def _write_outputs(video, samples, sample_rate: int, wav_path, mp4_path, duration: float | None = None) -> None:
    """The wav and (when there is a video) the dubbed copy, both or neither: the wav is renamed into place only after
    the mux succeeded, and a failed write leaves what was there before.

    Without a requested `duration` the clip is the video, so the wav holds what the dub holds (as long as the video's
    decodable frames: a file cut short gets a wav as short as its picture); with one, the wav is that long."""
    import os

    from .media import mux_audio, write_wav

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
def _quiet_warnings(model: str):
    """Silence warnings that say nothing about the user's input: tiny-random's byte-level tokenizer counts bytes, so
    its truncation warning fires on ordinary transcripts (the real T5Gemma tokenizer reads them whole)."""
    import warnings

    with warnings.catch_warnings():
        if model == "tiny-random":
            warnings.filterwarnings("ignore", message=r"the transcript is \d+ tokens long", category=UserWarning)
        yield


def _dub(args: argparse.Namespace) -> int:
    from pathlib import Path

    from ._files import check_writable_folder
    from .requests import (
        CLIP_RATE,
        SYNC_RATE,
        check_duration,
        check_features,
        check_reference_audio,
        check_video,
        model_info,
        resolve_task,
    )
    from .transcript import BundledTranscript, is_no_sound_prompt, is_no_transcript

    long_form = {"window_batch": args.window_batch, "max_window_seconds": args.max_window_seconds,
                 "overlap_seconds": args.overlap_seconds, "words_per_second": args.words_per_second}  # fmt: skip
    # 1. Everything the request points at, before the model loads
    notes = []
    try:
        video = Path(args.video)
        if not video.is_file():
            raise FileNotFoundError(f"VIDEO: no such file: {video}")
        wav_path, mp4_path, named = _dub_outputs(args.out, video)
        from .media import choose_dub_container  # the dubbed copy's container, from the input, before the model loads

        if not named:  # the suffix is the container chosen
            mp4_path = mp4_path.with_suffix(f".{choose_dub_container(video, args.container)}")
        elif args.container not in ("auto", mp4_path.suffix.lower()[1:]):
            raise ValueError(f"--container {args.container}: --out names a {mp4_path.suffix} file ({mp4_path})")
        else:
            choose_dub_container(video, mp4_path.suffix.lower()[1:])
        for path in (wav_path, mp4_path):
            if path.resolve() == video.resolve():
                raise ValueError(f"--out: {path} is the input video; choose another --out")
            if path.is_dir():
                raise ValueError(f"--out: {path} is a folder")
            if path.exists() and not args.overwrite:
                raise ValueError(f"{path} exists; pass --overwrite to replace it")
        check_writable_folder(wav_path.parent, "--out")
        if args.feature_cache is not None:
            check_writable_folder(Path(args.feature_cache), "--feature-cache")
        transcript = _text_argument(args.transcript, "transcript")
        sound_prompt = _text_argument(args.sound_prompt, "sound-prompt")
        segments = _subtitles(args, transcript)
        has_transcript = segments is not None or not is_no_transcript(transcript)
        has_prompt = not is_no_sound_prompt(sound_prompt)
        if has_transcript and segments is None:
            try:
                BundledTranscript.parse(transcript)
            except ValueError as error:
                raise ValueError(f"--transcript: {error}") from None
        task = resolve_task(has_transcript, has_prompt, args.task, "--transcript", "--sound-prompt")
        info = model_info(args.model)
        if (args.clip_features is None) != (args.sync_features is None):
            raise ValueError(
                "--clip-features and --sync-features go together: give both, or neither to encode the video"
            )
        clip = sync = None
        if args.clip_features is not None:
            clip = check_features(args.clip_features, None, CLIP_RATE, info.clip_embed_dim, "--clip-features", "CLIP")
            sync = check_features(
                args.sync_features, None, SYNC_RATE, info.sync_embed_dim, "--sync-features", "Synchformer"
            )
        _check_encoders(info, has_transcript, has_prompt, clip is None, " (or pass precomputed features)")
        clip_info = check_video(video, "VIDEO")
        windowed = clip is None and _fits_windows(info.window_seconds)  # frames are read window by window
        check_duration(clip_info.duration, clip_info.fps, None if windowed else info.window_seconds, "VIDEO",
                       needs_frames=clip is None)  # fmt: skip
        descriptions = _plan_long_form(args, clip_info, info.window_seconds, transcript if segments is None else
                                       segments, task, windowed, long_form)  # fmt: skip
        for feature, flag in ((clip, "--clip-features"), (sync, "--sync-features")):
            if feature is not None and abs(feature.seconds - clip_info.duration) > 0.5:
                notes.append(
                    f"{flag}: {feature.path} covers {feature.seconds:.2f} s of a {clip_info.duration:.2f} s clip"
                )
        references = [r.strip() for r in (args.reference_audio or "").split(",") if r.strip()]
        for reference in references:
            if not Path(reference).is_file():
                raise FileNotFoundError(f"--reference-audio: no such file: {reference}")
        if references:
            references, warnings = check_reference_audio(references, "--reference-audio")
            notes += warnings
        reference_audio = None if not references else references[0] if len(references) == 1 else references
        loras = _loras(args)
        check_device(args.device)  # last: it imports torch (seconds), the checks above need not
    except (ValueError, FileNotFoundError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    for note in notes:
        print(f"warning: {note}", file=sys.stderr)

    # 2. The model, then the outputs
    try:
        import torch

        pipe = load_pipeline(args.model, args.device, args.dtype, loras)
        with _quiet_warnings(args.model):
            out = pipe(
                video=str(video) if clip is None else None,
                clip_embeds=None if clip is None else [clip.load()],
                sync_embeds=None if sync is None else [sync.load()],
                duration=None if clip is None else clip_info.duration,
                transcript=transcript if segments is None else segments,
                speaker_descriptions=descriptions or None, **long_form,
                audio_prompt=sound_prompt, reference_audio=reference_audio, task=task,
                num_inference_steps=args.steps, guidance_scale=args.guidance, crop=args.crop,
                generator=torch.Generator().manual_seed(args.seed), **_feature_options(args),
            )  # fmt: skip
        _write_outputs(video, out.audios[0][0], out.sample_rate, wav_path, mp4_path,
                       None if clip is None else clip_info.duration)  # fmt: skip
    except (ValueError, FileNotFoundError, RuntimeError, OSError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    print(f"wrote {wav_path}\nwrote {mp4_path}")
    return 0


def _subtitles(args: argparse.Namespace, transcript: str | None) -> list | None:
    """The segments of --transcript-file (None without one)."""
    if args.transcript_file is None:
        return None
    if transcript is not None:
        raise ValueError("--transcript and --transcript-file: give one of them")
    from .longform import read_subtitles

    return read_subtitles(args.transcript_file, "--transcript-file")


def _fits_windows(window: float) -> bool:
    from .longform import MIN_WINDOW_SECONDS

    return window >= 2 * MIN_WINDOW_SECONDS


def _plan_long_form(args, clip_info, window: float, transcript, task: str, windowed: bool, options: dict) -> dict:
    """Check a long video's plan before the model loads (the windows fit the segments, the described speakers
    speak); return --speaker-descriptions as a dict."""
    from .longform import (
        DEFAULT_OVERLAP_SECONDS,
        WORDS_PER_SECOND,
        place_segments,
        plan_windows,
        speaker_key,
        to_segments,
    )

    descriptions = {}
    for item in args.speaker_descriptions:
        name, equals, text = item.partition("=")
        if not equals or not name.strip() or not text.strip():
            raise ValueError(f'--speaker-descriptions {item!r}: give NAME="a description", e.g. Anna="a woman"')
        descriptions[name.strip()] = text.strip()
    chosen = [f"--{k.replace('_', '-')}" for k, v in options.items() if v not in (None, 1)]
    chosen += ["--speaker-descriptions"] if descriptions else []
    chosen += [] if isinstance(transcript, str | None) else ["--transcript-file"]
    long = clip_info.duration > window + 1 / clip_info.fps + 1e-6 or not isinstance(transcript, str | None)
    if not windowed:
        if chosen:
            raise ValueError(f"{chosen[0]}: long-video options need the video's frames (leave out --clip-features)")
        return descriptions
    if not (long or chosen):
        return descriptions
    if args.feature_cache is not None:
        raise ValueError("--feature-cache: not used for videos longer than the model's window; leave it out")
    max_window = window if args.max_window_seconds is None else args.max_window_seconds
    if max_window > window:
        raise ValueError(f"--max-window-seconds {max_window:g}: the model generates {window:g} s at a time")
    overlap = DEFAULT_OVERLAP_SECONDS if args.overlap_seconds is None else args.overlap_seconds
    rate = WORDS_PER_SECOND if args.words_per_second is None else args.words_per_second
    if not rate > 0:
        raise ValueError(f"--words-per-second must be positive, got {args.words_per_second:g}")
    segments = [] if task == "v2a" else place_segments(to_segments(transcript), clip_info.duration, rate)
    try:
        plan_windows(clip_info.duration, segments, max_window, overlap)
    except ValueError as error:
        flags = {"`max_window_seconds`": "--max-window-seconds", "`overlap_seconds`": "--overlap-seconds"}
        message = str(error)
        for name, flag in flags.items():
            message = message.replace(name, flag)
        raise ValueError(f"VIDEO: {message}") from None
    speakers = {speaker_key(s) for s in segments}
    unknown = sorted(k for k in descriptions if k not in speakers)
    if unknown:
        raise ValueError(f"--speaker-descriptions: {', '.join(unknown)} speak(s) no segment of the transcript")
    return descriptions


def _ref_entries(ref, base) -> list:
    """A row's `ref_wav` as a list of paths / (path, start_s, end_s), resolved like the row's other paths."""
    from .requests import _is_ref_entry, resolve_path

    def resolve(entry):
        if isinstance(entry, str):
            return str(resolve_path(entry, base, "ref_wav"))
        return (str(resolve_path(entry[0], base, "ref_wav")), entry[1], entry[2])

    return [resolve(e) for e in ([ref] if isinstance(ref, str) or _is_ref_entry(ref) else ref)]


def _feature_source(value, video_path: str):
    """(kind, path-or-value, ranges) of a row's clip/sync feature: 'npy', 'video' (extract online from the video the
    released way, `feature` defaulting to the video's own path), or (None, None, None) when absent."""
    from pathlib import Path

    from .requests import VIDEO_SUFFIXES

    if value is None or value == "":
        return None, None, None
    path, ranges = (value, None) if not isinstance(value, list) or len(value) != 2 else (value[0], value[1])
    if isinstance(path, str) and (path == video_path or Path(path).suffix.lower() in VIDEO_SUFFIXES):
        return "video", path, ranges
    return "npy", value, None


def _plan_row(line: str, number: int, base, out_dir, info, args, seen: dict, done: dict, result: dict) -> dict:
    """Check one request line without the model; fill `result` (id, task) as it goes. Raises on a bad row.

    `seen`: output names so far (name -> line); `done`: rows an earlier run completed (--resume), not checked again.
    """
    import json

    from .requests import (
        CLIP_RATE,
        SYNC_RATE,
        check_duration,
        check_features,
        check_reference_audio,
        check_video,
        output_name,
        resolve_path,
        row_duration,
        validate_request,
    )
    from .transcript import is_no_sound_prompt, is_no_transcript

    try:
        row = json.loads(line)
    except json.JSONDecodeError as error:
        raise ValueError(f"not valid JSON ({error.msg} at column {error.colno})") from None
    if isinstance(row, dict) and "id" in row:
        result["id"] = row["id"]
    task = validate_request(row, row.get("task"))
    name = output_name(row, number)
    result.update(id=name, task=task)
    if name in seen:
        raise ValueError(f"line {seen[name]} has the same id {name!r}: ids name the outputs, so they must be unique")
    seen[name] = number
    plan = {"name": name, "task": task, "warnings": [], "masks": {}}
    if name in done:
        return plan
    plan["wav"], plan["mp4"] = out_dir / f"{name}.wav", out_dir / f"{name}.dubbed.mp4"
    if (plan["wav"].exists() or plan["mp4"].exists()) and not args.overwrite:
        raise ValueError(f"{plan['wav'].name} exists in {out_dir}; pass --overwrite to replace it (or --resume to keep "
                         "the rows results.jsonl has as done)")  # fmt: skip
    feature = row.get("feature") or {}
    if not isinstance(feature, dict):
        raise ValueError(f"`feature` must be an object {{clip, sync}}, got {feature!r}")
    sources = {kind: _feature_source(row.get(f"{kind}_feature") or feature.get(kind), row["video_path"])
               for kind in ("clip", "sync")}  # fmt: skip
    npy = [kind for kind, (source, _, _) in sources.items() if source == "npy"]
    if len(npy) == 1:
        raise ValueError(f"the row gives a .npy {npy[0]}_feature but no .npy for the other: give both, or neither "
                         "to encode the video")  # fmt: skip
    has_transcript = not is_no_transcript(row.get("trans_cap"))
    has_prompt = not is_no_sound_prompt(row.get("text_prompt"))
    _check_encoders(info, has_transcript, has_prompt, not npy, "")
    plan["clip"] = plan["sync"] = None
    if npy:
        plan["clip"] = check_features(sources["clip"][1], base, CLIP_RATE, info.clip_embed_dim, "clip_feature", "CLIP")
        plan["sync"] = check_features(
            sources["sync"][1], base, SYNC_RATE, info.sync_embed_dim, "sync_feature", "Synchformer"
        )
    else:
        plan["masks"] = {kind: ranges for kind, (_, _, ranges) in sources.items() if ranges}
    try:
        plan["video"] = resolve_path(row["video_path"], base, "video_path")
    except FileNotFoundError:
        if not npy:
            raise
        plan["video"] = None  # features alone: the wav, but no dubbed copy
    clip_info = check_video(plan["video"], "video_path") if plan["video"] is not None else None
    if plan["video"] is not None:  # the dubbed copy's container, from the video, before the model loads
        from .media import choose_dub_container

        plan["mp4"] = plan["mp4"].with_suffix(f".{choose_dub_container(plan['video'], args.container)}")
        if plan["mp4"].exists() and not args.overwrite:
            raise ValueError(f"{plan['mp4'].name} exists in {out_dir}; pass --overwrite to replace it")
    duration = row_duration(row)
    plan["duration"] = duration if duration is not None or npy else None  # None: the pipeline reads the video's
    measured = duration if duration is not None else clip_info.duration if clip_info else info.window_seconds
    if measured is not None:
        fps = clip_info.fps if clip_info else 25.0
        check_duration(measured, fps, info.window_seconds, "dur" if duration is not None else "video_path", not npy)
    for kind in ("clip", "sync") if npy and measured is not None else ():
        if abs(plan[kind].seconds - measured) > 0.5:
            plan["warnings"].append(f"{kind}_feature: {plan[kind].path} covers {plan[kind].seconds:.2f} s of a "
                                    f"{measured:.2f} s clip")  # fmt: skip
    plan["reference"] = None
    ref = row.get("ref_wav")
    if ref:
        used, warnings = check_reference_audio(_ref_entries(ref, base), "ref_wav")
        plan["warnings"] += warnings
        single = isinstance(ref, str) or (len(used) == 1 and task == "v2s")
        plan["reference"] = used[0] if single else used
    plan["transcript"] = row["trans_cap"] if has_transcript else None
    plan["prompt"] = row["text_prompt"] if has_prompt else None
    return plan


def _done_rows(results_path) -> dict:
    """The rows an earlier run of this --out completed: name -> its results.jsonl record (with its outputs there)."""
    import json

    done = {}
    if not results_path.is_file():
        return done
    for line in results_path.read_text().splitlines():
        try:
            record = json.loads(line)
        except json.JSONDecodeError:  # a line cut short by a killed run
            continue
        if record.get("status") == "ok" and (results_path.parent / record.get("wav", "")).is_file():
            done[str(record["id"])] = record
    return done


def _feature_options(args: argparse.Namespace, prefix: str = "feature_") -> dict:
    """--feature-batch-size / --feature-cache as keyword arguments of the pipeline (`prefix=""`: of encode_video)."""
    return {f"{prefix}batch_size": args.feature_batch_size, "feature_cache": args.feature_cache}


def _run_row(pipe, plan: dict, args) -> dict:
    """Dub one planned row; its outputs are written both or neither."""
    import torch

    clip_embeds = sync_embeds = None
    if plan["clip"] is not None:
        clip_embeds, sync_embeds = [plan["clip"].load()], [plan["sync"].load()]
    elif plan["masks"]:  # released `[video, ranges]`: encode the frames, then mask those ranges
        from .models.transformer_cinedub import zero_time_ranges
        from .requests import snap_mask_ranges

        clip_embeds, sync_embeds = pipe.encode_video(
            [str(plan["video"])], pipe._execution_device, crop=args.crop, **_feature_options(args, prefix="")
        )
        for kind, embeds, rate in (("clip", clip_embeds, 8), ("sync", sync_embeds, 24)):
            if kind in plan["masks"]:
                embeds[0] = zero_time_ranges(embeds[0], snap_mask_ranges(plan["masks"][kind]), rate)
    with _quiet_warnings(args.model):
        out = pipe(
            video=None if clip_embeds is not None else str(plan["video"]), clip_embeds=clip_embeds,
            sync_embeds=sync_embeds, transcript=plan["transcript"], audio_prompt=plan["prompt"],
            reference_audio=plan["reference"], task=plan["task"], duration=plan["duration"],
            num_inference_steps=args.steps, guidance_scale=args.guidance, crop=args.crop,
            generator=torch.Generator().manual_seed(args.seed), **_feature_options(args),
        )  # fmt: skip
    _write_outputs(plan["video"], out.audios[0][0], out.sample_rate, plan["wav"], plan["mp4"], plan["duration"])
    result = {"status": "ok", "wav": plan["wav"].name}
    if plan["video"] is not None:
        result["mp4"] = plan["mp4"].name
    return result


def _batch(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from tqdm.auto import tqdm

    from ._files import check_writable_folder, write_atomic
    from .requests import model_info

    # 1. The run as a whole: requests file, --out, model, device
    requests, out_dir = Path(args.requests), Path(args.out)
    results_path = out_dir / "results.jsonl"
    if args.resume and args.overwrite:
        print("error: --resume keeps the rows done, --overwrite redoes them: pass one of the two", file=sys.stderr)
        return 2
    try:
        if not requests.is_file():
            raise FileNotFoundError(f"REQUESTS: no such file: {requests}")
        try:
            lines = requests.read_text().splitlines()
        except UnicodeDecodeError:
            raise ValueError(f"REQUESTS: {requests} is not a UTF-8 text file") from None
        if out_dir.exists() and not out_dir.is_dir():
            raise ValueError(f"--out: {out_dir} exists and is not a folder")
        check_writable_folder(out_dir, "--out")
        if args.feature_cache is not None:
            check_writable_folder(Path(args.feature_cache), "--feature-cache")
        if results_path.exists() and not (args.overwrite or args.resume):
            raise ValueError(f"{results_path} exists from an earlier run; pass --resume to continue it or "
                             "--overwrite to start again")  # fmt: skip
        info = model_info(args.model)
        loras = _loras(args)
        check_device(args.device)
    except (ValueError, FileNotFoundError, OSError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1

    # 2. Every row, before the model loads
    done = _done_rows(results_path) if args.resume else {}
    base, seen, entries, skipped = requests.parent, {}, [], 0
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        result = {"line": number}
        try:
            plan = _plan_row(line, number, base, out_dir, info, args, seen, done, result)
        except Exception as error:  # noqa: BLE001 - a bad row is reported and skipped
            message = (
                str(error) if isinstance(error, ValueError | FileNotFoundError) else f"{type(error).__name__}: {error}"
            )
            result.update(status="error", error=message)
            print(f"error: {_row_label(result)}: {message}", file=sys.stderr)
            entries.append((result, None))
            continue
        if plan["name"] in done:
            skipped += 1
            continue
        for warning in plan["warnings"]:
            print(f"warning: {_row_label(result)}: {warning}", file=sys.stderr)
        if plan["warnings"]:
            result["warnings"] = plan["warnings"]
        entries.append((result, plan))
    runnable = sum(plan is not None for _, plan in entries)

    # 3. The model, then the rows in order; results.jsonl grows a line per row
    pipe = None
    if runnable:
        try:
            pipe = load_pipeline(args.model, args.device, args.dtype, loras)
        except (ValueError, FileNotFoundError, RuntimeError, OSError) as error:
            print(f"error: {error}", file=sys.stderr)
            return 1
        pipe.set_progress_bar_config(disable=True)
    out_dir.mkdir(parents=True, exist_ok=True)
    kept = "".join(json.dumps(record) + "\n" for record in done.values())
    write_atomic(results_path, lambda tmp: tmp.write_text(kept))  # --resume keeps the rows done, --overwrite none
    failed = dubbed = 0
    try:
        with (
            open(results_path, "a") as results,
            tqdm(total=runnable, desc="rows", unit="row", disable=not runnable) as bar,
        ):
            for result, plan in entries:
                if plan is not None:
                    try:
                        result.update(_run_row(pipe, plan, args))
                        dubbed += 1
                    except Exception as error:  # noqa: BLE001 - a failing row is reported and the others still run
                        result.update(status="error", error=f"{type(error).__name__}: {error}")
                        tqdm.write(f"error: {_row_label(result)}: {result['error']}", file=sys.stderr)
                    bar.update()
                failed += result["status"] != "ok"
                results.write(json.dumps(result) + "\n")
                results.flush()
    except KeyboardInterrupt:
        print(f"\ninterrupted: {dubbed} of {runnable} rows dubbed this run; results in {results_path} (rerun with "
              "--resume to go on)", file=sys.stderr)  # fmt: skip
        return 130
    total = len(entries) + skipped
    before = f" ({skipped} done before)" if skipped else ""
    print(f"{dubbed + skipped} of {total} rows dubbed{before}; results in {results_path}")
    return 0 if not failed else 2


def _lora_fuse(args: argparse.Namespace) -> int:
    from pathlib import Path

    from ._files import check_output_folder
    from .requests import model_info

    try:
        check_output_folder(Path(args.out), args.overwrite, flag="OUT")
        try:
            model_info(args.base)
        except (ValueError, FileNotFoundError) as error:
            raise type(error)(str(error).replace("--model", "BASE", 1)) from None
        from .loaders import parse_lora_spec, save_fused_pipeline

        loras = [parse_lora_spec(text, "LORA") for text in args.loras]
        import torch

        pipe = load_pipeline(args.base, "cpu", "float32")  # fused in float32, then cast
        save_fused_pipeline(pipe, loras, Path(args.out), args.base, getattr(torch, args.dtype))
    except (ValueError, FileNotFoundError, RuntimeError, OSError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    print(f"wrote {args.out} ({len(loras)} LoRA fused)")
    return 0


def _row_label(result: dict) -> str:
    return f"line {result['line']}" + (f" (id {result['id']})" if result.get("id") is not None else "")


def _range(text: str, name: str, kind=float) -> tuple:
    try:
        parts = [kind(x) for x in text.split("-")]
    except ValueError:
        parts = []
    if len(parts) not in (1, 2):
        raise ValueError(f"--{name} must be a number or MIN-MAX, got {text!r}")
    return (parts[0], parts[-1])


def _synth(args: argparse.Namespace) -> int:
    import time

    from tqdm.auto import tqdm

    tqdm.monitor_interval = 0  # no monitor thread: speech synthesis forks, which wants a single-threaded process

    from .synthetic import SynthOptions, generate_corpus

    try:
        width, height = (int(x) for x in args.size.lower().split("x"))
    except ValueError:
        print(f"error: --size must look like 384x216, got {args.size!r}", file=sys.stderr)
        return 1
    try:
        options = SynthOptions(
            speakers=_range(args.speakers, "speakers", int),
            duration=_range(args.duration, "duration"),
            sfx=args.sfx,
            cuts=args.cuts,
            ambience=args.ambience,
            fps=args.fps,
            size=(width, height),
            test_fraction=args.test_fraction,
            speech_to_effects_db=_range(args.speech_to_effects_db, "speech-to-effects-db"),
            tasks=tuple(t.strip() for t in args.tasks.split(",") if t.strip()),
        )
        from pathlib import Path

        from ._files import check_output_folder

        if args.clips < 1:
            raise ValueError(f"--clips must be at least 1, got {args.clips}")
        check_output_folder(Path(args.out), args.overwrite, flag="--out")  # before the progress bar starts
        start = time.perf_counter()
        with tqdm(total=args.clips, desc="clips", unit="clip") as bar:
            manifest = generate_corpus(
                args.out, args.clips, seed=args.seed, options=options, workers=args.workers,
                overwrite=args.overwrite, progress=bar.update,
            )  # fmt: skip
    except (ValueError, RuntimeError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    print(f"wrote {args.clips} clips and {manifest} in {time.perf_counter() - start:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
