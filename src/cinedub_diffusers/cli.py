"""The `cinedub` command. Heavy libraries are imported only inside the subcommand that needs them."""

from __future__ import annotations

import argparse
import sys


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(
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
        "from a caption, or both) and mux it into a copy of the video. The input is never modified.",
    )
    dub.add_argument("video", help="the clip to dub (at most the model's 10 s window)")
    dub.add_argument("--transcript", help="semantic-bundled transcript, e.g. 'A man says: <S>Hi.<E>', or @FILE")
    dub.add_argument("--sound-prompt", help="caption of the sound effects, or @FILE")
    dub.add_argument("--reference-audio", help="voice(s) to clone: A.wav or A.wav,B.wav (packed into 3 s)")
    dub.add_argument("--task", choices=["v2a", "v2s", "v2sa"], help="default: inferred from what is given")
    dub.add_argument(
        "--model",
        default="tiny-random",
        help="converted folder, hub repo id, or 'tiny-random' (random weights: noise, for smoke tests)",
    )
    dub.add_argument("--steps", type=int, default=100, help="denoising steps (default 100, as the released demo)")
    dub.add_argument("--guidance", type=float, help="CFG scale (default: 2.5 for v2a, 7.0 with speech)")
    dub.add_argument("--seed", type=int, default=0, help="random seed")
    dub.add_argument("--device", default="cpu", help="torch device, e.g. cuda")
    dub.add_argument("--dtype", default="float32", choices=["float32", "bfloat16", "float16"], help="transformer dtype")
    dub.add_argument("--crop", default="center_crop", choices=["center_crop", "pad"], help="Synchformer framing")
    dub.add_argument("--out", help="output folder (default: the video's folder)")
    dub.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    batch = commands.add_parser(
        "batch",
        help="dub every row of a released-format REQUESTS.jsonl, with a results.jsonl of statuses",
        description="Rows use the released inference schema unchanged: video_path, trans_cap ('none_speech' or a "
        "<S>...<E> transcript), text_prompt ('clean speech' or a caption), optional ref_wav (path, [paths] or "
        "[[path, start_s, end_s]]), id, dur, task, clip_feature / sync_feature (.npy, optionally [path, ranges]). "
        "A bad row is reported in results.jsonl and skipped; the others still run.",
    )
    batch.add_argument("requests", help="REQUESTS.jsonl (relative paths are resolved from its folder)")
    batch.add_argument("--out", required=True, help="output folder: <id>.wav, <id>.dubbed.mp4, results.jsonl")
    for flag in ("--model", "--steps", "--guidance", "--seed", "--device", "--dtype", "--crop"):
        action = next(a for a in dub._actions if flag in a.option_strings)
        batch.add_argument(flag, default=action.default, type=action.type, choices=action.choices, help=action.help)
    batch.add_argument("--overwrite", action="store_true", help="replace existing outputs")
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


def load_pipeline(model: str, device: str = "cpu", dtype: str = "float32"):
    """A converted folder, a hub repo id (downloaded with huggingface_hub), or "tiny-random".

    On a GPU the text encoders load as released (T5Gemma in bfloat16, flan-T5 in float16); on the CPU everything but
    the transformer (`dtype`) stays float32.
    """
    from pathlib import Path

    import torch

    from .pipelines.pipeline_cinedub import CineDubPipeline

    if model == "tiny-random":
        from .testing import tiny_pipeline

        print(
            "note: --model tiny-random has random weights: the audio is noise (use a converted model)", file=sys.stderr
        )
        pipe = tiny_pipeline()
    else:
        if not Path(model).is_dir() and (model.count("/") != 1 or model.startswith((".", "/"))):
            raise FileNotFoundError(f"--model: no such folder: {model} (nor a hub repo id like org/name)")
        dtypes = {"transformer": getattr(torch, dtype), "default": torch.float32}
        if device.startswith("cuda"):
            dtypes.update(text_encoder=torch.bfloat16, audio_text_encoder=torch.float16)
        pipe = CineDubPipeline.from_pretrained(model, torch_dtype=dtypes)
    pipe.to(device)
    if model == "tiny-random" and dtype != "float32":
        pipe.transformer.to(getattr(torch, dtype))
    return pipe


