"""`cinedub lora fuse BASE LORA... OUT`: merge LoRA adapters into a plain pipeline folder."""

from __future__ import annotations

import argparse
import sys


def register(commands) -> None:
    """Add `lora` (and its `fuse`) to the `cinedub` subcommand parsers."""
    lora = commands.add_parser("lora", help="LoRA adapters: `lora fuse` merges them into a plain pipeline folder")
    fuse = lora.add_subparsers(dest="lora_command", metavar="COMMAND", required=True).add_parser(
        "fuse",
        help="fuse LoRA adapters into a pipeline and save it (no adapter attached)",
        description="Load BASE, load each LORA with its weight, fuse them into the transformer, unload the adapters "
        "and save the plain pipeline (with a model card) to OUT, renamed into place whole.",
    )
    fuse.add_argument(
        "base", metavar="BASE", help="the pipeline: converted folder, hub repo id, 'synth-tiny' or 'tiny-random'"
    )
    fuse.add_argument("loras", nargs="+", metavar="LORA", help="PATH[:WEIGHT] of an adapter (default weight 1)")
    fuse.add_argument("out", metavar="OUT", help="output folder (must be empty unless --overwrite)")
    fuse.add_argument(
        "--dtype",
        default="float32",
        choices=["float32", "bfloat16", "float16"],
        help="transformer dtype of the fused folder",
    )
    fuse.add_argument("--overwrite", action="store_true", help="replace a non-empty OUT")
    fuse.set_defaults(func=run_fuse)


def run_fuse(args: argparse.Namespace) -> int:
    """`cinedub lora fuse`: BASE with each LORA fused in, saved as a plain pipeline folder."""
    from pathlib import Path

    from .._files import check_output_folder
    from ..validation import model_info

    try:
        check_output_folder(Path(args.out), args.overwrite, flag="OUT")
        try:
            model_info(args.base)
        except (ValueError, FileNotFoundError) as error:
            raise type(error)(str(error).replace("--model", "BASE", 1)) from None
        from ..loaders import parse_lora_spec, save_fused_pipeline

        loras = [parse_lora_spec(text, "LORA") for text in args.loras]
        import torch

        from ..pipelines.loading import load_pipeline

        pipe = load_pipeline(args.base, "cpu", "float32")  # fused in float32, then cast
        save_fused_pipeline(pipe, loras, Path(args.out), args.base, getattr(torch, args.dtype))
    except (ValueError, FileNotFoundError, RuntimeError, OSError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    print(f"wrote {args.out} ({len(loras)} LoRA fused)")
    return 0
