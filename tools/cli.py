"""The ``sgi`` command line.

Each subcommand lives in its own module with ``register(subparsers)``; that
function adds a parser whose ``func`` takes the parsed arguments and returns
a JSON-ready dict (printed with ``--json``) or raises :class:`SGIError`.

Conventions every subcommand follows: ``--help``; ``--json`` prints one JSON
object on stdout; progress and logs go to stderr (and the human-readable
result of most commands; ``sgi info``'s report, which is the result itself,
goes to stdout); bad input is one line on stderr and exit status 2, with no
output files left behind.
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import sys

from sgi import __version__
from sgi.errors import SGIError

#: Modules that contribute subcommands, in the order ``sgi --help`` lists them.
COMMAND_MODULES = [
    "sgi.tools.info",
    "sgi.tools.param",
    "sgi.tools.gi",
    "sgi.tools.spectrum",
    "sgi.tools.encode",
    "sgi.tools.decode",
    "sgi.tools.eval",
    "sgi.tools.render",
    "sgi.tools.studies.rd",
    "sgi.tools.studies.sweep",
    "sgi.tools.studies.demo",
]


def _jsonable(value):
    """Make floats JSON-safe (inf/nan become strings) and numpy scalars plain."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if hasattr(value, "tolist"):
        return _jsonable(value.tolist())
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="sgi",
        description=(
            "Spectral Geometry Images: spectral analysis, parameterization, coding and "
            "lossy streaming of closed genus-0 triangle meshes (He et al., ACM MM 2009)."
        ),
    )
    parser.add_argument("--version", action="version", version=f"sgi {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        result = args.func(args)
    except SGIError as exc:
        print(f"sgi {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"sgi {args.command}: interrupted", file=sys.stderr)
        return 130
    exit_code = 0
    if isinstance(result, tuple):
        result, exit_code = result
    if getattr(args, "json", False) and result is not None:
        json.dump(_jsonable(result), sys.stdout, indent=2, allow_nan=False)
        sys.stdout.write("\n")
    return exit_code


if __name__ == "__main__":
    sys.exit(main())
