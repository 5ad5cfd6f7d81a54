"""Arguments shared by the ``sgi`` subcommands (each has ``register(subparsers)``)."""

from __future__ import annotations

from sgi.codec.mesh import DEFAULT_MESH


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


def add_cache_argument(parser) -> None:
    """``--cache-dir``, for every command that may solve for eigenpairs."""
    from sgi.codec.spectrum import default_cache_dir

    parser.add_argument(
        "--cache-dir",
        metavar="DIR",
        help=f"eigenpair cache (default $SGI_CACHE_DIR/harmonics or {default_cache_dir()})",
    )
