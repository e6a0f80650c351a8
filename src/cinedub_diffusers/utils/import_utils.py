"""Optional dependencies: one table of which extra brings which package, and one error that says how to install it.

The base install (`pip install cinedub-diffusers`) runs `dub`, `batch`, `convert`, `synth` and `lora`. Everything else
imports its packages through `import_optional` (or checks them up front with `require_extra`), so a missing package
is one `MissingExtraError` naming it and the pip line that installs it; the `cinedub` command and the training
scripts print that as one `error:` line and exit 1 (the scripts print a bad flag value as one line too: `run_script`).
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
from collections.abc import Callable
from types import ModuleType

# extra -> the import names it provides (pyproject.toml's [project.optional-dependencies] holds the versions)
EXTRAS: dict[str, tuple[str, ...]] = {
    "eval": (
        "jiwer",
        "meeteval",
        "word2number",
        "pocketsphinx",
        "resemblyzer",
        "pyworld",
        "pysptk",
        "fastdtw",
        "soxr",
        "matplotlib",
        "scipy",
    ),
    "train": ("tensorboard",),
    "app": ("gradio",),  # `cinedub app`, app.py
}


class MissingExtraError(ImportError):
    """An optional package is not installed. The message names it and the pip command that installs it."""


def install_hint(module: str, extra: str | None = None) -> str:
    """The pip line that installs `module`: its extra's, or its own (`pip install wandb`)."""
    root = module.split(".")[0]
    extra = extra or next((name for name, modules in EXTRAS.items() if root in modules), None)
    if extra is not None:
        return f'pip install "cinedub-diffusers[{extra}]"'
    return f"pip install {root}"


def _missing_message(modules: list[str], extra: str | None, why: str | None) -> str:
    names = ", ".join(modules)
    verb = "is" if len(modules) == 1 else "are"
    needed = f" ({why} needs {'it' if len(modules) == 1 else 'them'})" if why else ""
    return f"{names} {verb} not installed{needed}: {install_hint(modules[0], extra)}"


def import_optional(module: str, extra: str | None = None, why: str | None = None) -> ModuleType:
    """`importlib.import_module(module)`, raising `MissingExtraError` (with the pip line) if its package is absent.

    An ImportError raised inside an installed package (a broken install) propagates as it is.
    """
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as error:
        root = module.split(".")[0]
        if error.name is None or error.name.split(".")[0] != root:
            raise
        raise MissingExtraError(_missing_message([root], extra, why), name=root) from None


def require(modules: tuple[str, ...] | list[str], extra: str | None = None, why: str | None = None) -> None:
    """Raise `MissingExtraError` naming every one of `modules` that is not installed (nothing is imported)."""
    missing = [module for module in modules if importlib.util.find_spec(module) is None]
    if missing:
        raise MissingExtraError(_missing_message(missing, extra, why), name=missing[0])


def require_extra(extra: str, why: str | None = None) -> None:
    """`require` every package of `extra`, before any work starts."""
    if extra not in EXTRAS:
        raise KeyError(f"unknown extra {extra!r}; choose from {', '.join(EXTRAS)}")
    require(EXTRAS[extra], extra, why)


def require_tracker(report_to: str) -> None:
    """`require` the package of a training script's `--report_to` tracker (tensorboard: the `train` extra)."""
    if report_to in ("tensorboard", "wandb"):
        require([report_to], "train" if report_to == "tensorboard" else None, f"--report_to {report_to}")


def run_script(main: Callable[[], int]) -> int:
    """A script's `main()`, with a `MissingExtraError` printed as one `error:` line and exit status 1, and a bad value
    of a flag (a `FileNotFoundError` or `ValueError` whose message starts with the flag: `--train_data_dir: ...`) as
    one `error:` line and exit status 2, argparse's for a usage error. Any other error keeps its traceback."""
    try:
        return main()
    except MissingExtraError as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    except (FileNotFoundError, ValueError) as error:
        if not str(error).startswith("--"):
            raise
        print(f"error: {error}", file=sys.stderr)
        return 2
