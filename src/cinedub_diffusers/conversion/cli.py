# Copyright 2026 The cinedub-diffusers authors. Licensed under the Apache License, Version 2.0.
"""The tower converters' command lines (`conversion/convert_clip.py`, `conversion/convert_synchformer.py`): argparse
over the library, which names each argument at fault; here it is named by its flag. A bad input is one `error:` line
and exit status 1. (`cinedub convert` is `commands.convert`.)"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path

from .._files import check_output_folder, staged_folder
from ..utils.checkpoints import MAX_SHARD_SIZE, ConversionError, load_checkpoint
from .clip import convert_clip_state_dict
from .synchformer import convert_synchformer_state_dict


def _flag(argument: str) -> str:
    return "--" + argument.replace("_", "-")


def fail(error: ValueError) -> int:
    """Print a converter's error as one `error:` line naming the flag at fault; exit status 1."""
    message = error.naming(_flag) if isinstance(error, ConversionError) else str(error)
    print(f"error: {message}", flush=True)
    return 1


def _parser(prog: str, description: str, checkpoint: str) -> argparse.ArgumentParser:
    """A parser with the arguments every converter takes first: --checkpoint and --output."""
    parser = argparse.ArgumentParser(prog=prog, description=description)
    parser.add_argument("--checkpoint", required=True, help=checkpoint)
    parser.add_argument("--output", required=True, help="folder to write (must be empty unless --overwrite)")
    return parser


def _parse(parser: argparse.ArgumentParser, argv: list[str] | None) -> argparse.Namespace:
    """Parse, after adding the argument every converter takes last: --overwrite."""
    parser.add_argument("--overwrite", action="store_true", help="replace a non-empty output folder")
    return parser.parse_args(argv)


def _convert_tower(args: argparse.Namespace, convert_tower: Callable) -> int:
    """Check --output, convert the --checkpoint's state dict with `convert_tower`, save the model atomically."""
    output = Path(args.output)
    try:
        check_output_folder(output, args.overwrite)
        try:
            model = convert_tower(load_checkpoint(args.checkpoint))
        except ConversionError as error:
            raise error.about("checkpoint") from None
        with staged_folder(output) as tmp:
            model.save_pretrained(tmp, max_shard_size=MAX_SHARD_SIZE)
    except ValueError as error:
        return fail(error)
    print(f"wrote {output}")
    return 0


def synchformer_main(argv: list[str] | None = None) -> int:
    """`convert_synchformer.py --checkpoint synchformer_state_dict.pth --output DIR [--num-heads 12]`."""
    parser = _parser(
        "convert_synchformer",
        "Convert MMAudio's synchformer_state_dict.pth (the Synchformer visual tower) into a "
        "SynchformerVisionModel folder for CineDubPipeline's `video_encoder`.",
        "synchformer_state_dict.pth (loaded without running code)",
    )
    parser.add_argument("--num-heads", type=int, default=12, help="attention heads (12 for the released ViT-B/16)")
    args = _parse(parser, argv)
    return _convert_tower(args, lambda raw: convert_synchformer_state_dict(raw, args.num_heads))


def clip_main(argv: list[str] | None = None) -> int:
    """`convert_clip.py --checkpoint open_clip_pytorch_model.bin --output DIR`."""
    parser = _parser(
        "convert_clip",
        "Convert an open_clip image tower (e.g. apple/DFN5B-CLIP-ViT-H-14-384 open_clip_pytorch_model.bin) "
        "into a transformers CLIPVisionModelWithProjection folder for CineDubPipeline's `image_encoder`.",
        "open_clip state dict (.bin/.pt, or .safetensors)",
    )
    parser.add_argument("--num-heads", type=int, default=16, help="attention heads (16 for ViT-H/14)")
    parser.add_argument("--image-size", type=int, default=384, help="input resolution (384 for DFN5B-H-14-384)")
    parser.add_argument("--hidden-act", default="quick_gelu", choices=["quick_gelu", "gelu"], help="MLP activation")
    args = _parse(parser, argv)
    return _convert_tower(
        args, lambda raw: convert_clip_state_dict(raw, args.num_heads, args.image_size, args.hidden_act)
    )
