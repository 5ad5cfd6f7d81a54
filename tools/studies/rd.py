"""``sgi study rd MESH --out DIR``: rate-distortion of GI against SGI (the paper's Fig. 7 and 8).

One parameterization and one eigen-solve serve every configuration; each
configuration is encoded at every budget with the split search of
:func:`common.codec.encode_model`, and its decode measured against the mesh
(d_r and PSNR, d_H and 10 log10(1/d_H)).  Every budget is in bits per pixel
of the largest top layer among the configurations (512 x 512 in the paper's
Fig. 8), so a GI-256 and a GI-512 at one budget get the same bytes.

Every codec is also measured with one figure that needs no shared
connectivity (:func:`common.metrics.surface_distance`: symmetric
point-to-surface RMS and Hausdorff distance from area-weighted samples on
both surfaces, unit-cube units, seeded), and with it the project's default
quality measure, the normal angle (``normal_db`` = 20 log10(pi / RMS angle
between the normals at closest points), :func:`common.metrics.normal_db`):
GI and SGI decoded at the input's vertices, their grid mesh (what a
grid-only file decodes to, ``grid_*``), and the baseline a user would
pick instead, Draco on the decimated original
(:func:`common.draco.encode_to_budget`), whose whole file gets the same
byte budget as the layers.  The split search minimizes ``--objective``
(default the normal angle, d_H the paper's).  Writes ``rd.csv``,
``rd_psnr.png``, ``rd_dH.png``, ``rd_normal.png``, ``rd_p2s.png`` and
``strip.png`` (renders at three budgets) into DIR.
"""

from __future__ import annotations

import csv
import io
import math
import time

import numpy as np

