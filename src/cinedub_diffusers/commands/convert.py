"""`cinedub convert`: the released stable-audio-tools checkpoint -> a diffusers `CineDubPipeline` folder.

The same command line is `conversion/convert_cinedub_to_diffusers.py` (`main`). The converter names each argument at
fault; here it is named by its flag. A bad input is one `error:` line and exit status 1.
"""

from __future__ import annotations

import argparse

DESCRIPTION = (
    "Convert the released CineDub stable-audio-tools checkpoint into a diffusers folder (transformer, VAE, "
    "scheduler, optional text encoders, model card)."
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The converter's flags (torch is not imported: `cinedub --help` stays fast)."""
    parser.add_argument(
        "--checkpoint", required=True, help="Lightning .ckpt (loaded without running code) or .safetensors"
    )
    parser.add_argument("--output", required=True, help="folder to write (must be empty unless --overwrite)")
    parser.add_argument("--model-config", required=True, help="the released model_config.json")
    parser.add_argument("--use-ema", action="store_true", help="take the EMA DiT tower (the released scripts do not)")
    parser.add_argument("--text-encoder", help="T5Gemma folder or hub id for the transcript, saved alongside")
    parser.add_argument("--audio-text-encoder", help="flan-t5 folder or hub id for the sound prompt, saved alongside")
    parser.add_argument("--image-encoder", help="open_clip DFN5B ViT-H/14-384 checkpoint, or a converted CLIP folder")
    parser.add_argument(
        "--video-encoder", help="synchformer_state_dict.pth, or a converted SynchformerVisionModel folder"
    )
    parser.add_argument("--dtype", default="float32", choices=("float32", "bfloat16"), help="transformer weights dtype")
    parser.add_argument("--overwrite", action="store_true", help="replace a non-empty output folder")


def register(commands) -> None:
    """Add `convert` to the `cinedub` subcommand parsers."""
    parser = commands.add_parser(
        "convert",
        help="convert the released stable-audio-tools checkpoint into a diffusers folder",
        description=DESCRIPTION,
    )
    add_arguments(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Convert; returns the exit status."""
    from ..conversion import ConversionError, convert
    from ..conversion.cli import fail

    options = {k: v for k, v in vars(args).items() if k not in ("command", "func")}
    try:
        out = convert(**options)
    except ConversionError as error:
        return fail(error)
    print(f"wrote {out}")
    return 0


def main(argv: list[str] | None = None, prog: str = "convert_cinedub_to_diffusers") -> int:
    """`conversion/convert_cinedub_to_diffusers.py`: the same command on its own; returns the exit status."""
    parser = argparse.ArgumentParser(prog=prog, description=DESCRIPTION)
    add_arguments(parser)
    return run(parser.parse_args(argv))