def _dub(args: argparse.Namespace) -> int:
    from pathlib import Path

    try:
        video = Path(args.video)
        if not video.is_file():
            raise FileNotFoundError(f"VIDEO: no such file: {video}")
        out_dir = Path(args.out) if args.out else video.parent
        wav_path, mp4_path = out_dir / f"{video.stem}.wav", out_dir / f"{video.stem}.dubbed.mp4"
        for path in (wav_path, mp4_path):
            if path.resolve() == video.resolve():
                raise ValueError(f"--out: {path} is the input video; choose another --out")
            if path.exists() and not args.overwrite:
                raise ValueError(f"{path} exists; pass --overwrite to replace it")
        transcript = _text_argument(args.transcript, "transcript")
        sound_prompt = _text_argument(args.sound_prompt, "sound-prompt")
        references = [r for r in (args.reference_audio or "").split(",") if r]
        for reference in references:
            if not Path(reference).is_file():
                raise FileNotFoundError(f"--reference-audio: no such file: {reference}")
        reference_audio = None if not references else references[0] if len(references) == 1 else references

        import torch

        from .media import mux_audio, write_wav

        pipe = load_pipeline(args.model, args.device, args.dtype)
        out = pipe(
            video=str(video), transcript=transcript, audio_prompt=sound_prompt, reference_audio=reference_audio,
            task=args.task, num_inference_steps=args.steps, guidance_scale=args.guidance, crop=args.crop,
            generator=torch.Generator().manual_seed(args.seed),
        )  # fmt: skip
        audio = out.audios[0] if not isinstance(out.audios, list) else out.audios[0]
        out_dir.mkdir(parents=True, exist_ok=True)
        write_wav(wav_path, audio[0], out.sample_rate)
        mux_audio(video, audio[0], mp4_path, sample_rate=out.sample_rate)
    except (ValueError, FileNotFoundError, RuntimeError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    print(f"wrote {wav_path}\nwrote {mp4_path}")
    return 0


def _row_features(row: dict, base, key: str, rate: float):
    """A row's precomputed `.npy` feature, optionally `[path, [[start_s, end_s], ...]]` to mask (released snapping)."""
    import numpy as np
    import torch

    from .models.transformer_cinedub import zero_time_ranges
    from .requests import snap_mask_ranges

    value = row.get(key) or (row.get("feature") or {}).get(key.split("_")[0])
    if value is None:
        return None
    path, ranges = (value, None) if isinstance(value, str) else (value[0], value[1])
    features = torch.from_numpy(np.load(base / path)).float()
    return zero_time_ranges(features, snap_mask_ranges(ranges), rate) if ranges else features


def _batch(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    import torch

    from ._files import write_atomic
    from .media import mux_audio, write_wav
    from .requests import validate_request
    from .transcript import is_no_sound_prompt, is_no_transcript

    requests = Path(args.requests)
    if not requests.is_file():
        print(f"error: REQUESTS: no such file: {requests}", file=sys.stderr)
        return 1
    out_dir, base = Path(args.out), requests.parent
    results_path = out_dir / "results.jsonl"
    if results_path.exists() and not args.overwrite:
        print(f"error: {results_path} exists; pass --overwrite to replace it", file=sys.stderr)
        return 1
    try:
        pipe = load_pipeline(args.model, args.device, args.dtype)
    except (ValueError, FileNotFoundError, RuntimeError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    pipe.set_progress_bar_config(disable=True)
    out_dir.mkdir(parents=True, exist_ok=True)
    results = []
    for number, line in enumerate(requests.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        result = {"line": number}
        try:
            row = json.loads(line)
            task = validate_request(row, row.get("task"))
            video = base / row["video_path"]
            clip_id = str(row.get("id") or video.stem)
            result.update(id=clip_id, task=task)
            wav_path, mp4_path = out_dir / f"{clip_id}.wav", out_dir / f"{clip_id}.dubbed.mp4"
            if (wav_path.exists() or mp4_path.exists()) and not args.overwrite:
                raise ValueError(f"{wav_path.name} exists; pass --overwrite to replace it")
            clip, sync = _row_features(row, base, "clip_feature", 8), _row_features(row, base, "sync_feature", 24)
            ref = row.get("ref_wav")
            if isinstance(ref, str):
                ref = str(base / ref)
            elif isinstance(ref, list):
                ref = [str(base / r) if isinstance(r, str) else (str(base / r[0]), r[1], r[2]) for r in ref]
                ref = ref if len(ref) > 1 or task != "v2s" else ref[0]
            out = pipe(
                video=None if clip is not None and sync is not None else str(video),
                clip_embeds=None if clip is None or sync is None else [clip],
                sync_embeds=None if clip is None or sync is None else [sync],
                transcript=None if is_no_transcript(row.get("trans_cap")) else row["trans_cap"],
                audio_prompt=None if is_no_sound_prompt(row.get("text_prompt")) else row["text_prompt"],
                reference_audio=ref, task=task, duration=row.get("dur") or row.get("seconds_total"),
                num_inference_steps=args.steps, guidance_scale=args.guidance, crop=args.crop,
                generator=torch.Generator().manual_seed(args.seed),
            )  # fmt: skip
            audio = out.audios[0][0]
            write_wav(wav_path, audio, out.sample_rate)
            result.update(status="ok", wav=wav_path.name)
            if video.is_file():
                mux_audio(video, audio, mp4_path, sample_rate=out.sample_rate)
                result["mp4"] = mp4_path.name
        except Exception as error:  # noqa: BLE001 - a bad row is reported and skipped
            result.update(status="error", error=f"{type(error).__name__}: {error}")
            print(f"line {number}: {result['error']}", file=sys.stderr)
        results.append(result)
    write_atomic(results_path, lambda tmp: tmp.write_text("".join(json.dumps(r) + "\n" for r in results)))
    failed = sum(r["status"] != "ok" for r in results)
    print(f"{len(results) - failed} of {len(results)} rows dubbed; results in {results_path}")
    return 0 if not failed else 2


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
