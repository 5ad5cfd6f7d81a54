"""Files written all at once or not at all, and where caches live."""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from pathlib import Path

from sgi.errors import SGIError

#: The mesh formats read and written (by trimesh), lower case.
MESH_SUFFIXES = (".obj", ".ply", ".off", ".stl", ".glb")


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
    A file or folder of an earlier run with the same name is replaced.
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
            target = directory / item.name
            if target.is_dir() and not target.is_symlink():
                # An earlier run's folder of the same name: this run's replaces it
                # (os.replace cannot move a folder onto a non-empty one).
                shutil.rmtree(target)
            os.replace(item, target)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


def write_atomic(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` all at once: a temporary file beside it, then ``os.replace``.

    A reader sees the old file or the new one, never part of either, whatever
    happens mid-write (a full disk, a kill).  The new file gets the usual
    permissions (0666 less the umask), not ``mkstemp``'s 0600.
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def cache_dir(kind: str) -> Path:
    """Where on-disk caches of ``kind`` (``"harmonics"``, ``"encodes"``) live.

    ``$SGI_CACHE_DIR/kind`` if that is set, else ``$XDG_CACHE_HOME/sgi/kind``,
    else ``~/.cache/sgi/kind``.  Nothing is created here.
    """
    root = os.environ.get("SGI_CACHE_DIR")
    if root:
        return Path(root) / kind
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "sgi" / kind
