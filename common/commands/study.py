"""``sgi study rd MESH --out DIR``: rate-distortion of GI against SGI (the paper's Fig. 7 and 8).

One parameterization and one eigen-solve serve every configuration; each
configuration is encoded at every budget with the split search of
:func:`common.codec.encode_model`, and its decode measured against the mesh
(d_r and PSNR, d_H and 10 log10(1/d_H)).  Writes ``rd.csv``, ``rd_psnr.png``,
``rd_dH.png`` and ``strip.png`` (renders at three budgets) into DIR.
"""

from __future__ import annotations

import csv
import io
import math
import sys
import time

import numpy as np

from .. import codec
from ..constants import JP2K_DEFAULT_TILE_SIZE
from ..errors import SGIError
from ..geometry_image import png_bytes_rgb8
from ..metrics import compare
from ..outputs import staged_output
from ..progress import Progress
from ..spectrum import DENSE_LIMIT, manifold_harmonics
from . import add_cache_argument, study_table1
from .param import add_cut_arguments, parameterize_from_args

#: The paper's Fig. 8: GI 512 x 512 and two 2-layer SGIs with eps_1 = 0.0075.
DEFAULT_CONFIGS = ("gi:512", "sgi:0.0075:256/512", "sgi:0.0075:512/512")
DEFAULT_BPP = (0.1, 0.2, 0.4, 0.8, 1.4, 2.0)
CSV_FIELDS = (
    "mesh",
    "config",
    "kind",
    "bpp_target",
    "target_bytes",
    "layer_bytes",
    "bpp",
    "split",
    "d_r",
    "psnr_db",
    "d_H",
    "curvature_db",
    "encodes",
    "seconds",
    "error",
)


def register(sub) -> None:
    study = sub.add_parser(
        "study",
        help="studies: rd (rate-distortion, Fig. 7 and 8), table1 (loss and protection, Table 1)",
        description="The paper's experiments, each writing CSV, tables and plots into --out.",
    )
    studies = study.add_subparsers(dest="study", required=True, metavar="STUDY")
    p = studies.add_parser(
        "rd",
        help="rate-distortion of GI against SGI (the paper's Fig. 7 and 8)",
        description=(
            "Encode MESH as every configuration at every budget (bits of all layers per "
            "pixel of the top layer), decode, and measure d_r, PSNR, d_H and 10 log10(1/d_H) "
            "against MESH. Configurations are gi:N[xM] or sgi:EPS[,EPS...]:R1/R2/... (R as N "
            "or WxH). Writes rd.csv, rd_psnr.png, rd_dH.png and strip.png (renders at the "
            "lowest, a middle and the highest budget) into --out."
        ),
    )
    add_cut_arguments(p)
    p.add_argument("--out", required=True, metavar="DIR", help="directory for CSV and plots")
    p.add_argument(
        "--configs",
        nargs="+",
        default=list(DEFAULT_CONFIGS),
        metavar="CONFIG",
        help=f"configurations (default {' '.join(DEFAULT_CONFIGS)})",
    )
    p.add_argument(
        "--bpp",
        type=float,
        nargs="+",
        default=list(DEFAULT_BPP),
        help=f"budgets in bits per pixel (default {' '.join(map(str, DEFAULT_BPP))})",
    )
    p.add_argument("--tile-size", type=int, default=JP2K_DEFAULT_TILE_SIZE, help="0: one tile")
    p.add_argument(
        "--split-steps",
        type=int,
        default=4,
        help="split search in multiples of 1/STEPS of the budget (default 4)",
    )
    p.add_argument("--m-max", type=int, help="eigenfunctions to compute (default as `sgi encode`)")
    add_cache_argument(p)
    p.add_argument("--no-renders", action="store_true", help="skip strip.png")
    p.set_defaults(func=run)
    study_table1.register(studies)


