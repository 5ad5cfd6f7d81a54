"""``sgi render MESH_OR_SGI -o OUT.png``: an offscreen picture of a mesh or a decoded model."""

from __future__ import annotations

import sys
from pathlib import Path

from sgi.codec.container import MAGIC
from sgi.codec.mesh import load_mesh
from sgi.codec.png import encode_png
from sgi.errors import SGIError
from sgi.files import write_atomic
from sgi.quantities import argument_type
from sgi.render import DEFAULT_VIEW, parse_view
from sgi.tools.arguments import add_mesh_arguments
from sgi.tools.decode import decode_file, output_mesh
from sgi.tools.encode import check_output_file


def register(sub) -> None:
    p = sub.add_parser(
        "render",
        help="render a mesh or a decoded .sgi file offscreen to a PNG",
        description=(
            "Render MESH (any mesh format, or a .sgi file, decoded up to --upto-layer) with "
            "pyrender over OSMesa, no display needed, and write an RGB PNG."
        ),
    )
    add_mesh_arguments(p)
    p.add_argument("-o", "--output", required=True, metavar="OUT.png", help="PNG to write")
    p.add_argument(
        "--size",
        type=int,
        nargs=2,
        default=(800, 800),
        metavar=("W", "H"),
        help="picture size in pixels (default 800 800)",
    )
    p.add_argument("--upto-layer", type=int, metavar="I", help=".sgi: decode layers 1..I only")
    p.add_argument("--grid", action="store_true", help=".sgi: render the image's grid mesh")
    p.add_argument(
        "--view",
        type=argument_type(parse_view, "view"),
        default=DEFAULT_VIEW,
        metavar="AZ,EL",
        help="camera azimuth and elevation in degrees, azimuth 0 facing the model's -z side "
        f"(Spot's face), 90 its +x side (default {DEFAULT_VIEW[0]:g},{DEFAULT_VIEW[1]:g}: "
        "a three-quarter front view)",
    )
    p.add_argument("--json", action="store_true", help="print the result as JSON on stdout")
    p.set_defaults(func=run)


def is_sgi_file(path: str) -> bool:
    try:
        with open(path, "rb") as fh:
            return fh.read(len(MAGIC)) == MAGIC
    except OSError:
        return False


def run(args):
    out = check_output_file(args.output, ".png")
    w, h = args.size
    if not (16 <= w <= 4096 and 16 <= h <= 4096):
        raise SGIError(f"--size must be 16..4096 pixels a side, not {w} x {h}")
    if is_sgi_file(args.mesh) or Path(args.mesh).suffix.lower() == ".sgi":
        decoded = decode_file(args.mesh, args.upto_layer)
        V, F = output_mesh(decoded, args.grid)
        kind = decoded.kind
    else:
        if args.upto_layer is not None or args.grid:
            raise SGIError("--upto-layer and --grid apply to .sgi files only")
        mesh = load_mesh(args.mesh, repair_mesh=args.repair)
        V, F, kind = mesh.vertices, mesh.faces, "mesh"
    from sgi.render import render_mesh, view_direction

    try:
        pixels = render_mesh(V, F, size=(w, h), view_direction=view_direction(*args.view))
    except ImportError as exc:
        raise SGIError(f"offscreen rendering is not available: {exc}") from None
    write_atomic(out, encode_png(pixels))
    result = {"input": args.mesh, "kind": kind, "output": str(out), "size": [w, h]}
    if not args.json:
        print(f"{out}: {w} x {h} render of {args.mesh}", file=sys.stderr)
    return result
