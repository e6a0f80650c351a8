"""Writing outputs safely: never a half-written file or folder, never a user's folder replaced without asking."""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Callable
from contextlib import contextmanager
from pathlib import Path


def check_output_folder(output: Path, overwrite: bool, flag: str = "--output") -> None:
    """Refuse a non-empty (or non-folder) output unless `overwrite`."""
    if output.exists() and not output.is_dir():
        raise ValueError(f"{flag}: {output} exists and is not a folder")
    if output.is_dir() and any(output.iterdir()) and not overwrite:
        raise ValueError(f"{flag}: {output} is not empty; pass --overwrite to replace it")


@contextmanager
def staged_folder(output: Path):
    """Yield a temporary folder beside `output`; on success it replaces `output` (renamed into place, the old one
    removed only afterwards); on any error it is deleted and `output` is left as it was."""
    output.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{output.name}.tmp-", dir=output.parent))
    try:
        yield tmp
        backup = None
        if output.exists():
            backup = output.with_name(f".{output.name}.old-{os.getpid()}")
            os.replace(output, backup)
        os.replace(tmp, output)
        if backup is not None:
            shutil.rmtree(backup, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def write_atomic(path: Path, write: Callable[[Path], None]) -> None:
    """Call `write(tmp)` for a temporary name beside `path`, then rename it to `path`."""
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