def parse_config(text: str) -> dict:
    """``gi:512``, ``gi:366x600``, ``sgi:0.0075:256/512`` -> a configuration dict."""

    def res(token: str) -> tuple[int, int]:
        parts = token.lower().split("x")
        try:
            w, h = (int(parts[0]),) * 2 if len(parts) == 1 else tuple(map(int, parts))
        except ValueError:
            raise SGIError(f"--configs {text!r}: {token!r} is not N or WxH") from None
        if not (8 <= w <= 8192 and 8 <= h <= 8192):
            raise SGIError(f"--configs {text!r}: {token} out of 8..8192")
        return w, h

    fields = text.split(":")
    if fields[0] == "gi" and len(fields) == 2:
        return {"name": f"GI-{fields[1]}", "kind": "gi", "eps": [], "res": [res(fields[1])]}
    if fields[0] == "sgi" and len(fields) == 3:
        try:
            eps = [float(e) for e in fields[1].split(",")]
        except ValueError:
            raise SGIError(f"--configs {text!r}: tolerances must be numbers") from None
        resolutions = [res(r) for r in fields[2].split("/")]
        if len(resolutions) != len(eps) + 1:
            raise SGIError(f"--configs {text!r}: {len(eps) + 1} layers need as many resolutions")
        if any(not (math.isfinite(e) and e > 0) for e in eps):
            raise SGIError(f"--configs {text!r}: tolerances must be positive")
        return {"name": f"SGI-{fields[2]}", "kind": "sgi", "eps": eps, "res": resolutions}
    raise SGIError(f"--configs {text!r}: expected gi:N or sgi:EPS:R1/R2")


def run(args):
    configs = [parse_config(c) for c in args.configs]
    if any(not (math.isfinite(b) and b > 0) for b in args.bpp):
        raise SGIError(f"--bpp must be positive, got {args.bpp}")
    if not 1 <= args.split_steps <= 32:
        raise SGIError(f"--split-steps must be 1..32, not {args.split_steps}")
    if args.tile_size < 0:
        raise SGIError(f"--tile-size must be >= 0, not {args.tile_size}")
    budgets = sorted(set(args.bpp))
    with staged_output(args.out) as scratch:
        mesh, param = parameterize_from_args(args)
        basis = None
        if any(c["kind"] == "sgi" for c in configs):
            m = args.m_max or (mesh.n_vertices if mesh.n_vertices <= DENSE_LIMIT else 1000)
            progress = Progress("eigen-solve")
            basis = manifold_harmonics(
                mesh, min(m, mesh.n_vertices), cache_dir=args.cache_dir, progress=progress
            )
            progress.done(f"{basis.size} eigenpairs" + (" (cached)" if basis.cached else ""))
        rows, decodes = [], {}
        progress = Progress("rd study")
        total = len(configs) * len(budgets)
        for ci, config in enumerate(configs):
            prepared = codec.prepare_model(
                mesh,
                param,
                config["res"],
                basis if config["kind"] == "sgi" else None,
                config["eps"],
            )
            for bi, bpp in enumerate(budgets):
                row = {"mesh": args.mesh, "config": config["name"], "kind": config["kind"]}
                row["bpp_target"] = bpp
                row["target_bytes"] = codec.budget_bytes(prepared, bpp=bpp)
                start = time.perf_counter()
                try:
                    enc = codec.encode_model(
                        prepared,
                        row["target_bytes"],
                        tile_size=args.tile_size or None,
                        split_steps=args.split_steps,
                    )
                except SGIError as exc:
                    row["error"] = str(exc)
                else:
                    figures = compare(mesh.unit_vertices, enc.vertices, mesh.faces)
                    row.update(
                        layer_bytes=enc.layer_bytes,
                        bpp=enc.bpp,
                        split="/".join(f"{s:g}" for s in enc.split),
                        encodes=enc.search.encodes,
                        **figures,
                    )
                    decodes[(config["name"], bpp)] = enc.vertices
                row["seconds"] = time.perf_counter() - start
                rows.append(row)
                progress(ci * len(budgets) + bi + 1, total, f"{config['name']} at {bpp:g} bpp")
        progress.done(f"{len(rows)} encodes")
        _write_csv(scratch / "rd.csv", rows)
        _plot(scratch, rows, [c["name"] for c in configs], args.mesh)
        files = ["rd.csv", "rd_psnr.png", "rd_dH.png"]
        if not args.no_renders and decodes:
            strip = _strip(mesh, decodes, [c["name"] for c in configs], budgets)
            (scratch / "strip.png").write_bytes(png_bytes_rgb8(strip))
            files.append("strip.png")
    summary = _summary(rows, budgets)
    result = {
        "mesh": args.mesh,
        "out": str(args.out),
        "files": files,
        "rows": rows,
        **summary,
    }
    print(_table(rows), file=sys.stderr)
    return result


