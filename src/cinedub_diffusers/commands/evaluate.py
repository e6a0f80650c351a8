"""`cinedub evaluate`: every check (folders, manifest, metrics, backends, output paths) runs before a model loads."""

from __future__ import annotations

import argparse
import sys

from ..evaluation import METRICS
from ..utils.import_utils import MissingExtraError, install_hint, require_extra

EXIT_CODES = (
    "exit status: 0 report written; 1 bad input or a failed run (an `error:` line says which argument and what to "
    "do); 2 bad command line (usage)"
)
INSTALL_HINT = install_hint("jiwer", "eval")


def register(commands) -> None:
    """Add `evaluate` to the `cinedub` subcommand parsers."""
    parser = commands.add_parser(
        "evaluate",
        help="score generated wavs against a manifest's truth (WER, cpWER, similarity, MCD, sync proxies, ...)",
        description="Score DIR/<id>.wav against the truth in a JSONL manifest (the released GT schema, or "
        "CineDub-Synth's manifest.jsonl): writes report.json, prints a table, optionally draws a PNG. Generated "
        "audio is cut to the truth's duration; rows without a generated file are listed as missing. Metrics whose "
        "model is not given or not shipped (Desync, LSE, UTMOS; KL/FD/IS without --audio-model) are listed under "
        "not_computed, never estimated.",
        epilog=EXIT_CODES,
    )
    parser.add_argument("--generated", required=True, metavar="DIR", help="folder of generated <id>.wav")
    parser.add_argument(
        "--manifest", required=True, metavar="M.jsonl", help="truth rows (relative paths from its folder)"
    )
    parser.add_argument(
        "--metrics",
        default=",".join(METRICS),
        help=f"comma-separated, from {','.join(METRICS)} (default: all)",
    )
    parser.add_argument(
        "--asr",
        default="pocketsphinx",
        help="pocketsphinx (bundled English model), pocketsphinx:cinedub-synth (CineDub-Synth's grammar), "
        "pocketsphinx:FILE.jsgf, whisper:PATH (a local Whisper folder), or none",
    )
    parser.add_argument(
        "--speaker-encoder", default="resemblyzer", help="resemblyzer (offline), wavlm:PATH (a local WavLM-SV), or none"
    )
    parser.add_argument("--audio-model", metavar="PATH", help="local audio-classification folder for KL / FD / IS")
    parser.add_argument("--device", default="cpu", help="torch device for the Whisper / WavLM / audio models")
    parser.add_argument("--out", metavar="report.json", help="report path (default: DIR/report.json)")
    parser.add_argument("--plot", metavar="report.png", help="also draw the per-clip distributions and one clip")
    parser.set_defaults(func=run)


def _check_output(path, flag: str) -> None:
    from pathlib import Path

    from .._files import check_writable_folder

    if Path(path).is_dir():
        raise ValueError(f"{flag} {path} is a folder; give a file name")
    check_writable_folder(Path(path).absolute().parent, flag)


def run(args: argparse.Namespace) -> int:
    """`cinedub evaluate`: check everything first, then score and write the report."""
    from pathlib import Path

    try:
        require_extra("eval", why="cinedub evaluate")
        from ..evaluation.asr import check_recogniser_spec
        from ..evaluation.report import read_manifest
        from ..evaluation.speaker import check_speaker_spec

        metrics = tuple(m.strip() for m in args.metrics.split(",") if m.strip())
        unknown = [m for m in metrics if m not in METRICS]
        if unknown or not metrics:
            raise ValueError(
                f"--metrics: unknown {', '.join(unknown) or '(none given)'}; choose from {', '.join(METRICS)}"
            )
        generated = Path(args.generated)
        if not generated.is_dir():
            raise FileNotFoundError(f"--generated: no such folder: {generated}")
        rows = read_manifest(args.manifest)
        if not any((generated / f"{row['id']}.wav").is_file() for row in rows):
            raise ValueError(
                f"--generated {generated}: no <id>.wav for any of the {len(rows)} manifest ids (e.g. "
                f"{rows[0]['id']}.wav)"
            )
        if args.asr != "none":
            check_recogniser_spec(args.asr)
        if args.speaker_encoder != "none":
            check_speaker_spec(args.speaker_encoder)
        if args.audio_model and not (Path(args.audio_model) / "config.json").is_file():
            raise FileNotFoundError(f"--audio-model {args.audio_model}: no config.json there; give a local folder")
        out = Path(args.out) if args.out else generated / "report.json"
        _check_output(out, "--out")
        if args.plot:
            _check_output(args.plot, "--plot")
        if args.device != "cpu":
            from ..utils.torch_utils import check_device

            check_device(args.device)
        return _run(args, metrics, out)
    except MissingExtraError as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    except ImportError as error:  # an installed package that fails to import
        print(
            f"error: {error.name or error} does not import ({error}): reinstall it with {INSTALL_HINT}", file=sys.stderr
        )
        return 1
    except (ValueError, FileNotFoundError, RuntimeError, OSError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1


def _run(args: argparse.Namespace, metrics: tuple, out) -> int:
    import json

    from tqdm.auto import tqdm

    from .._files import write_atomic
    from ..evaluation.asr import load_recogniser
    from ..evaluation.report import evaluate, format_table, plot_report
    from ..evaluation.speaker import load_speaker_encoder

    needs_asr = {"wer", "cpwer"} & set(metrics)
    needs_speaker = {"sim", "cpwer"} & set(metrics)
    recogniser = load_recogniser(args.asr, args.device) if needs_asr and args.asr != "none" else None
    encoder = (
        load_speaker_encoder(args.speaker_encoder, args.device)
        if needs_speaker and args.speaker_encoder != "none"
        else None
    )
    audio_model = None
    if "dist" in metrics and args.audio_model:
        from ..evaluation.distribution import AudioClassifier

        audio_model = AudioClassifier(args.audio_model, args.device)
    from ..evaluation.report import read_manifest

    total = len(read_manifest(args.manifest))
    with tqdm(total=total, desc="clips", unit="clip", file=sys.stderr) as bar:
        report = evaluate(args.generated, args.manifest, metrics, recogniser, encoder, audio_model, bar.update)
    write_atomic(out, lambda tmp: tmp.write_text(json.dumps(report, indent=1) + "\n"))
    print(format_table(report))
    print(f"wrote {out}")
    if args.plot:
        from pathlib import Path

        write_atomic(Path(args.plot), lambda tmp: plot_report(report, tmp, args.manifest))
        print(f"wrote {args.plot}")
    return 0
