"""Writing a command's output files all at once, or not at all."""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from pathlib import Path

from .errors import SGIError


def _existing_ancestor(directory: Path) -> Path:
    for parent in directory.resolve().parents:
        if parent.exists():
            if not parent.is_dir():
                raise SGIError(f"{directory}: {parent} is not a directory")
            return parent
    raise SGIError(f"{directory}: no existing parent directory")  # unreachable on POSIX


def check_output_dir(directory: str | os.PathLike) -> Path:
    """Refuse an unusable ``--out`` before any long work; returns the path."""
    directory = Path(directory)
    if directory.exists() and not directory.is_dir():
        raise SGIError(f"{directory}: exists and is not a directory")
    ancestor = directory if directory.is_dir() else _existing_ancestor(directory)
    if not os.access(ancestor, os.W_OK | os.X_OK):
        raise SGIError(f"{directory}: cannot write in {ancestor}")
    return directory


@contextlib.contextmanager
def staged_output(directory: str | os.PathLike):
    """Yield a scratch directory; on success move its files into ``directory``.

    If the body raises, nothing reaches ``directory`` (neither it nor missing
    parents are created), so bad input never leaves partial output behind.
    The scratch directory sits in the nearest existing ancestor, so the final
    moves stay on one file system.
    """
    directory = check_output_dir(directory)
    scratch = Path(
        tempfile.mkdtemp(prefix=f".{directory.name}.", dir=_existing_ancestor(directory))
    )
    try:
        yield scratch
        directory.mkdir(parents=True, exist_ok=True)
        for item in sorted(scratch.iterdir()):
            os.replace(item, directory / item.name)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
