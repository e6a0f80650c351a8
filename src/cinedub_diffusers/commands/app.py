"""`cinedub app`: the web page (Gradio, the `app` extra) that dubs a video, with its `/dub` API endpoint."""

from __future__ import annotations

import argparse

from ..validation import DEFAULT_MODEL
from ._shared import add_lora_argument, at_least


def register(commands) -> None:
    """Add `app` to the `cinedub` subcommand parsers."""
    parser = commands.add_parser(
        "app",
        help="serve the web page that dubs a video (and its /dub API endpoint)",
        description="Serve a web page (Gradio) that dubs a video: upload it, give the transcript or subtitles, the "
        "sound-effect caption and voices, and get the dubbed video, its wav and a spectrogram. The model loads once; "
        "requests queue. The dub function is the API endpoint /dub (gradio_client). Needs the app extra: "
        'pip install "cinedub-diffusers[app]".',
    )
    parser.add_argument(
        "--model", default=DEFAULT_MODEL, help="as `cinedub dub --model` (default: the bundled synth-tiny)"
    )
    parser.add_argument("--host", default="127.0.0.1", help="address to serve on (0.0.0.0: every interface)")
    parser.add_argument("--port", type=at_least(1), default=7860, help="port to serve on (default 7860)")
    parser.add_argument("--device", default="cpu", help="torch device, e.g. cuda")
    parser.add_argument(
        "--dtype",
        default="float32",
        choices=["float32", "bfloat16", "float16"],
        help="dtype of the transformer and the visual encoders (the VAE stays float32)",
    )
    parser.add_argument(
        "--concurrency",
        type=at_least(1),
        default=1,
        metavar="N",
        help="requests dubbed at once (default 1; the others queue); they share the loaded model",
    )
    add_lora_argument(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """`cinedub app`: check the extra and the model, load it once, then serve until interrupted."""
    import sys

    from ..utils.import_utils import require_extra
    from ..validation import model_info
    from ._shared import lora_specs

    require_extra("app", "cinedub app")
    try:
        model_info(args.model)
        loras = lora_specs(args)
        from ..utils.torch_utils import check_device

        check_device(args.device)
    except (ValueError, FileNotFoundError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    from ..app import build_app, launch

    launch(build_app(args.model, args.device, args.dtype, loras, args.concurrency), args.host, args.port)
    return 0
