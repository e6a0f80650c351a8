"""Optional dependencies: one table of which extra brings which package, and one error that says how to install it.

The base install (`pip install cinedub-diffusers`) runs `dub`, `batch`, `convert`, `synth` and `lora`. Everything else
imports its packages through `import_optional` (or checks them up front with `require_extra`), so a missing package
is one `MissingExtraError` naming it and the pip line that installs it; the `cinedub` command and the training
scripts print that as one `error:` line and exit 1.
"""

from __future__ import annotations

import importlib
import importlib.util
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
}
# packages no extra brings: the pip line that installs each
STANDALONE = {"wandb": "pip install wandb"}


class MissingExtraError(ImportError):
    """An optional package is not installed. The message names it and the pip command that installs it."""


def install_hint(module: str, extra: str | None = None) -> str:
    """The pip line that installs `module`: its extra's, or its own."""
    root = module.split(".")[0]
    extra = extra or next((name for name, modules in EXTRAS.items() if root in modules), None)
    if extra is not None:
        return f'pip install "cinedub-diffusers[{extra}]"'
    return STANDALONE.get(root, f"pip install {root}")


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


def missing_packages(extra: str) -> list[str]:
    """The import names of `extra` that are not installed (without importing any of them)."""
    if extra not in EXTRAS:
        raise KeyError(f"unknown extra {extra!r}; choose from {', '.join(EXTRAS)}")
    return [module for module in EXTRAS[extra] if importlib.util.find_spec(module) is None]


def require_extra(extra: str, why: str | None = None) -> None:
    """Raise `MissingExtraError` naming every package of `extra` that is not installed, before any work starts."""
    missing = missing_packages(extra)
    if missing:
        raise MissingExtraError(_missing_message(missing, extra, why), name=missing[0])


def require_tracker(report_to: str) -> None:
    """Raise `MissingExtraError` if the package of a training script's `--report_to` tracker is not installed."""
    if report_to == "tensorboard" and importlib.util.find_spec("tensorboard") is None:
        raise MissingExtraError(
            _missing_message(["tensorboard"], "train", "--report_to tensorboard"), name="tensorboard"
        )
    if report_to == "wandb" and importlib.util.find_spec("wandb") is None:
        raise MissingExtraError(_missing_message(["wandb"], None, "--report_to wandb"), name="wandb")


def run_script(main: Callable[[], int]) -> int:
    """A script's `main()`, with a `MissingExtraError` printed as one `error:` line and exit status 1."""
    import sys

    try:
        return main()
    except MissingExtraError as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