from sgi.codec import model as codec
from sgi.codec.constants import FILE_TILE_SIZE
from sgi.codec.geometry_image import grid_mesh
from sgi.codec.lowpass import low_pass_layers
from sgi.codec.metrics import compare, normal_db, surface_distance
from sgi.codec.png import encode_png
from sgi.codec.spectrum import manifold_harmonics
from sgi.errors import SGIError
from sgi.files import staged_output
from sgi.progress import Progress
from sgi.tools.arguments import add_cache_argument
from sgi.tools.encode import lowpass_method
from sgi.tools.param import add_cut_arguments, parameterize_from_args
from sgi.tools.studies import draco
from sgi.tools.studies import table1 as study_table1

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
    "normal_rms",
    "normal_db",
    "p2s_rms",
    "hausdorff",
    "file_bytes",
    "grid_p2s_rms",
    "grid_hausdorff",
    "grid_normal_rms",
    "grid_normal_db",
    "grid_file_bytes",
    "total_bytes",
    "bits_per_vertex",
    "draco_bits",
    "draco_faces",
    "objective",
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
            "Encode MESH as every configuration at every budget (bits per pixel of the largest "
            "top layer among the configurations), decode, and measure d_r, PSNR, d_H and 10 "
            "log10(1/d_H), the normal angle 20 log10(pi / RMS angle) and the point-to-surface "
            "distances against MESH. Configurations are gi:N[xM] or sgi:EPS[,EPS...]:R1/R2/... "
            "(R as N or WxH). Writes rd.csv, rd_psnr.png, rd_dH.png, rd_normal.png, rd_p2s.png "
            "and strip.png (renders at the lowest, a middle and the highest budget) into --out."
        ),
    )
    add_cut_arguments(p)
    p.add_argument("--out", required=True, metavar="DIR", help="directory for CSV and plots")
    p.add_argument(
        "--budget-scope",
        choices=codec.BUDGET_SCOPES,
        default="total",
        help="total (default): each budget is the whole grid-only file of GI and SGI (header "
        "and layers, as `sgi encode` writes it) and the whole Draco file, and the plots' axis "
        "is the whole file's bits per top-layer pixel; layers: the layer codestreams only "
        "(the paper's bpp), Draco given the layers' bytes",
    )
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
    p.add_argument(
        "--tile-size",
        type=int,
        default=FILE_TILE_SIZE,
        help=f"JPEG 2000 tile side, 0 for one tile per layer (default {FILE_TILE_SIZE}; "
        "the streaming slices use 128)",
    )
    p.add_argument(
        "--split-steps",
        type=int,
        default=4,
        help="split search in multiples of 1/STEPS of the budget (default 4)",
    )
    p.add_argument(
        "--objective",
        choices=codec.OBJECTIVES,
        default="normal",
        help="what the split search minimizes: normal (RMS normal angle, default), d_H (the "
        "paper's), d_r, p2s",
    )
    p.add_argument("--m-max", type=int, help="eigenfunctions to compute (default as `sgi encode`)")
    add_cache_argument(p)
    p.add_argument(
        "--no-draco", action="store_true", help="skip the Draco baseline (decimated original)"
    )
    p.add_argument(
        "--draco-bits",
        type=int,
        nargs="+",
        default=list(draco.DEFAULT_QUANTIZATION_BITS),
        metavar="BITS",
        help="Draco quantization bits to search (default "
        f"{' '.join(map(str, draco.DEFAULT_QUANTIZATION_BITS))})",
    )
    p.add_argument(
        "--samples",
        type=int,
        default=20000,
        help="surface samples a side for the point-to-surface figures (default 20000)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the surface samples (default 0)")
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
    if not 100 <= args.samples <= 10**6:
        raise SGIError(f"--samples must be 100..1000000, not {args.samples}")
    if any(not 4 <= b <= 24 for b in args.draco_bits):
        raise SGIError(f"--draco-bits must be 4..24, got {args.draco_bits}")
    budgets = sorted(set(args.bpp))
    with staged_output(args.out) as scratch:
        mesh, param = parameterize_from_args(args)
        basis = None
        # The layers' low-pass reconstructions as `sgi encode` computes them: the
        # exact basis up to DENSE_LIMIT vertices or with --m-max, else the filter
        # (one per set of tolerances; 1000 eigenpairs miss eps 0.0075 on armadillo).
        method = lowpass_method("auto", mesh.n_vertices, args.m_max)
        filtered = {}
        if method == "exact" and any(c["kind"] == "sgi" for c in configs):
            m = args.m_max or mesh.n_vertices
            progress = Progress("eigen-solve")
            basis = manifold_harmonics(
                mesh, min(m, mesh.n_vertices), cache_dir=args.cache_dir, progress=progress
            )
            progress.done(f"{basis.size} eigenpairs" + (" (cached)" if basis.cached else ""))
        rows, decodes = [], {}
        # Budgets are bits per pixel of the largest top layer (as Draco's below).
        pixels = max(w * h for c in configs for w, h in c["res"])
        progress = Progress("rd study")
        total = len(configs) * len(budgets)
        for ci, config in enumerate(configs):
            layers = basis
            if config["kind"] == "sgi" and method == "filter":
                key = tuple(config["eps"])
                if key not in filtered:
                    progress_lp = Progress("low-pass filter")
                    filtered[key] = low_pass_layers(mesh, key, progress=progress_lp)
                    progress_lp.done(f"m {filtered[key].counts}")
                layers = filtered[key]
            prepared = codec.prepare_model(
                mesh,
                param,
                config["res"],
                layers if config["kind"] == "sgi" else None,
                config["eps"],
            )
            for bi, bpp in enumerate(budgets):
                row = {"mesh": args.mesh, "config": config["name"], "kind": config["kind"]}
                row["bpp_target"] = bpp
                row["target_bytes"] = int(round(bpp * pixels / 8.0))
                row["objective"] = args.objective
                start = time.perf_counter()
                total_scope = args.budget_scope == "total"
                try:
                    encode = codec.encode_total if total_scope else codec.encode_model
                    enc = encode(
                        prepared,
                        row["target_bytes"],
                        *((True, True) if total_scope else ()),  # grid-only, compact
                        tile_size=args.tile_size or None,
                        split_steps=args.split_steps,
                        objective=args.objective,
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
                        **_surface_figures(mesh, enc, args.samples, args.seed),
                    )
                    # The grid-only file `sgi encode` writes: what a total budget counts.
                    row["total_bytes"] = row["grid_file_bytes"]
                    row["bits_per_vertex"] = 8.0 * row["total_bytes"] / mesh.n_vertices
                    counted = row["total_bytes"] if total_scope else enc.layer_bytes
                    row["bpp"] = 8.0 * counted / pixels
                    decodes[(config["name"], bpp)] = (enc.vertices, mesh.faces)
                row["seconds"] = time.perf_counter() - start
                rows.append(row)
                progress(ci * len(budgets) + bi + 1, total, f"{config['name']} at {bpp:g} bpp")
        progress.done(f"{len(rows)} encodes")
        names = [c["name"] for c in configs]
        if not args.no_draco:
            # The same byte budget as the layers.
            progress = Progress("draco baseline")
            for bi, bpp in enumerate(budgets):
                row = {"mesh": args.mesh, "config": "Draco", "kind": "draco", "bpp_target": bpp}
                row["target_bytes"] = int(round(bpp * pixels / 8.0))
                start = time.perf_counter()
                try:
                    result = draco.encode_to_budget(
                        mesh.unit_vertices,
                        mesh.faces,
                        row["target_bytes"],
                        rng_seed=args.seed,
                        quantization_bits=args.draco_bits,
                        samples=args.samples,
                    )
                except SGIError as exc:
                    row["error"] = str(exc)
                else:
                    row.update(
                        layer_bytes=len(result.data),
                        file_bytes=len(result.data),
                        total_bytes=len(result.data),
                        bits_per_vertex=8.0 * len(result.data) / mesh.n_vertices,
                        bpp=8.0 * len(result.data) / pixels,
                        p2s_rms=result.distance["p2s_rms"],
                        hausdorff=result.distance["hausdorff"],
                        **_normal_figures(result.distance),
                        draco_bits=result.quantization_bits,
                        draco_faces=result.faces_kept,
                        encodes=result.encodes,
                    )
                    decodes[("Draco", bpp)] = (result.vertices, result.faces)
                row["seconds"] = time.perf_counter() - start
                rows.append(row)
                progress(bi + 1, len(budgets), f"at {bpp:g} bpp")
            progress.done(f"{len(budgets)} budgets")
            names.append("Draco")
        _write_csv(scratch / "rd.csv", rows)
        _plot(scratch, rows, names, args.mesh, args.budget_scope)
        files = ["rd.csv", "rd_psnr.png", "rd_dH.png", "rd_normal.png", "rd_p2s.png"]
        if not args.no_renders and decodes:
            strip = _strip(mesh, decodes, names, budgets)
            (scratch / "strip.png").write_bytes(encode_png(strip))
            files.append("strip.png")
    summary = _summary(rows, budgets)
    result = {
        "mesh": args.mesh,
        "out": str(args.out),
        "files": files,
        "rows": rows,
        **summary,
    }
    if not args.json:  # the report: stdout (issue 16); the JSON is one with --json
        print(_table(rows))
    return result


