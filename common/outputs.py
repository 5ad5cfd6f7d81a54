"""Writing a command's output files all at once, or not at all."""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from pathlib import Path

from .errors import SGIError


@contextlib.contextmanager
def staged_output(directory: str | os.PathLike):
    """Yield a scratch directory; on success move its files into ``directory``.

    If the body raises, nothing reaches ``directory`` (it is not even created
    when it did not exist), so bad input never leaves partial output behind.
    """
    directory = Path(directory)
    if directory.exists() and not directory.is_dir():
        raise SGIError(f"{directory}: exists and is not a directory")
    parent = directory.resolve().parent
    if not parent.is_dir():
        raise SGIError(f"{directory}: parent directory {parent} does not exist")
    scratch = Path(tempfile.mkdtemp(prefix=f".{directory.name}.", dir=parent))
    try:
        yield scratch
        directory.mkdir(exist_ok=True)
        for item in sorted(scratch.iterdir()):
            os.replace(item, directory / item.name)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
