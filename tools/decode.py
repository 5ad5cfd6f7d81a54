"""``sgi decode MODEL.sgi -o OUT.ply``: the mesh back from a .sgi file."""

from __future__ import annotations

import sys
from pathlib import Path

from sgi.codec import model as codec
from sgi.codec.container import read_container
from sgi.codec.geometry_image import grid_mesh
from sgi.codec.mesh import ply_bytes, save_mesh
from sgi.errors import SGIError
from sgi.files import MESH_SUFFIXES
from sgi.tools.arguments import print_report
from sgi.tools.encode import check_output_file


def register(sub) -> None:
    p = sub.add_parser(
        "decode",
        help="decode a .sgi file to a mesh",
        description=(
            "Decode the layers of MODEL.sgi (up to --upto-layer), upsample the lower ones to the "
            "resolution of the highest one present and add them (the paper, Fig. 8), and write "
            "the mesh in the input's units: with the input's connectivity (every vertex sampled "
            "at its own image coordinates, the cut-disk vertices from the file; in the input's "
            "vertex order, or in Draco's for a file of `sgi encode --connectivity draco`), or "
            "with --grid the closed grid mesh of the decoded image (what a grid-only file, "
            "`sgi encode`'s default, always decodes to)."
        ),
    )
    p.add_argument("model", metavar="MODEL.sgi", help="file written by `sgi encode`")
    p.add_argument(
        "-o",
        "--output",
        required=True,
        metavar="OUT.ply",
        help="mesh to write (PLY, OBJ, OFF...), or - for a binary PLY on stdout",
    )
    p.add_argument(
        "--upto-layer", type=int, metavar="I", help="decode layers 1..I only (default: all)"
    )
    p.add_argument(
        "--grid",
        action="store_true",
        help="write the image's grid mesh instead (what a grid-only file always decodes to)",
    )
    p.add_argument("--json", action="store_true", help="print the result as JSON on stdout")
    p.set_defaults(func=run)


def decode_file(path: str, upto_layer: int | None = None) -> codec.DecodedModel:
    """Read, check and decode a .sgi file (any fault is an SGIError)."""
    return codec.decode_container(read_container(path), upto_layer)


def output_mesh(decoded: codec.DecodedModel, grid: bool):
    """``(vertices, faces)`` in the input's units: original connectivity or the grid mesh."""
    if decoded.grid_only:
        V, F = decoded.vertices, decoded.faces  # already the grid mesh
    elif grid:
        V, F = grid_mesh(decoded.image)
    else:
        V, F = decoded.vertices, decoded.faces
    return decoded.normalization.from_unit(V), F


def run(args):
    to_stdout = args.output == "-"
    if to_stdout and args.json:
        raise SGIError("-o - writes the mesh to stdout: not with --json")
    out = Path("-") if to_stdout else check_output_file(args.output)
    if not to_stdout and out.suffix.lower() not in MESH_SUFFIXES:
        raise SGIError(f"{args.output}: mesh suffix must be one of {', '.join(MESH_SUFFIXES)}")
    decoded = decode_file(args.model, args.upto_layer)
    V, F = output_mesh(decoded, args.grid)
    if to_stdout:
        sys.stdout.buffer.write(ply_bytes(V, F))
        sys.stdout.flush()
    else:
        save_mesh(out, V, F)
    h, w = decoded.image.shape[:2]
    result = {
        "model": args.model,
        "output": str(out),
        "kind": decoded.kind,
        "layers": len(decoded.header["layers"]),
        "layers_used": decoded.layers_used,
        "image": [w, h],
        "grid": bool(args.grid or decoded.grid_only),
        "grid_only": decoded.grid_only,
        "vertex_order": "grid" if args.grid else decoded.vertex_order,
        "vertices": int(len(V)),
        "faces": int(len(F)),
    }
    if not args.json:
        print_report(
            f"{out}: {result['vertices']} vertices, {result['faces']} faces from "
            f"{decoded.layers_used} of {result['layers']} layers ({w} x {h})",
            stdout_has_data=to_stdout,
        )
    return result