def _write_csv(path, rows) -> None:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=CSV_FIELDS, extrasaction="ignore")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: row.get(k, "") for k in CSV_FIELDS})
    path.write_text(buf.getvalue())


_XLABEL = {
    "layers": "bits per pixel (top layer; layers only)",
    "total": "bits per pixel (top layer; whole file: header and layers, Draco's whole file)",
}


def _plot(directory, rows, names, mesh_name, scope: str = "layers") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    for key, ylabel, fname, log in (
        ("psnr_db", "PSNR = 20 log10(1/d_r) (dB)", "rd_psnr.png", False),
        ("d_H", "d_H (unit cube)", "rd_dH.png", True),
        ("normal_db", "normal angle 20 log10(pi / RMS angle) (dB)", "rd_normal.png", False),
    ):
        fig, ax = plt.subplots(figsize=(5.5, 4), constrained_layout=True)
        for i, name in enumerate(names):
            ok = [r for r in rows if r["config"] == name and r.get(key) is not None]
            if ok:
                x, y = [r["bpp"] for r in ok], [r[key] for r in ok]
                ax.plot(x, y, "o-", color=f"C{i}", label=name)
            grid = [r for r in ok if r.get(f"grid_{key}") is not None]
            if grid:
                ax.plot(
                    [r["bpp"] for r in grid],
                    [r[f"grid_{key}"] for r in grid],
                    "x--",
                    color=f"C{i}",
                    label=f"{name} grid mesh",
                )
        if log:
            ax.set_yscale("log")
        ax.set(xlabel=_XLABEL[scope], ylabel=ylabel, title=str(mesh_name))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
        fig.savefig(directory / fname, dpi=110)
        plt.close(fig)
    # Connectivity-free: every codec, and the grid meshes (dashed) of GI and SGI.
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), constrained_layout=True)
    for ax, key, ylabel in (
        (axes[0], "p2s_rms", "point-to-surface RMS (unit cube)"),
        (axes[1], "hausdorff", "Hausdorff distance (unit cube)"),
    ):
        for i, name in enumerate(names):
            ok = [r for r in rows if r["config"] == name and r.get(key) is not None]
            if not ok:
                continue
            color = f"C{i}"
            ax.plot([r["bpp"] for r in ok], [r[key] for r in ok], "o-", color=color, label=name)
            grid = [r for r in ok if r.get(f"grid_{key}") is not None]
            if grid:
                ax.plot(
                    [r["bpp"] for r in grid],
                    [r[f"grid_{key}"] for r in grid],
                    "x--",
                    color=color,
                    label=f"{name} grid mesh",
                )
        ax.set_yscale("log")
        ax.set(xlabel=_XLABEL[scope], ylabel=ylabel, title=str(mesh_name))
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.savefig(directory / "rd_p2s.png", dpi=110)
    plt.close(fig)


