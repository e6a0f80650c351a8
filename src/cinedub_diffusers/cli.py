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
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in commands.choices:
        parser.parse_args(argv or ["--help"])
        return 0
    if argv[0] == "convert":
        from .conversion import main as convert_main

        return convert_main(argv[1:], prog="cinedub convert")
    return 2  # pragma: no cover


if __name__ == "__main__":
    sys.exit(main())
