"""``sgi render MESH_OR_SGI -o OUT.png``: an offscreen picture of a mesh or a decoded model.

With ``--turntable N``, N pictures of the model turning once about its up
axis (:func:`sgi.render.render_turntable`), written as ``OUT-00.png`` ... and
as one animation, ``OUT.png`` itself (an animated PNG, whose first frame is
what a viewer without APNG shows) or ``OUT.gif``.  With ``-o -`` the one
picture goes to stdout.
"""

from __future__ import annotations

import io
import sys
from pathlib import Path

from sgi.codec.container import MAGIC
from sgi.codec.mesh import load_mesh
from sgi.codec.png import encode_png
from sgi.errors import SGIError
from sgi.files import write_atomic
from sgi.quantities import argument_type
from sgi.render import DEFAULT_VIEW, THREE_QUARTER_TURN, parse_view
from sgi.tools.arguments import add_mesh_arguments, parse_size, print_report, size_tokens
from sgi.tools.decode import decode_file, output_mesh
from sgi.tools.encode import check_output_file

#: Most frames ``--turntable`` takes (one a degree).
MAX_TURNTABLE_FRAMES = 360
#: Seconds one turn of a turntable's animation takes.
TURNTABLE_SECONDS = 6.0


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
    p.add_argument(
        "-o",
        "--output",
        required=True,
        metavar="OUT.png",
        help="PNG to write, or - for stdout; with --turntable the animation (OUT.png an "
        "animated PNG, or OUT.gif) and its frames beside it, OUT-00.png ...",
    )
    p.add_argument(
        "--size",
        nargs="+",
        default=["800x800"],
        metavar="N|WxH",
        help="picture size in pixels, N (square) or WxH, the form --res takes (default 800x800)",
    )
    p.add_argument("--upto-layer", type=int, metavar="I", help=".sgi: decode layers 1..I only")
    p.add_argument("--grid", action="store_true", help=".sgi: render the image's grid mesh")
    p.add_argument(
        "--view",
        type=argument_type(parse_view, "view"),
        default=None,
        metavar="AZ,EL",
        help="camera azimuth and elevation in degrees, azimuth 0 facing the model's -z side "
        "(Spot's face), 90 its +x side (default: a three-quarter view of the model's front, "
        f"found from its shape, {THREE_QUARTER_TURN:g} degrees round from the front at "
        f"elevation {DEFAULT_VIEW[1]:g}; for Spot {DEFAULT_VIEW[0]:g},{DEFAULT_VIEW[1]:g})",
    )
    p.add_argument(
        "--turntable",
        type=int,
        metavar="N",
        help=f"N frames (1..{MAX_TURNTABLE_FRAMES}) of one turn about the up axis from the "
        "--view azimuth at its elevation, framed alike (the model turns in place), "
        f"{TURNTABLE_SECONDS:g} s a turn in the animation",
    )
    p.add_argument("--json", action="store_true", help="print the result as JSON on stdout")
    p.set_defaults(func=run)


def is_sgi_file(path: str) -> bool:
    try:
        with open(path, "rb") as fh:
            return fh.read(len(MAGIC)) == MAGIC
    except OSError:
        return False


def turntable_names(out: Path, count: int) -> list[Path]:
    """The frames' files beside ``out``: ``STEM-00.png`` ... (at least two digits)."""
    digits = max(2, len(str(count - 1)))
    return [out.with_name(f"{out.stem}-{k:0{digits}d}.png") for k in range(count)]


def animation_bytes(frames, suffix: str) -> bytes:
    """``frames`` (each ``(h, w, 3) uint8``) as one looping animation, APNG or GIF by ``suffix``."""
    from PIL import Image

    images = [Image.fromarray(frame) for frame in frames]
    buffer = io.BytesIO()
    images[0].save(
        buffer,
        format="GIF" if suffix == ".gif" else "PNG",
        save_all=True,
        append_images=images[1:],
        duration=max(20, round(1000 * TURNTABLE_SECONDS / len(images))),
        loop=0,
    )
    return buffer.getvalue()


def write_turntable(frames, out: Path) -> dict:
    """Write the frames beside ``out`` and their animation as ``out``; the files' names.

    ``{"animation": str, "frames": [str, ...]}`` in turntable order.  All or
    nothing: if a write fails, the files already written are removed.
    """
    files = [
        (path, encode_png(frame))
        for path, frame in zip(turntable_names(out, len(frames)), frames, strict=True)
    ]
    files.append((out, animation_bytes(frames, out.suffix.lower())))
    written = []
    try:
        for path, data in files:
            write_atomic(path, data)
            written.append(path)
    except BaseException:
        for path in written:
            path.unlink(missing_ok=True)
        raise
    return {"animation": str(out), "frames": [str(path) for path, _ in files[:-1]]}


def run(args):
    to_stdout = args.output == "-"
    if to_stdout and (args.json or args.turntable is not None):
        raise SGIError("-o - writes the one PNG to stdout: not with --json or --turntable")
    if args.turntable is not None:
        if not 1 <= args.turntable <= MAX_TURNTABLE_FRAMES:
            raise SGIError(
                f"--turntable must be 1..{MAX_TURNTABLE_FRAMES} frames, not {args.turntable}"
            )
        if Path(args.output).suffix.lower() not in (".png", ".gif"):
            raise SGIError(f"{args.output}: a turntable is written as a .png or .gif animation")
        out = check_output_file(args.output)
    elif not to_stdout:
        out = check_output_file(args.output, ".png")
    tokens = size_tokens(args.size)
    if len(tokens) != 1:
        raise SGIError(f"--size takes one N or WxH, not {' '.join(args.size)}")
    try:
        w, h = parse_size(tokens[0], 16, 4096)
    except SGIError as e:
        raise SGIError(str(e).replace("--res", "--size", 1)) from None
    if is_sgi_file(args.mesh) or Path(args.mesh).suffix.lower() == ".sgi":
        decoded = decode_file(args.mesh, args.upto_layer)
        V, F = output_mesh(decoded, args.grid)
        kind = decoded.kind
    else:
        if args.upto_layer is not None or args.grid:
            raise SGIError("--upto-layer and --grid apply to .sgi files only")
        mesh = load_mesh(args.mesh, repair_mesh=args.repair)
        V, F, kind = mesh.vertices, mesh.faces, "mesh"
    from sgi.render import front_view, render_mesh, render_turntable, view_direction

    view = tuple(args.view) if args.view is not None else front_view(V, F)

    try:
        if args.turntable is not None:
            frames = render_turntable(V, F, args.turntable, (w, h), *view)
        else:
            pixels = render_mesh(V, F, size=(w, h), view_direction=view_direction(*view))
    except ImportError as exc:
        raise SGIError(f"offscreen rendering is not available: {exc}") from None
    if to_stdout:
        sys.stdout.buffer.write(encode_png(pixels))
        sys.stdout.flush()
        print(f"-: {w} x {h} render of {args.mesh} on stdout", file=sys.stderr)
        return None
    result = {
        "input": args.mesh,
        "kind": kind,
        "output": str(out),
        "size": [w, h],
        "view": [round(float(x), 6) for x in view],
    }
    if args.turntable is not None:
        result |= write_turntable(frames, out)
        shown = f"{out}: {args.turntable}-frame turntable of {args.mesh}, {w} x {h}, frames "
        shown += f"{result['frames'][0]} ... {Path(result['frames'][-1]).name}"
    else:
        write_atomic(out, encode_png(pixels))
        shown = f"{out}: {w} x {h} render of {args.mesh}"
    if not args.json:
        print_report(shown)
    return result
