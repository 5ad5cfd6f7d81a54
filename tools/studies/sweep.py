"""``sgi sweep``: the whole system over real loopback sockets, at several loss rates.

For every codec (SGI, GI at the same bytes) and protection (UEP, EEP) one
``sgi-server`` runs; for every loss rate one ``sgi-netem`` sits in front of
each server, seeded; and ``--runs`` ``sgi-client`` processes request the
model through it, one after another.  Each client's final mesh is compared
with the original (10 log10(1/d_H), d_r in the unit cube), and its
``summary.json`` gives the time to the first preview.  Writes the two
encoded models (``models/``), ``sweep.csv``
(one row per client run), ``sweep.md`` (mean and standard deviation per
setting, with the loss the proxies measured; times are medians from the
request), ``sweep.png`` and the logs of
every process into --out.

The proxy gives each client its own Gilbert-Elliott channel seeded from
``(seed, client number)``, so with ``--parallel 1`` a sweep is reproduced
run for run; with more clients at once their numbering follows arrival.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import sys
from pathlib import Path

import numpy as np

from sgi.codec.mesh import DEFAULT_MESH, load_mesh
from sgi.codec.metrics import compare
from sgi.errors import SGIError
from sgi.files import staged_output
from sgi.quantities import parse_duration, parse_rate
from sgi.tools import launch

CODECS = ("sgi", "gi")
PROTECTIONS = ("uep", "eep")
CSV_FIELDS = (
    "codec",
    "protection",
    "loss",
    "burst",
    "run",
    "quality_db",
    "d_H",
    "d_r",
    "layers_used",
    "layers_total",
    "time_to_first_preview",
    "time_to_final_quality",
    "packets_received",
    "packets_lost",
    "packets_recovered",
    "slices_concealed",
    "end",
    "error",
)
#: Seconds a client may run past its --deadline before it is stopped.
CLIENT_TIMEOUT_MARGIN = 60.0


def register(sub) -> None:
    p = sub.add_parser(
        "sweep",
        help="server, lossy proxy and clients as processes on loopback, over loss rates",
        description=(
            "Encode MODEL as an SGI and as a GI of the same bytes, start one sgi-server per "
            "codec and protection (UEP, EEP), one seeded sgi-netem per loss rate in front of "
            "each, and run --runs sgi-clients through every proxy. Each client's final mesh "
            "is measured against MODEL (10 log10(1/d_H)), its summary gives the time to the "
            "first preview. Writes sweep.csv, sweep.md, sweep.png and every process's log "
            "into --out."
        ),
    )
    p.add_argument(
        "--model",
        default=str(DEFAULT_MESH),
        help="mesh file, or the stem of one in data/ or ../shared/meshes (default: Spot)",
    )
    p.add_argument("--out", required=True, metavar="DIR", help="directory for results and logs")
    p.add_argument(
        "--loss",
        type=float,
        nargs="+",
        default=[0.0, 0.02, 0.05, 0.12, 0.2],
        help="loss rates of the proxy (default 0 0.02 0.05 0.12 0.2)",
    )
    p.add_argument("--burst", type=float, default=2.0, help="mean loss-burst length (default 2)")
    p.add_argument("--runs", type=int, default=20, help="clients per setting (default 20)")
    p.add_argument("--codecs", nargs="+", choices=CODECS, default=list(CODECS))
    p.add_argument("--protection", nargs="+", choices=PROTECTIONS, default=list(PROTECTIONS))
    p.add_argument(
        "--bpp",
        type=float,
        default=4.0,
        help="layer bits per top-layer pixel (default 4: Spot's SGI keeps its three layers)",
    )
    p.add_argument(
        "--res",
        nargs="+",
        default=["64", "64", "128"],
        help="SGI layer resolutions (default 64 64 128); the GI gets the top one",
    )
    p.add_argument("--eps", type=float, nargs="+", help="SGI tolerances (default as sgi encode)")
    p.add_argument("--tile-size", type=int, default=32, help="GOM slice side (default 32)")
    p.add_argument("--rate", default="2Mbit", help="server send rate per client (default 2Mbit)")
    p.add_argument("--deadline", default="10s", help="client deadline (default 10s)")
    p.add_argument("--seed", type=int, default=1, help="proxy seed (default 1)")
    p.add_argument("--parallel", type=int, default=1, help="clients at once (default 1)")
    p.add_argument("--no-render", action="store_true", help="clients write no renders")
    p.add_argument("--json", action="store_true", help="print the summary as JSON on stdout")
    p.set_defaults(func=run)


def resolve_model(text: str) -> Path:
    """A mesh path, or a stem found in data/ or the shared meshes."""
    path = Path(text)
    if path.is_file():
        return path
    root = Path(__file__).resolve().parents[2]
    shared = Path(os.environ.get("SGI_SHARED_MESHES", root.parent / "shared" / "meshes"))
    for folder in (DEFAULT_MESH.parent, shared):
        for candidate in sorted(folder.glob(f"{text}.*")) if folder.is_dir() else []:
            return candidate
    bundled = DEFAULT_MESH.parent
    raise SGIError(
        f"--model {text!r}: no such file, nor a mesh of that name in {bundled} or {shared}"
    )


def _check(args) -> None:
    if not args.loss or any(not (0.0 <= x < 1.0) for x in args.loss):
        raise SGIError(f"--loss must be in [0, 1), got {args.loss}")
    if not (math.isfinite(args.burst) and args.burst >= 1.0):
        raise SGIError(f"--burst must be >= 1 packet, got {args.burst}")
    if not 1 <= args.runs <= 10000:
        raise SGIError(f"--runs must be 1..10000, not {args.runs}")
    if not 1 <= args.parallel <= 64:
        raise SGIError(f"--parallel must be 1..64, not {args.parallel}")
    if not (math.isfinite(args.bpp) and args.bpp > 0):
        raise SGIError(f"--bpp must be positive, got {args.bpp}")
    parse_rate(args.rate)
    parse_duration(args.deadline)


# --------------------------------------------------------------------------- processes


def _encode(mesh_path: Path, out: Path, args, gi: bool, log_dir: Path) -> None:
    argv = launch.python_module("sgi.tools.cli") + ["encode", str(mesh_path), "-o", str(out)]
    argv += ["--quiet", "--bpp", str(args.bpp), "--tile-size", str(args.tile_size)]
    if gi:
        argv += ["--gi", "--res", args.res[-1]]
    else:
        argv += ["--layers", str(len(args.res)), "--res", *args.res]
        if args.eps:
            argv += ["--eps", *map(str, args.eps)]
    log = log_dir / f"encode-{out.stem}.log"
    if launch.run(launch.Command(argv, log)).returncode != 0:
        raise SGIError(f"encoding {out.name} failed; see {log_dir}/encode-{out.stem}.log")


def _final_quality(original, client_dir: Path, summary: dict) -> dict:
    name = summary.get("final_mesh")
    if not name or not (client_dir / name).is_file():
        return {"quality_db": float("nan"), "d_H": float("nan"), "d_r": float("nan")}
    import trimesh

    mesh = trimesh.load(client_dir / name, process=False)
    if len(mesh.vertices) != original.n_vertices or not np.array_equal(mesh.faces, original.faces):
        raise SGIError(f"{client_dir / name}: not the connectivity of the original mesh")
    unit = original.normalization.to_unit(np.asarray(mesh.vertices, float))
    c = compare(original.unit_vertices, unit, original.faces)
    return {"quality_db": c["curvature_db"], "d_H": c["d_H"], "d_r": c["d_r"]}


# --------------------------------------------------------------------------- the sweep


def run(args):
    _check(args)
    mesh_path = resolve_model(args.model)
    original = load_mesh(mesh_path)
    deadline = parse_duration(args.deadline)
    stem = mesh_path.stem
    rows: list[dict] = []
    proxy_stats: list[dict] = []
    with staged_output(args.out) as scratch:
        logs = scratch / "logs"
        models = scratch / "models"
        logs.mkdir()
        models.mkdir()
        names = {codec: f"{stem}-{codec}" for codec in args.codecs}
        for codec in args.codecs:
            print(f"sweep: encoding {names[codec]}", file=sys.stderr)
            _encode(mesh_path, models / f"{names[codec]}.sgi", args, codec == "gi", logs)
        services: list[launch.Service] = []
        try:
            servers = {}
            for protection in args.protection:
                argv = launch.python_module("sgi.server.cli") + ["--models", str(models)]
                argv += ["--port", "0", "--rate", args.rate, "--quiet"]
                argv += ["--max-sessions-per-host", str(4 + args.parallel)]  # one host: loopback
                if protection == "eep":
                    argv.append("--eep")
                name = f"server-{protection}"
                server = launch.Service(name, argv, logs, launch.SERVER_START_TIMEOUT)
                services.append(server)
                servers[protection] = server.first["listening"]
            for loss in args.loss:
                for protection, upstream in servers.items():
                    argv = launch.python_module("sgi.netem.cli") + ["--listen", "127.0.0.1:0"]
                    argv += ["--upstream", upstream, "--seed", str(args.seed)]
                    if loss > 0:
                        argv += ["--loss", str(loss), "--burst", str(args.burst)]
                    proxy = launch.Service(
                        f"netem-{protection}-{loss:g}", argv, logs, launch.SERVICE_START_TIMEOUT
                    )
                    services.append(proxy)
                    jobs = []
                    for codec in args.codecs:
                        for k in range(args.runs):
                            out = scratch / "runs" / f"{codec}-{protection}-{loss:g}-{k:03d}"
                            argv = launch.python_module("sgi.client.cli")
                            argv += ["--server", proxy.first["listen"], "--model", names[codec]]
                            argv += ["--out", str(out), "--quiet"]
                            argv += ["--deadline", args.deadline]
                            if args.no_render:
                                argv.append("--no-render")
                            key = {"codec": codec, "protection": protection, "loss": loss}
                            log = logs / f"client-{out.name}.log"
                            command = launch.Command(argv, log, deadline + CLIENT_TIMEOUT_MARGIN)
                            jobs.append((key | {"burst": args.burst, "run": k}, command, out))
                    print(
                        f"sweep: loss {loss:g}, {protection}: {len(jobs)} clients",
                        file=sys.stderr,
                    )
                    outcomes = launch.run_all([command for _, command, _ in jobs], args.parallel)
                    for (key, _, out), outcome in zip(jobs, outcomes, strict=True):
                        # A client stopped at its timeout is reported as exit status -1.
                        code = -1 if outcome.timed_out else outcome.returncode
                        rows.append(_row(original, key, out, code))
                    proxy.stop()
                    final = next((x for x in reversed(proxy.lines) if isinstance(x, dict)), {})
                    proxy_stats.append({"loss": loss, "protection": protection, "final": final})
        finally:
            for service in services:
                service.stop()
        _write_csv(scratch / "sweep.csv", rows)
        table = _table(rows, proxy_stats)
        (scratch / "sweep.md").write_text(table)
        (scratch / "proxies.json").write_text(json.dumps(proxy_stats, indent=1) + "\n")
        _plot(scratch / "sweep.png", rows, stem)
    summary = _summary(rows)
    if not args.json:
        print(table, file=sys.stderr)
        print(f"sweep: results in {args.out}", file=sys.stderr)
    return {"out": str(args.out), "model": str(mesh_path), "settings": summary}


def _row(original, key: dict, out: Path, code: int) -> dict:
    row = dict(key)
    try:
        summary = json.loads((out / "summary.json").read_text())
    except (OSError, ValueError):
        summary = {"error": f"client exited {code} without a summary"}
    row.update(_final_quality(original, out, summary))
    for field in CSV_FIELDS:
        if field not in row:
            row[field] = summary.get(field, "" if field in ("end", "error") else None)
    if row["layers_used"] is None:
        row["layers_used"] = summary.get("final_layers_used")
    if code != 0 and not row.get("error"):
        row["error"] = f"client exited {code}"
    return row


def _write_csv(path: Path, rows: list[dict]) -> None:
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=CSV_FIELDS, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)


def _groups(rows):
    out: dict[tuple, list[dict]] = {}
    for row in rows:
        out.setdefault((row["codec"], row["protection"], row["loss"]), []).append(row)
    return out


def _stat(values) -> tuple[float, float]:
    v = np.array([x for x in values if x is not None and np.isfinite(x)], float)
    if v.size == 0:
        return float("nan"), float("nan")
    return float(v.mean()), float(v.std(ddof=1)) if v.size > 1 else 0.0


def _summary(rows) -> list[dict]:
    out = []
    for (codec, protection, loss), group in sorted(_groups(rows).items()):
        quality, quality_std = _stat(r["quality_db"] for r in group)
        ttfp = [r["time_to_first_preview"] for r in group if r["time_to_first_preview"]]
        ttfq = [r["time_to_final_quality"] for r in group if r["time_to_final_quality"]]
        out.append(
            {
                "codec": codec,
                "protection": protection,
                "loss": loss,
                "runs": len(group),
                "failed": sum(1 for r in group if r.get("error")),
                "quality_db": quality,
                "quality_db_std": quality_std,
                "time_to_first_preview_median": float(np.median(ttfp)) if ttfp else None,
                "time_to_final_quality_median": float(np.median(ttfq)) if ttfq else None,
                "layers_used_mean": _stat(r["layers_used"] for r in group)[0],
            }
        )
    return out


def _table(rows, proxy_stats) -> str:
    measured = {}
    for p in proxy_stats:
        down = p["final"].get("to_client", {})
        measured[(p["protection"], p["loss"])] = down.get("loss_rate")
    lines = [
        "| codec | protection | loss | measured loss | runs | 10 log10(1/d_H) dB | "
        "layers used | first preview s | final quality s | failed |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for s in _summary(rows):
        m = measured.get((s["protection"], s["loss"]))
        ttfp, ttfq = s["time_to_first_preview_median"], s["time_to_final_quality_median"]
        lines.append(
            f"| {s['codec'].upper()} | {s['protection'].upper()} | {s['loss']:g} | "
            f"{'' if m is None else f'{m:.3f}'} | {s['runs']} | "
            f"{s['quality_db']:.2f} ± {s['quality_db_std']:.2f} | "
            f"{s['layers_used_mean']:.2f} | {'' if ttfp is None else f'{ttfp:.2f}'} | "
            f"{'' if ttfq is None else f'{ttfq:.2f}'} | {s['failed']} |"
        )
    return "\n".join(lines) + "\n"


def _plot(path: Path, rows, mesh_name: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 4))
    series: dict[tuple, list] = {}
    for s in _summary(rows):
        series.setdefault((s["codec"], s["protection"]), []).append(s)
    for (codec, protection), points in sorted(series.items()):
        loss = [p["loss"] * 100 for p in points]
        label = f"{codec.upper()} {protection.upper()}"
        ax1.errorbar(
            loss,
            [p["quality_db"] for p in points],
            yerr=[p["quality_db_std"] for p in points],
            marker="o",
            capsize=3,
            label=label,
        )
        for key, style in (("first_preview", "-o"), ("final_quality", "--s")):
            ax2.plot(
                loss,
                [p[f"time_to_{key}_median"] or np.nan for p in points],
                style,
                label=f"{label}, {key.replace('_', ' ')}",
            )
    ax1.set(xlabel="loss rate (%)", ylabel="10 log10(1/d_H) (dB)", title=f"{mesh_name}: quality")
    ax2.set(xlabel="loss rate (%)", ylabel="seconds from the request", title="medians")
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3)
        ax.legend()
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=110)
    plt.close(fig)
    path.write_bytes(buffer.getvalue())