def _write_csv(path, rows) -> None:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=CSV_FIELDS, extrasaction="ignore")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: row.get(k, "") for k in CSV_FIELDS})
    path.write_text(buf.getvalue())


def _plot(directory, rows, names, mesh_name) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    for key, ylabel, fname, log in (
        ("psnr_db", "PSNR = 20 log10(1/d_r) (dB)", "rd_psnr.png", False),
        ("d_H", "d_H (unit cube)", "rd_dH.png", True),
    ):
        fig, ax = plt.subplots(figsize=(5.5, 4), constrained_layout=True)
        for name in names:
            ok = [r for r in rows if r["config"] == name and "error" not in r]
            if ok:
                ax.plot([r["bpp"] for r in ok], [r[key] for r in ok], "o-", label=name)
        if log:
            ax.set_yscale("log")
        ax.set(xlabel="bits per pixel (top layer)", ylabel=ylabel, title=str(mesh_name))
        ax.grid(alpha=0.3)
        ax.legend()
        fig.savefig(directory / fname, dpi=110)
        plt.close(fig)


def _strip(mesh, decodes, names, budgets, size: int = 220) -> np.ndarray:
    """``(rows * size, 3 * size, 3) uint8``: one row per configuration, three budgets."""
    from PIL import Image, ImageDraw

    from ..render import render_mesh

    done = sorted({b for (_, b) in decodes})
    picks = sorted({done[0], done[len(done) // 2], done[-1]})
    tiles = []
    for name in names:
        row = []
        for bpp in picks:
            if (name, bpp) in decodes:
                V = mesh.normalization.from_unit(decodes[(name, bpp)])
                pixels = render_mesh(V, mesh.faces, size=(size, size), view_direction=(1, 0.5, 1))
            else:
                pixels = np.full((size, size, 3), 255, np.uint8)
            image = Image.fromarray(pixels)
            ImageDraw.Draw(image).text((4, 4), f"{name} {bpp:g} bpp", fill=(0, 0, 0))
            row.append(np.asarray(image))
        tiles.append(np.concatenate(row, axis=1))
    return np.concatenate(tiles, axis=0)


def _summary(rows, budgets) -> dict:
    """Per budget, the configuration of least d_H; where an SGI beats every GI."""
    best, sgi_wins = {}, []
    for bpp in budgets:
        ok = [r for r in rows if r["bpp_target"] == bpp and "error" not in r]
        if not ok:
            continue
        winner = min(ok, key=lambda r: r["d_H"])
        best[f"{bpp:g}"] = winner["config"]
        gi = [r["d_H"] for r in ok if r["kind"] == "gi"]
        sgi = [r["d_H"] for r in ok if r["kind"] == "sgi"]
        if gi and sgi and min(sgi) < min(gi):
            sgi_wins.append(bpp)
    return {"least_d_H": best, "sgi_lower_d_H_at_bpp": sgi_wins}


def _table(rows) -> str:
    lines = [f"{'config':>18} {'bpp':>6} {'bytes':>7} {'PSNR':>7} {'d_H':>10} split"]
    for r in rows:
        if "error" in r:
            lines.append(f"{r['config']:>18} {r['bpp_target']:6.2f} failed: {r['error'][:60]}")
        else:
            lines.append(
                f"{r['config']:>18} {r['bpp']:6.3f} {r['layer_bytes']:7d} {r['psnr_db']:7.2f} "
                f"{r['d_H']:10.4e} {r['split']}"
            )
    return "\n".join(lines)
