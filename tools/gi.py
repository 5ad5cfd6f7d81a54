"""``sgi gi MESH``: the conventional 16-bit geometry image (the baseline SGI is compared with)."""

from __future__ import annotations

import io

import numpy as np

from sgi.codec.geometry_image import geometry_image, grid_mesh, normal_map
from sgi.codec.mesh import save_mesh
from sgi.codec.metrics import compare
from sgi.codec.png import encode_png
from sgi.errors import SGIError
from sgi.files import write_atomic
from sgi.tools.arguments import parse_size, print_report, size_tokens
from sgi.tools.param import add_cut_arguments, parameterize_from_args, prepare_out_dir


def register(sub) -> None:
    p = sub.add_parser(
        "gi",
        help="build the 16-bit geometry image of a mesh and measure its error",
        description=(
            "Parameterize MESH (as `sgi param`), resample its positions onto a W x H grid, "
            "quantize to 16 bits per channel and reconstruct. Reports d_r and d_H of the "
            "lossless GI against the input (unit-cube units). With --out writes gi.png "
            "(16-bit RGB, range in a private header chunk), normals.png and grid.ply "
            "(the image's closed grid mesh, in the input's units) and sideinfo.npz (what the "
            "decoder needs besides the image to rebuild the input's connectivity: each "
            "vertex's (u, v), the cut-disk vertices and their quantized positions)."
        ),
    )
    add_cut_arguments(p)
    p.add_argument(
        "--res",
        nargs="+",
        default=["512"],
        metavar="N|WxH",
        help="image width (around the model) x height (along it), or N for N x N; default 512",
    )
    p.add_argument("--out", metavar="DIR", help="write gi.png, normals.png and grid.ply here")
    p.set_defaults(func=run)


def run(args):
    tokens = size_tokens(args.res)
    if len(tokens) != 1:
        raise SGIError(f"--res: one image, one N or WxH, not {' '.join(args.res)}")
    width, height = parse_size(tokens[0], 2, 16384)
    out = prepare_out_dir(args.out)
    mesh, param = parameterize_from_args(args)
    V = mesh.unit_vertices
    gi = geometry_image(param, V, width, height)
    errors = compare(V, gi.reconstruction, mesh.faces)
    diag = float(np.linalg.norm(V.max(axis=0) - V.min(axis=0)))
    result = {
        "mesh": args.mesh,
        "width": width,
        "height": height,
        "modulus": param.modulus,
        "square_pixel_height": int(round(width * param.modulus)),
        **errors,
        "d_r_over_diagonal": errors["d_r"] / diag,
        "removed_vertices": int(len(param.cut.removed)),
        "parameterization_seconds": param.seconds,
    }
    if out is not None:
        png = gi.gi.to_png()
        normals = encode_png(normal_map(gi.positions))
        GV, GF = grid_mesh(gi.positions)
        side = io.BytesIO()
        np.savez_compressed(
            side,
            kept=param.cut.kept,
            vertex_uv=param.vertex_uv,
            removed=param.cut.removed,
            removed_positions_unit=gi.removed_positions,
            faces=mesh.faces,
            ends=np.array(param.cut.ends),
            modulus=param.modulus,
        )
        out.mkdir(parents=True, exist_ok=True)
        write_atomic(out / "gi.png", png)
        write_atomic(out / "normals.png", normals)
        write_atomic(out / "sideinfo.npz", side.getvalue())
        save_mesh(out / "grid.ply", mesh.normalization.from_unit(GV), GF)
        names = ("gi.png", "normals.png", "grid.ply", "sideinfo.npz")
        result["files"] = [str(out / n) for n in names]
    if not args.json:
        print_report(
            f"{args.mesh}: {width} x {height} 16-bit GI, d_r {errors['d_r']:.3e} "
            f"({errors['psnr_db']:.1f} dB), d_H {errors['d_H']:.3e}"
        )
    return result
