"""Arguments shared by the ``sgi`` subcommands (each has ``register(subparsers)``)."""

from __future__ import annotations

import sys

from sgi.codec.mesh import DEFAULT_MESH
from sgi.errors import SGIError


def add_mesh_arguments(parser) -> None:
    """The MESH positional and ``--repair``, the same for every command that reads a mesh."""
    parser.add_argument(
        "mesh",
        nargs="?",
        default=str(DEFAULT_MESH),
        help="OBJ, PLY, OFF, STL or GLB file (default: the bundled Spot)",
    )
    parser.add_argument(
        "--repair",
        action="store_true",
        help="first merge duplicate vertices, drop degenerate and repeated faces and unused "
        "vertices, and fill small holes; say what was done",
    )


def print_report(text: str, *, stdout_has_data: bool = False) -> None:
    """A command's human-readable report: on stdout, so ``sgi X ... > report.txt`` keeps it.

    The one convention of every ``sgi`` command: the report (what a run
    produced and measured) goes to stdout, progress and logs to stderr.  A
    command that writes its output file to stdout (``-o -``) passes
    ``stdout_has_data`` and the report goes to stderr instead; with ``--json``
    the JSON object is the report and a command prints no text one.
    """
    print(text, file=sys.stderr if stdout_has_data else sys.stdout, flush=True)


def add_cache_argument(parser) -> None:
    """``--cache-dir``, for every command that may solve for eigenpairs."""
    from sgi.codec.spectrum import default_cache_dir

    parser.add_argument(
        "--cache-dir",
        metavar="DIR",
        help=f"eigenpair cache (default $SGI_CACHE_DIR/harmonics or {default_cache_dir()})",
    )


def parse_size(token: str, low: int, high: int) -> tuple[int, int]:
    """One ``--res`` token, ``N`` (square) or ``WxH``, to ``(width, height)`` in pixels.

    The one form every command takes.  :class:`SGIError` if malformed or a
    side is outside ``[low, high]``.
    """
    parts = token.lower().split("x")
    try:
        w, h = (int(parts[0]), int(parts[0])) if len(parts) == 1 else map(int, parts)
    except ValueError:
        raise SGIError(f"--res: {token!r} is not N or WxH") from None
    if not (low <= w <= high and low <= h <= high):
        raise SGIError(f"--res: {token} must be between {low} and {high} pixels a side")
    return w, h


def size_tokens(tokens: list[str]) -> list[str]:
    """``--res`` tokens with the older ``W H`` pair of a one-image command read as ``WxH``."""
    if len(tokens) == 2 and all("x" not in t.lower() for t in tokens):
        return [f"{tokens[0]}x{tokens[1]}"]
    return tokens
