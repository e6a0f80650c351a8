"""Writing outputs safely: never a half-written file or folder, never a user's folder replaced without asking."""

from __future__ import annotations

import os
import shutil
import stat
import tempfile
from collections.abc import Callable
from contextlib import contextmanager
from pathlib import Path


def check_output_folder(
    output: Path, overwrite: bool, flag: str = "--output", overwrite_flag: str = "--overwrite"
) -> None:
    """Refuse a non-empty (or non-folder) output unless `overwrite`, and one that cannot be created or written."""
    output = Path(output)
    if output.exists() and not output.is_dir():
        raise ValueError(f"{flag}: {output} exists and is not a folder")
    if output.is_dir() and any(output.iterdir()) and not overwrite:
        raise ValueError(f"{flag}: {output} is not empty; pass {overwrite_flag} to replace it")
    check_writable_folder(output, flag)


def check_writable_folder(folder: Path, flag: str) -> None:
    """Raise ValueError (naming `flag`) unless `folder`, existing or not, can be created and written into.

    The nearest existing folder is probed by creating and removing an empty folder in it, so what the OS refuses
    (permissions, a read-only file system, root or not) is found before any work starts.
    """
    folder = Path(folder)
    existing = folder
    while not existing.is_dir():
        if existing.exists() or existing.is_symlink():
            what = "is a file, not a folder" if existing.exists() else "is a broken link"
            where = f"{existing} {what}" if existing == folder else f"{existing} (on the way to {folder}) {what}"
            raise ValueError(f"{flag}: cannot create {folder}: {where}")
        if existing.parent == existing:
            break
        existing = existing.parent
    try:
        os.rmdir(tempfile.mkdtemp(prefix=".write-test-", dir=existing))
    except OSError as error:
        raise ValueError(f"{flag}: cannot write in {existing}: {error.strerror or error}") from None


def _make_folder(parent: Path, prefix: str, mode: int | None = None) -> Path:
    """A new uniquely named folder in `parent`, with the user's umask (`tempfile.mkdtemp` would make it 0700) or
    with `mode` when given."""
    for _ in range(100):
        path = parent / f"{prefix}{os.urandom(4).hex()}"
        try:
            path.mkdir()
        except FileExistsError:
            continue
        if mode is not None:
            path.chmod(mode)
        return path
    raise FileExistsError(f"could not create a temporary folder in {parent}")  # pragma: no cover


@contextmanager
def staged_folder(output: Path):
    """Yield a temporary folder beside `output`; on success it replaces `output` (renamed into place, the old one
    removed only afterwards); on any error it is deleted and `output` is left as it was."""
    output.parent.mkdir(parents=True, exist_ok=True)
    # a replaced folder keeps its permissions; a new one gets the umask's, like `mkdir`
    mode = stat.S_IMODE(output.stat().st_mode) if output.is_dir() else None
    tmp = _make_folder(output.parent, f".{output.name}.tmp-", mode)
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
    """Call `write(tmp)` for a temporary name beside `path` (unique to this call, so concurrent writers of one path
    never share it), then rename it to `path`."""
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}-{os.urandom(4).hex()}")
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def is_hub_repo_id(value: str) -> bool:
    """Whether `value` names a hub repository (`org/name`) rather than a local path: the one rule of the package."""
    return value.count("/") == 1 and not value.startswith((".", "/", "~")) and not Path(value).exists()