def _strip(mesh, decodes, names, budgets, size: int = 220) -> np.ndarray:
    """``(rows * size, 3 * size, 3) uint8``: one row per configuration, three budgets."""
    from PIL import Image, ImageDraw

    from sgi.render import render_mesh

    done = sorted({b for (_, b) in decodes})
    picks = sorted({done[0], done[len(done) // 2], done[-1]})
    tiles = []
    for name in names:
        row = []
        for bpp in picks:
            if (name, bpp) in decodes:
                unit, faces = decodes[(name, bpp)]
                V = mesh.normalization.from_unit(unit)
                pixels = render_mesh(V, faces, size=(size, size), view_direction=(1, 0.5, 1))
            else:
                pixels = np.full((size, size, 3), 255, np.uint8)
            image = Image.fromarray(pixels)
            ImageDraw.Draw(image).text((4, 4), f"{name} {bpp:g} bpp", fill=(0, 0, 0))
            row.append(np.asarray(image))
        tiles.append(np.concatenate(row, axis=1))
    return np.concatenate(tiles, axis=0)


def _summary(rows, budgets) -> dict:
    """Per budget, the configuration of least d_H, of highest normal-angle dB and of least
    point-to-surface RMS and Hausdorff distance; the budgets where an SGI beats every GI
    (d_H, and the normal angle) and Draco (p2s)."""
    best, best_p2s, best_hausdorff, sgi_wins, sgi_beats_draco = {}, {}, {}, [], []
    best_normal, sgi_wins_normal = {}, []
    for bpp in budgets:
        ok = [r for r in rows if r["bpp_target"] == bpp and "error" not in r]
        with_normal = [r for r in ok if r.get("normal_db") is not None]
        if with_normal:
            best_normal[f"{bpp:g}"] = max(with_normal, key=lambda r: r["normal_db"])["config"]
            gi = [r["normal_db"] for r in with_normal if r["kind"] == "gi"]
            sgi = [r["normal_db"] for r in with_normal if r["kind"] == "sgi"]
            if gi and sgi and max(sgi) > max(gi):
                sgi_wins_normal.append(bpp)
        with_dh = [r for r in ok if r.get("d_H") is not None]
        if with_dh:
            best[f"{bpp:g}"] = min(with_dh, key=lambda r: r["d_H"])["config"]
            gi = [r["d_H"] for r in with_dh if r["kind"] == "gi"]
            sgi = [r["d_H"] for r in with_dh if r["kind"] == "sgi"]
            if gi and sgi and min(sgi) < min(gi):
                sgi_wins.append(bpp)
        with_p2s = [r for r in ok if r.get("p2s_rms") is not None]
        if with_p2s:
            best_p2s[f"{bpp:g}"] = min(with_p2s, key=lambda r: r["p2s_rms"])["config"]
            best_hausdorff[f"{bpp:g}"] = min(with_p2s, key=lambda r: r["hausdorff"])["config"]
            sgi = [r["p2s_rms"] for r in with_p2s if r["kind"] == "sgi"]
            dr = [r["p2s_rms"] for r in with_p2s if r["kind"] == "draco"]
            if sgi and dr and min(sgi) < min(dr):
                sgi_beats_draco.append(bpp)
    return {
        "least_d_H": best,
        "highest_normal_db": best_normal,
        "least_p2s_rms": best_p2s,
        "least_hausdorff": best_hausdorff,
        "sgi_lower_d_H_at_bpp": sgi_wins,
        "sgi_higher_normal_db_at_bpp": sgi_wins_normal,
        "sgi_lower_p2s_than_draco_at_bpp": sgi_beats_draco,
    }


def _surface_figures(mesh, enc: codec.EncodedModel, samples: int, seed: int) -> dict:
    """Point-to-surface figures of an encoding: at the input's vertices and as its grid mesh.

    Also the file sizes: the full ``.sgi`` and the grid-only one.
    """
    V, F = mesh.unit_vertices, mesh.faces
    at_vertices = surface_distance(V, F, enc.vertices, F, np.random.default_rng(seed), samples)
    images = [
        None if e is None else q.image(e.decoded)
        for q, e in zip(enc.prepared.quantized, enc.encodings, strict=True)
    ]
    removed = [q.removed_values() for q in enc.prepared.quantized]
    _, image = codec.reconstruct_vertices(enc.prepared.layout, images, removed)
    gV, gF = grid_mesh(image)
    as_grid = surface_distance(V, F, gV, gF, np.random.default_rng(seed), samples)
    return {
        "p2s_rms": at_vertices["p2s_rms"],
        "hausdorff": at_vertices["hausdorff"],
        **_normal_figures(at_vertices),
        "file_bytes": len(bytes(codec.to_container(enc))),
        "grid_p2s_rms": as_grid["p2s_rms"],
        "grid_hausdorff": as_grid["hausdorff"],
        **_normal_figures(as_grid, "grid_"),
        "grid_file_bytes": len(bytes(codec.to_container(enc, grid_only=True, compact=True))),
    }


def _normal_figures(distance: dict, prefix: str = "") -> dict:
    """``{prefix}normal_rms`` (radians) and ``{prefix}normal_db`` of a
    :func:`~common.metrics.surface_distance` result."""
    angle = distance["normal_rms"]
    return {f"{prefix}normal_rms": angle, f"{prefix}normal_db": normal_db(angle)}


def _table(rows) -> str:
    lines = [
        f"{'config':>18} {'bpp':>6} {'bytes':>7} {'PSNR':>7} {'d_H':>10} {'normal':>7} "
        f"{'p2s RMS':>10} "
        f"{'Hausdorff':>10} {'grid p2s':>10} split / Draco bits, faces"
    ]

    def num(value, spec):
        return f"{'-':>10}" if value is None else format(value, spec)

    for r in rows:
        if "error" in r:
            lines.append(f"{r['config']:>18} {r['bpp_target']:6.2f} failed: {r['error'][:60]}")
            continue
        extra = (
            f"{r['draco_bits']} bits, {r['draco_faces']} faces"
            if r["kind"] == "draco"
            else r["split"]
        )
        psnr_text = f"{'-':>7}" if r.get("psnr_db") is None else f"{r['psnr_db']:7.2f}"
        lines.append(
            f"{r['config']:>18} {r['bpp']:6.3f} {r['layer_bytes']:7d} {psnr_text} "
            f"{num(r.get('d_H'), '10.4e')} {num(r.get('normal_db'), '7.2f')} "
            f"{num(r.get('p2s_rms'), '10.4e')} "
            f"{num(r.get('hausdorff'), '10.4e')} {num(r.get('grid_p2s_rms'), '10.4e')} {extra}"
        )
    return "\n".join(lines)
