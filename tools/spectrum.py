"""``sgi spectrum MESH``: manifold harmonics, the tolerance rule, reconstructions."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from sgi.codec.laplacian import MASS_KINDS
from sgi.codec.mesh import load_mesh, save_mesh
from sgi.codec.metrics import compare
from sgi.codec.spectrum import coefficient_magnitudes, harmonics_for_tolerances, spectrum_report
from sgi.errors import SGIError
from sgi.files import check_output_dir, staged_output
from sgi.progress import Progress
from sgi.tools.arguments import add_cache_argument, add_mesh_arguments, print_report
from sgi.tools.ticker import ticking


def register(sub) -> None:
    p = sub.add_parser(
        "spectrum",
        help="manifold harmonics of a mesh and the number of eigenfunctions per tolerance",
        description=(
            "Compute the first M eigenfunctions of the cotangent Laplace-Beltrami operator of "
            "MESH (normalized to the unit cube), transform x, y, z, and apply the tolerance "
            "rule of the paper's section 3.3: for each EPS the smallest m whose reconstruction "
            "is within EPS of every vertex. Eigenpairs are cached on disk, so a second run on "
            "the same mesh does not solve again."
        ),
    )
    add_mesh_arguments(p)
    p.add_argument(
        "--m",
        type=_count_or_auto,
        default=300,
        metavar="M|auto",
        help="number of eigenfunctions to compute (default 300), or auto: as many as the "
        "tolerances need (predicted by the low-pass filter's cutoff, grown until each is met)",
    )
    p.add_argument(
        "--eps",
        type=float,
        nargs="+",
        default=[0.04, 0.01],
        metavar="EPS",
        help="tolerances in unit-cube units (default 0.04 0.01, as in the paper)",
    )
    p.add_argument(
        "--mass",
        choices=MASS_KINDS,
        default="barycentric",
        help="lumped mass matrix (default barycentric; see common/laplacian.py)",
    )
    p.add_argument(
        "--out",
        metavar="DIR",
        help="write reconstructions (PLY, input units), a coefficient plot (PNG) "
        "and spectrum.json into DIR",
    )
    add_cache_argument(p)
    p.add_argument("--no-cache", action="store_true", help="always solve; write no cache entry")
    p.add_argument("--json", action="store_true", help="print the result as JSON on stdout")
    p.add_argument(
        "--quiet", action="store_true", help="no progress (stderr) and no report (stdout)"
    )
    p.set_defaults(func=run)


def _count_or_auto(token: str) -> int | None:
    """``--m``: a count, or "auto" (None)."""
    if token.lower() == "auto":
        return None
    try:
        return int(token)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{token!r} is neither a number nor auto") from None


def _check_args(args) -> None:
    if args.m is not None and args.m < 1:
        raise SGIError(f"--m must be at least 1, not {args.m}")
    bad = [e for e in args.eps if not (math.isfinite(e) and e > 0)]
    if bad:
        raise SGIError(f"--eps must be positive and finite; got {bad[0]}")


def _plot_coefficients(path: Path, magnitudes: np.ndarray, values: np.ndarray, report) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 3.8), constrained_layout=True)
    k = np.arange(len(magnitudes))
    ax1.semilogy(k, np.maximum(magnitudes, 1e-16), lw=0.8)
    for level in report["tolerances"]:
        if level["m"] is not None:
            ax1.axvline(level["m"], color="C3", ls="--", lw=0.8)
            ax1.text(
                level["m"],
                ax1.get_ylim()[1],
                f" eps={level['eps']:g}\n m={level['m']}",
                va="top",
                fontsize=8,
                color="C3",
            )
    ax1.set(xlabel="k", ylabel="|(x~, y~, z~)_k|", title="MHT coefficient magnitudes")
    ax2.plot(k, values, lw=0.8)
    ax2.set(xlabel="k", ylabel="lambda_k", title="eigenvalues (unit-cube mesh)")
    fig.savefig(path, dpi=120)
    plt.close(fig)


def run(args):
    _check_args(args)
    if args.out:
        check_output_dir(args.out)
    quiet = args.quiet
    mesh = load_mesh(args.mesh, repair_mesh=args.repair)
    progress = Progress("eigen-solve", enabled=not quiet)
    for action in mesh.repairs:
        progress.note(f"repair: {action}")
    if args.m is not None and args.m > mesh.n_vertices:
        raise SGIError(f"--m {args.m} exceeds the mesh's {mesh.n_vertices} vertices")
    with ticking("eigen-solve", enabled=not quiet) as progress:
        basis = harmonics_for_tolerances(
            mesh,
            sorted(set(args.eps), reverse=True),
            m_max=args.m,
            mass=args.mass,
            cache_dir=args.cache_dir,
            use_cache=not args.no_cache,
            progress=progress,
        )
        progress.done("from cache" if basis.cached else f"{basis.size} eigenpairs")
    report = {"mesh": args.mesh, "mass": args.mass, **spectrum_report(mesh, basis, args.eps)}

    if args.out:
        unit = mesh.unit_vertices
        coefficients = basis.transform(unit)
        picks = sorted(
            {m for m in (10, 50, basis.size) if m <= basis.size}
            | {lv["m"] for lv in report["tolerances"] if lv["m"]}
        )
        written, recon = [], []
        with staged_output(args.out) as scratch:
            for m in picks:
                approx = basis.reconstruct(coefficients, m)
                name = f"reconstruction-m{m:04d}.ply"
                save_mesh(scratch / name, mesh.normalization.from_unit(approx), mesh.faces)
                recon.append({"m": m, "file": name, **compare(unit, approx, mesh.faces)})
                written.append(name)
            _plot_coefficients(
                scratch / "coefficients.png",
                coefficient_magnitudes(coefficients),
                basis.values,
                report,
            )
            written.append("coefficients.png")
            report["reconstructions"] = recon
            report["files"] = written + ["spectrum.json"]
            (scratch / "spectrum.json").write_text(json.dumps(report, indent=2))
        report["out"] = str(args.out)

    if not quiet:
        _print_report(report, warnings_only=args.json)
    return report


def _print_report(report, warnings_only: bool = False) -> None:
    """The report on stdout; with ``--json`` only warnings, on stderr."""
    if warnings_only:
        for lv in report["tolerances"]:
            if lv["m"] is None:
                print(
                    f"sgi spectrum: warning: eps {lv['eps']:g} not reached with "
                    f"{report['eigenfunctions']} eigenfunctions; raise --m",
                    file=sys.stderr,
                )
        return
    ev = report["eigenvalues"]
    lines = [
        f"{report['mesh']}: {report['vertices']} vertices, {report['eigenfunctions']} "
        f"eigenfunctions, lambda in [{ev['min']:.3g}, {ev['max']:.6g}]"
        + (" (cached)" if report["cached"] else f", solved in {report['solve_seconds']:.1f} s"),
    ]
    for lv in report["tolerances"]:
        if lv["m"] is None:
            lines.append(
                f"  eps {lv['eps']:g}: not reached with {report['eigenfunctions']} "
                f"eigenfunctions (best max residual {lv['best_max_residual']:.3g}); "
                "raise --m"
            )
        else:
            lines.append(
                f"  eps {lv['eps']:g}: m = {lv['m']} (max residual "
                f"{lv['max_residual']:.4g}, rms {lv['rms_residual']:.4g})"
            )
    for r in report.get("reconstructions", []):
        lines.append(
            f"  m = {r['m']:4d}: PSNR {r['psnr_db']:.2f} dB, "
            f"10log10(1/d_H) {r['curvature_db']:.2f} dB -> {r['file']}"
        )
    if "out" in report:
        lines.append(f"  wrote {len(report['files'])} files to {report['out']}")
    print_report("\n".join(lines))
