"""The `cinedub` command: a dispatcher over `commands/`, one module per subcommand.

Each module's `register(subparsers)` adds its parser with `set_defaults(func=run)`. Heavy libraries (torch, the
models) are imported only inside the `run` of the command that needs them, so `cinedub --help` is fast.
"""

from __future__ import annotations

import argparse
import sys
from importlib import import_module

from .utils.import_utils import MissingExtraError

COMMANDS = ("convert", "dub", "batch", "lora", "synth", "evaluate", "app")


class _Parser(argparse.ArgumentParser):
    """Usage errors as one line naming the command's --help, not the whole usage block."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see `{self.prog} --help`)\n")


def build_parser() -> argparse.ArgumentParser:
    """The `cinedub` parser with every subcommand registered."""
    parser = _Parser(
        prog="cinedub",
        description="CineDub video dubbing, the diffusers way.",
        epilog="Run `cinedub COMMAND --help` for the options of a command.",
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        import_module(f".commands.{name}", __package__).register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    """`cinedub ...`; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    if args.command is None:
        parser.print_help()
        return 0
    try:
        return args.func(args)
    except MissingExtraError as error:  # an optional package a command needs: one line naming the pip command
        print(f"error: {error}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("\ninterrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
