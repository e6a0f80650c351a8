"""`cinedub synth --out DIR --clips N`: the procedural CineDub-Synth corpus, with exact ground truth."""

from __future__ import annotations

import argparse
import sys


def register(commands) -> None:
    """Add `synth` to the `cinedub` subcommand parsers."""
    parser = commands.add_parser(
        "synth",
        help="generate CineDub-Synth, a procedural dialogue + sound-effect corpus with exact ground truth",
        description="Generate CineDub-Synth clips: drawn characters speaking (espeak-ng) with moving mouths, props "
        "whose sounds have exact onsets, and a manifest.jsonl in the released inference schema plus ground truth.",
    )
    parser.add_argument("--out", required=True, help="output folder (must be empty unless --overwrite)")
    parser.add_argument("--clips", type=int, required=True, help="number of clips")
    parser.add_argument("--seed", type=int, default=0, help="corpus seed: the same seed gives the same bytes")
    parser.add_argument("--speakers", default="1-3", help="speakers per speech clip, N or MIN-MAX within 1-3")
    parser.add_argument("--duration", default="2-10", help="clip length in seconds, S or MIN-MAX")
    parser.add_argument(
        "--sfx",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="include sound-effect clips (v2a, v2sa); --no-sfx makes speech-only (v2s) clips",
    )
    parser.add_argument(
        "--cuts",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="shot cuts between wide shots, two-shots and close-ups (off-screen speakers)",
    )
    parser.add_argument(
        "--ambience", action=argparse.BooleanOptionalAction, default=True, help="a quiet room hum under the effects"
    )
    parser.add_argument("--tasks", default="v2s,v2a,v2sa", help="comma-separated tasks to draw from")
    parser.add_argument(
        "--voices",
        default=None,
        help="comma-separated espeak-ng voices to cast from (default: the --version's cast: version 3's ten, "
        "version 2's five that synth-tiny was trained on: en-us, en+f3, en-us+m3, en-gb-x-rp, en-us+f4); "
        "en+grandma and en+klatt are voices no default cast has",
    )
    parser.add_argument(
        "--version",
        type=int,
        default=None,
        help="the corpus version to draw (default: the newest, 3: ten voices, each character with its own pitch and "
        "rate, described by gender; 2: five voices, each named by its description, as synth-tiny was trained on)",
    )
    parser.add_argument("--fps", type=int, default=25, help="video frame rate")
    parser.add_argument("--size", default="384x216", help="frame size WxH (even numbers)")
    parser.add_argument(
        "--speech-to-effects-db",
        default="0-12",
        help="speech-to-effects energy ratio in dB for clips with both, DB or MIN-MAX",
    )
    parser.add_argument("--test-fraction", type=float, default=0.2, help="share of clips in the test split")
    parser.add_argument("--workers", type=int, default=None, help="worker processes (default: one per core)")
    parser.add_argument("--overwrite", action="store_true", help="replace a non-empty --out folder")
    parser.set_defaults(func=run)


def _range(text: str, name: str, kind=float) -> tuple:
    try:
        parts = [kind(x) for x in text.split("-")]
    except ValueError:
        parts = []
    if len(parts) not in (1, 2):
        raise ValueError(f"--{name} must be a number or MIN-MAX, got {text!r}")
    return (parts[0], parts[-1])


def run(args: argparse.Namespace) -> int:
    """`cinedub synth`: write a CineDub-Synth corpus and its manifest."""
    import time

    from tqdm.auto import tqdm

    tqdm.monitor_interval = 0  # no monitor thread: speech synthesis forks, which wants a single-threaded process

    from ..synthetic import CORPUS_VERSION, SynthOptions, generate_corpus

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
            voices=tuple(v.strip() for v in args.voices.split(",") if v.strip()) if args.voices else None,
            version=CORPUS_VERSION if args.version is None else args.version,
        )
        from pathlib import Path

        from .._files import check_output_folder

        if args.clips < 1:
            raise ValueError(f"--clips must be at least 1, got {args.clips}")
        check_output_folder(Path(args.out), args.overwrite, flag="--out")  # before the progress bar starts
        start = time.perf_counter()
        with tqdm(total=args.clips, desc="clips", unit="clip") as bar:
            manifest = generate_corpus(
                args.out,
                args.clips,
                seed=args.seed,
                options=options,
                workers=args.workers,
                overwrite=args.overwrite,
                progress=bar.update,
            )
    except (ValueError, RuntimeError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    elapsed = time.perf_counter() - start
    print(f"wrote {args.clips} clips (corpus version {options.version}) and {manifest} in {elapsed:.1f} s")
    return 0
