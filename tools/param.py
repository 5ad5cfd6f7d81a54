"""``sgi param MESH``: conformal parameterization to the periodic rectangle, and its quality."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sgi.codec import constants
from sgi.codec.mesh import load_mesh
from sgi.codec.param import CUT_AXES, MAPS, Parameterization, parameterize, quality
from sgi.errors import SGIError
from sgi.files import check_output_dir
from sgi.progress import Progress
from sgi.tools.arguments import add_mesh_arguments, print_report


def add_cut_arguments(p) -> None:
    """The cut options shared by ``sgi param`` and ``sgi gi``."""
    add_mesh_arguments(p)
    p.add_argument(
        "--cut-axis",
        choices=("auto", *CUT_AXES),
        default=constants.DEFAULT_CUT_AXIS,
        help="cut at the two extremes of this axis (pca: the principal axis), at a pair of "
        "geodesically farthest vertices (geodesic), or auto: the axis whose map has the least "
        f"stretch (default {constants.DEFAULT_CUT_AXIS})",
    )
    p.add_argument(
        "--cut-vertices",
        type=int,
        nargs=2,
        metavar=("A", "B"),
        help="cut around these two vertex indices instead",
    )
    p.add_argument(
        "--cut-area",
        type=float,
        default=None,
        help="fraction of the surface area each cut removes "
        "(default: conformal {conformal}, stretch {stretch})".format(**constants.CUT_AREA_BY_MAP),
    )
    p.add_argument(
        "--param",
        dest="map",
        choices=MAPS,
        default=constants.DEFAULT_MAP,
        help="the map of the strip: conformal (the paper's, section 3.2; limbs get almost no "
        "pixels), stretch (the conformal map re-spread to minimize stretch, so every part "
        "of the surface is sampled) or isometric (the stretch map, then a flip-free phase "
        "that also evens out anisotropy where its stretch is high; "
        f"default {constants.DEFAULT_MAP})",
    )
    p.add_argument("--json", action="store_true", help="print the result as JSON on stdout")


def parameterize_from_args(args, quiet: bool = False):
    """Load the mesh and parameterize it as the cut options say; progress on stderr."""
    mesh = load_mesh(args.mesh, repair_mesh=args.repair)
    progress = Progress("ricci flow", enabled=not quiet)
    for action in mesh.repairs:
        progress.note(f"repair: {action}")
    param = parameterize(
        mesh.unit_vertices,
        mesh.faces,
        ends=tuple(args.cut_vertices) if args.cut_vertices else None,
        cut_area=args.cut_area,
        axis=args.cut_axis,
        progress=progress,
        map=args.map,
    )
    progress.done(
        f"{param.flow.iterations} Newton steps, curvature error {param.flow.curvature_error:.2e}, "
        f"{param.map} map, stretch {param.stretch:.3g}"
    )
    return mesh, param


def prepare_out_dir(out: str | None) -> Path | None:
    """Check (before any work is written) that ``out`` is or can be a directory."""
    return None if out is None else check_output_dir(out)


def register(sub) -> None:
    p = sub.add_parser(
        "param",
        help="parameterize a mesh conformally onto a periodic rectangle",
        description=(
            "Cut MESH at both ends, compute the flat metric by discrete Ricci flow (Newton), "
            "and map it to a rectangle periodic around the model (the paper, section 3.2). "
            "Reports flipped triangles, conformal and area distortion, Newton iterations, "
            "time and the conformal modulus."
        ),
    )
    add_cut_arguments(p)
    p.add_argument(
        "--out",
        metavar="DIR",
        help="write rectangle.png (the parameter domain coloured by the normal, "
        "Fig. 3d), annulus.png (its exp, the canonical annulus, Fig. 3c) and "
        "checkerboard.png (a checkerboard-textured render, Fig. 3e-f)",
    )
    p.add_argument(
        "--width",
        type=int,
        default=512,
        help="width of rectangle.png and the render in pixels (default 512)",
    )
    p.set_defaults(func=run)


def rectangle_image(param: Parameterization, unit_vertices: np.ndarray, width: int) -> np.ndarray:
    """``(h, w, 3) uint8``: the rectangle with square pixels, coloured by the surface normal."""
    from sgi.codec.geometry_image import normal_map, resample

    height = max(2, int(round(width * param.modulus)))
    image = resample(param, unit_vertices[param.cut.kept], width, height)
    # Flip rows so v = 1 (the cut at the second end) is at the top.
    return normal_map(image)[::-1]


def annulus_image(rectangle: np.ndarray, modulus: float, size: int) -> np.ndarray:
    """``(size, size, 3) uint8``: the canonical annulus of Fig. 3c, ``exp`` of the rectangle.

    ``rectangle : (h, w, 3) uint8`` as from :func:`rectangle_image` (v = 1 at
    the top row).  The cut at the first end is the inner circle, of radius
    ``exp(-2 pi modulus)``; outside the annulus is white.
    """
    from sgi.codec.geometry_image import sample_bilinear

    t = (np.arange(size) + 0.5) / size * 2 - 1
    x, y = np.meshgrid(t, -t)
    r = np.hypot(x, y)
    inside = (r <= 1) & (r >= np.exp(-2 * np.pi * modulus))
    with np.errstate(divide="ignore"):
        v = 1 + np.log(np.where(inside, r, 1.0)) / (2 * np.pi * modulus)
    u = np.mod(np.arctan2(y, x) / (2 * np.pi), 1.0)
    rows_up = rectangle[::-1].astype(float)
    colours = sample_bilinear(rows_up, np.stack([u.ravel(), v.ravel()], axis=1))
    out = np.where(inside.ravel()[:, None], colours, 255.0)
    return np.round(out).astype(np.uint8).reshape(size, size, 3)


def checkerboard_render(
    param: Parameterization,
    unit_vertices: np.ndarray,
    faces: np.ndarray,
    width: int,
    checks: int = 24,
) -> np.ndarray:
    """``(h, w, 3) uint8``: the model with a conformal checkerboard, cut disks in grey.

    ``unit_vertices : (n, 3)`` and ``faces : (m, 3)`` are the input mesh.
    """
    from sgi.render import checkerboard_texture, render_mesh

    uv = param.face_uv.copy()
    # Square checks in the conformal strip: `checks` around, modulus * checks along.
    uv[..., 0] *= checks / 2
    uv[..., 1] *= param.modulus * checks / 2
    disks = faces[param.cut.removed_faces]
    extra = [(unit_vertices, disks, (0.6, 0.6, 0.6))] if len(disks) else None
    # Look at the model from the side, across the axis through the two cuts.
    axis = unit_vertices[param.cut.ends[1]] - unit_vertices[param.cut.ends[0]]
    side = np.cross(axis, [0.0, 1.0, 0.0])
    if np.linalg.norm(side) < 1e-6 * np.linalg.norm(axis):
        side = np.cross(axis, [1.0, 0.0, 0.0])
    return render_mesh(
        unit_vertices[param.cut.kept],
        param.cut.faces,
        size=(width, width),
        corner_uv=uv,
        texture=checkerboard_texture(),
        extra=extra,
        view_direction=tuple(side),
    )


def run(args):
    out = prepare_out_dir(args.out)
    if args.width < 16:
        raise SGIError(f"--width must be at least 16, not {args.width}")
    mesh, param = parameterize_from_args(args)
    V = mesh.unit_vertices
    result = {"mesh": args.mesh, **quality(param, V)}
    if out is not None:
        from sgi.codec.png import encode_png
        from sgi.files import write_atomic

        rect = rectangle_image(param, V, args.width)
        render = checkerboard_render(param, V, mesh.faces, args.width)
        annulus = annulus_image(rect, param.modulus, args.width)
        out.mkdir(parents=True, exist_ok=True)
        names = ("rectangle.png", "annulus.png", "checkerboard.png")
        for name, image in zip(names, (rect, annulus, render), strict=True):
            write_atomic(out / name, encode_png(image))
        result["files"] = [str(out / name) for name in names]
    if not args.json:
        q = result
        print_report(
            f"{args.mesh}: {q['flipped_triangles']} flipped triangles, quasi-conformal ratio "
            f"mean {q['quasi_conformal']['mean']:.4f} max {q['quasi_conformal']['max']:.3f}, "
            f"area log ratio p5 {q['area_log_ratio']['p5']:.2f} p95 "
            f"{q['area_log_ratio']['p95']:.2f}, modulus {q['modulus']:.4f}, "
            f"{q['newton_iterations']} Newton steps in {q['seconds']:.2f} s"
        )
    return result
