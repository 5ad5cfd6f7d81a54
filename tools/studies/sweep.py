"""``sgi sweep``: the whole system over real loopback sockets, at several loss rates.

For every codec (SGI, GI at the same bytes) and protection (UEP, EEP) one
``sgi-server`` runs; for every loss rate one ``sgi-netem`` sits in front of
each server, seeded; and ``--runs`` ``sgi-client`` processes request the
model through it, one after another.  Each client's final mesh is compared
with the original (10 log10(1/d_H), d_r in the unit cube), and its
``summary.json`` gives the time to the first preview.  Writes the two
encoded models (``models/``), ``sweep.csv``
(one row per client run), ``sweep.md`` (per setting: the mean quality ± its
standard error over the runs that decoded, the share of runs that lost the
base layer, the bytes the server sent through the proxy per run, and the
loss the proxy measured; times are medians from the request), ``sweep.png``
and the logs of every process into --out.

With ``--no-repair`` the servers stream forward only (each block once, with
the protection the allocator chose, no repair rounds) and the clients ask
for it: what the FEC does not recover is concealed, so quality moves with
loss.  With repair, every unit arrives in the end and loss shows in time.

Each (loss, protection, codec) gets its own proxy, which gives each client
its own Gilbert-Elliott channel seeded from ``(seed, client number)``: run
``k`` of SGI and of GI meet the same channel, and with ``--parallel 1`` a
sweep is reproduced run for run; with more clients at once their numbering
follows arrival.

With ``--receivers 0.02,0.1,0.2`` (instead of ``--loss``) the sweep is the
multicast-like case: per (protection, codec) one ``sgi-netem --receivers``
fan-out relay holds one session with the server and copies it to one client
per loss rate, each through its own channel (:mod:`sgi.transport.fanout`);
each run is one stream to all of them at once.  The tables then have a row
per receiver (its loss rate), and the bytes per run are the one stream's.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import os
import sys
from pathlib import Path

import numpy as np

from sgi.codec.constants import DEFAULT_BASE_BYTES, DEFAULT_BPP
from sgi.codec.mesh import DEFAULT_MESH, load_mesh
from sgi.codec.metrics import compare
from sgi.errors import SGIError
from sgi.files import staged_output
from sgi.quantities import argument_type, parse_duration, parse_rate
from sgi.tools import launch

CODECS = ("sgi", "gi")
PROTECTIONS = ("uep", "eep")
CSV_FIELDS = (
    "codec",
    "protection",
    "loss",
    "burst",
    "receiver",
    "run",
    "quality_db",
    "normal_db",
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
    "units_by_fec",
    "units_concealed",
    "units_missing",
    "end",
    "error",
)
DEFAULT_LOSS = (0.0, 0.02, 0.05, 0.12, 0.2)
#: How far the client's float32 PLY moves a quality figure (dB): measured 1.1e-6 on Spot.
PLY_ROUNDING_DB = 1e-5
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
        "mesh",
        nargs="?",
        default=str(DEFAULT_MESH),
        help="mesh file, or the stem of one in data/ or ../shared/meshes (default: Spot)",
    )
    # The mesh was --model once; it is the positional now, as in every other command.
    p.add_argument("--model", dest="old_model", help=argparse.SUPPRESS)
    p.add_argument("--out", required=True, metavar="DIR", help="directory for results and logs")
    p.add_argument(
        "--loss",
        type=float,
        nargs="+",
        help=f"loss rates of the proxy (default {' '.join(map(str, DEFAULT_LOSS))})",
    )
    p.add_argument(
        "--receivers",
        metavar="LOSS,LOSS,...",
        help="one stream to many receivers: a fan-out relay copies each server's one session "
        "to a client per loss rate, each through its own channel (instead of --loss)",
    )
    p.add_argument("--burst", type=float, default=2.0, help="mean loss-burst length (default 2)")
    p.add_argument("--runs", type=int, default=20, help="clients per setting (default 20)")
    p.add_argument(
        "--codecs",
        nargs="+",
        choices=CODECS,
        default=list(CODECS),
        help="codecs to stream, each at the same bytes (default: all)",
    )
    p.add_argument(
        "--protection",
        nargs="+",
        choices=PROTECTIONS,
        default=list(PROTECTIONS),
        help="unequal (uep) and/or equal (eep) error protection, a server each (default: both)",
    )
    p.add_argument(
        "--bpp",
        type=float,
        default=DEFAULT_BPP,
        help=f"layer bits per top-layer pixel (default {DEFAULT_BPP:g}, every command's)",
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
    p.add_argument(
        "--no-repair",
        action="store_true",
        help="forward only: each block once, no repair rounds (quality then moves with loss)",
    )
    p.add_argument(
        "--no-adapt",
        action="store_true",
        help="servers keep the assumed channel whatever clients report",
    )
    p.add_argument(
        "--assume-loss",
        type=argument_type(_assumed_loss, "loss rate"),
        help="loss rate the servers protect for until a client reports (default the server's); "
        "'each': one server per loss rate (and protection), protecting for that rate",
    )
    p.add_argument(
        "--simulate",
        type=int,
        default=0,
        metavar="RUNS",
        help="with --no-repair --no-adapt: also simulate each setting's first pass over RUNS "
        "seeded loss patterns and print the end-to-end means beside the simulated ones "
        "(comparison.md)",
    )
    p.add_argument(
        "--grid-only",
        action="store_true",
        help="stream the models as sgi-server encodes its own: the layers alone (grid-only), "
        "the split of least normal-angle error that refines in every layer; measured at the "
        "input's vertices, sampled in the client's grid mesh at their image coordinates",
    )
    p.add_argument("--no-render", action="store_true", help="clients write no renders")
    p.add_argument("--json", action="store_true", help="print the summary as JSON on stdout")
    p.set_defaults(func=run)


def _assumed_loss(text: str) -> float | str:
    """``--assume-loss``: a rate, or ``each`` (every setting protected for its own loss)."""
    if text == "each":
        return text
    try:
        return float(text)
    except ValueError:
        raise ValueError(f"a loss rate or 'each', not {text!r}") from None


def _assumed(args, loss: float) -> float | None:
    """The loss rate the servers of a setting at ``loss`` protect for (None: the server's)."""
    return loss if args.assume_loss == "each" else args.assume_loss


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
    raise SGIError(f"mesh {text!r}: no such file, nor a mesh of that name in {bundled} or {shared}")


def _check(args) -> None:
    if args.old_model is not None:
        raise SGIError(
            f"--model is gone: the mesh is the first argument "
            f"(sgi sweep {args.old_model} --out DIR)"
        )
    args.fanout = args.receivers is not None
    if args.fanout:
        if args.loss is not None:
            raise SGIError("--receivers lists the loss rates: no --loss with it")
        try:
            args.loss = [float(x) for x in args.receivers.split(",")]
        except ValueError:
            raise SGIError(
                f"--receivers takes loss rates like 0,0.2, not {args.receivers!r}"
            ) from None
        if len(set(args.loss)) != len(args.loss) or not 1 <= len(args.loss) <= 64:
            raise SGIError(f"--receivers needs 1..64 distinct loss rates, got {args.receivers}")
    elif args.loss is None:
        args.loss = list(DEFAULT_LOSS)
    if not args.loss or any(not (0.0 <= x < 1.0) for x in args.loss):
        raise SGIError(f"--loss must be in [0, 1), got {args.loss}")
    if not (math.isfinite(args.burst) and args.burst >= 1.0):
        raise SGIError(f"--burst must be >= 1 packet, got {args.burst}")
    if not 1 <= args.runs <= 10000:
        raise SGIError(f"--runs must be 1..10000, not {args.runs}")
    if not 1 <= args.parallel <= 64:
        raise SGIError(f"--parallel must be 1..64, not {args.parallel}")
    if args.assume_loss == "each":
        if args.fanout:
            raise SGIError("--assume-loss each: the receivers share one stream, so one rate")
        if any(x > 0.5 for x in args.loss):
            raise SGIError(f"--assume-loss each: the servers protect up to 0.5, not {args.loss}")
    elif args.assume_loss is not None and not 0.0 <= args.assume_loss <= 0.5:
        raise SGIError(f"--assume-loss must be in [0, 0.5], got {args.assume_loss}")
    if args.simulate and not (args.no_repair and args.no_adapt):
        raise SGIError("--simulate needs --no-repair and --no-adapt (the simulation's stream)")
    if not 0 <= args.simulate <= 100000:
        raise SGIError(f"--simulate must be 0..100000 runs, not {args.simulate}")
    if not (math.isfinite(args.bpp) and args.bpp > 0):
        raise SGIError(f"--bpp must be positive, got {args.bpp}")
    parse_rate(args.rate)
    parse_duration(args.deadline)


# --------------------------------------------------------------------------- processes


def _encode(mesh_path: Path, out: Path, args, gi: bool, log_dir: Path, twin: Path | None = None):
    """Encode the streamed file ``out``; with ``--grid-only`` also its measuring ``twin``.

    The twin is the same layers (the grid-only encode's split, so the same
    codestreams) with the input's connectivity (raw side sections): what the
    sweep needs to rebuild the input's vertices from a client's grid mesh.
    """
    argv = launch.python_module("sgi.tools.cli") + ["encode", str(mesh_path)]
    argv += ["--quiet", "--bpp", str(args.bpp), "--tile-size", str(args.tile_size)]
    argv += ["--budget-scope", "layers"]
    if gi:
        argv += ["--gi", "--res", args.res[-1]]
    else:
        argv += ["--layers", str(len(args.res)), "--res", *args.res]
        if args.eps:
            argv += ["--eps", *map(str, args.eps)]
    log = log_dir / f"encode-{out.stem}.log"
    streamed = argv + ["-o", str(out)]
    if not args.grid_only:
        streamed += ["--connectivity", "raw"]  # the streamed file keeps the input's mesh
    elif not gi:
        # sgi-server's own encode (server.cli._encode_options): three refinements,
        # the first of at most DEFAULT_BASE_BYTES.
        streamed += ["--objective", "normal", "--progressive"]
        streamed += ["--base-bytes", str(DEFAULT_BASE_BYTES)]
    if launch.run(launch.Command(streamed + ["--json"], log)).returncode != 0:
        raise SGIError(f"encoding {out.name} failed; see {log}")
    if twin is None:
        return
    text = log.read_text()  # the encode's --json result (stderr, quiet, may precede it)
    start = 0 if text.startswith("{") else text.index("\n{") + 1
    split = json.JSONDecoder().raw_decode(text[start:])[0]["split"]
    twin_log = log_dir / f"encode-{out.stem}-twin.log"
    twin_argv = argv + ["-o", str(twin), "--connectivity", "raw"]
    if not gi:
        twin_argv += ["--split", *map(repr, split)]
    if launch.run(launch.Command(twin_argv, twin_log)).returncode != 0:
        raise SGIError(f"encoding the twin of {out.name} failed; see {twin_log}")


class GridMeasure:
    """The input's vertices back from a grid-only decode, as the encoder measures its splits.

    A grid-only stream decodes to the grid mesh of the composed image
    (:func:`sgi.codec.geometry_image.grid_mesh`: pixel ``(i, j)`` is vertex
    ``i w + j``).  The measures of the input's connectivity (d_H, and the
    normal angle as Table 1 and the split search take it) need the input's
    vertices: each cylinder vertex is sampled bilinearly in that image at its
    image coordinates and each cut-disk vertex is the sum of the decoded
    layers' values, both read from the ``twin`` file (the same layers with
    the raw side sections) -- exactly what a client of the twin decodes from
    the same units (``codec.model.reconstruct_vertices``).
    """

    def __init__(self, twin: Path):
        from sgi.codec.container import read_container
        from sgi.codec.model import decode_container, read_layout

        container = read_container(twin)
        self.layout, _ = read_layout(container)
        n_layers = len(container.header["layers"])
        # Cut-disk vertices of the decode of layers 1..k, k = 1..n (index k - 1).
        self.removed = [
            decode_container(container, upto_layer=k).vertices[self.layout.removed]
            for k in range(1, n_layers + 1)
        ]

    def vertices(self, image: np.ndarray, layers_used: int) -> np.ndarray:
        """``(n, 3)`` input vertices from the composed ``image : (h, w, 3)`` (unit cube)."""
        from sgi.codec.geometry_image import sample_bilinear

        out = np.empty((self.layout.n_vertices, 3))
        out[self.layout.kept] = sample_bilinear(image, self.layout.vertex_uv)
        out[self.layout.removed] = self.removed[layers_used - 1]
        return out

    def from_grid_mesh(self, unit_vertices: np.ndarray, layers_used: int, res) -> np.ndarray:
        """The input vertices from a client's grid mesh (unit cube) of ``layers_used`` layers.

        ``res`` are the layers' sides (square layers): the grid of layer k has
        ``res[k-1]**2 + 2`` vertices (the two cap centres last).  The grid is
        the top contributing layer's, which is not always layer
        ``layers_used`` (the count of layers that contributed): a layer whose
        header was lost is skipped and a higher one still composes on the
        base (hand-8k at 2 %: a 128 x 128 grid with 2 layers used).  So the
        layer is the highest at least ``layers_used`` whose side the grid has;
        its few cut-disk vertices then come from the twin's layers 1..that one,
        the skipped layer's values included.
        """
        n = len(unit_vertices)
        fits = [k for k in range(layers_used, len(res) + 1) if int(res[k - 1]) ** 2 + 2 == n]
        if not fits:
            raise SGIError(
                f"a grid mesh of {n} vertices is no layer's grid from layer {layers_used} up "
                f"(sides {', '.join(map(str, res))})"
            )
        top = fits[-1] if int(res[layers_used - 1]) ** 2 + 2 != n else layers_used
        side = int(res[top - 1])
        return self.vertices(unit_vertices[: side * side].reshape(side, side, 3), top)


def _measures(original, unit: np.ndarray) -> dict:
    """d_H, 10 log10(1/d_H), the normal angle (Table 1's default measure) and d_r of ``unit``.

    ``unit : (n, 3)`` the input's vertices in the unit cube, on its faces;
    ``normal_db`` is computed as Table 1 computes it
    (:func:`sgi.codec.metrics.surface_distance` at its sample count and seed).
    """
    from sgi.codec.metrics import surface_distance
    from sgi.tools.studies.table1 import NORMAL_SAMPLES, normal_db

    c = compare(original.unit_vertices, unit, original.faces)
    angle = surface_distance(
        original.unit_vertices,
        original.faces,
        unit,
        original.faces,
        np.random.default_rng(0),
        samples=NORMAL_SAMPLES,
    )["normal_rms"]
    return {
        "quality_db": c["curvature_db"],
        "normal_db": normal_db(angle),
        "normal_rms": angle,
        "d_H": c["d_H"],
        "d_r": c["d_r"],
    }


def _final_quality(original, client_dir: Path, summary: dict, grid=None, res=()) -> dict:
    """The client's final mesh against the original: 10 log10(1/d_H), the normal angle, d_r.

    The mesh is the input's connectivity, or with ``grid`` (a
    :class:`GridMeasure`) a grid mesh whose input vertices ``grid`` rebuilds.
    """
    name = summary.get("final_mesh")
    if not name or not (client_dir / name).is_file():
        nan = float("nan")
        return {"quality_db": nan, "normal_db": nan, "d_H": nan, "d_r": nan}
    import trimesh

    mesh = trimesh.load(client_dir / name, process=False)
    unit = original.normalization.to_unit(np.asarray(mesh.vertices, float))
    if grid is not None:
        layers = summary.get("final_layers_used") or summary.get("layers_used")
        if not layers:
            raise SGIError(f"{client_dir}: a final mesh but no layers used in its summary")
        unit = grid.from_grid_mesh(unit, int(layers), res)
    elif len(mesh.vertices) != original.n_vertices or not np.array_equal(
        mesh.faces, original.faces
    ):
        raise SGIError(f"{client_dir / name}: not the connectivity of the original mesh")
    return _measures(original, unit)


# --------------------------------------------------------------------------- the sweep


def run(args):
    _check(args)
    mesh_path = resolve_model(args.mesh)
    original = load_mesh(mesh_path)
    stem = mesh_path.stem
    rows: list[dict] = []
    proxy_stats: list[dict] = []
    with staged_output(args.out) as scratch:
        logs = scratch / "logs"
        models = scratch / "models"
        logs.mkdir()
        models.mkdir()
        names = {codec: f"{stem}-{codec}" for codec in args.codecs}
        args.grids = {}
        for codec in args.codecs:
            print(f"sweep: encoding {names[codec]}", file=sys.stderr)
            twin = scratch / "twins" / f"{names[codec]}.sgi" if args.grid_only else None
            if twin is not None:
                twin.parent.mkdir(exist_ok=True)
            _encode(mesh_path, models / f"{names[codec]}.sgi", args, codec == "gi", logs, twin)
            if twin is not None:
                args.grids[codec] = GridMeasure(twin)
        services: list[launch.Service] = []
        # The simulation rebuilds the servers' blocks: load the code that builds them now,
        # as the servers load it, not after the clients (a tree that changes meanwhile
        # would simulate another stream).
        import sgi.transport.session.server  # noqa: F401
        import sgi.transport.streaming  # noqa: F401
        import sgi.transport.uep  # noqa: F401

        try:
            servers = {}  # (protection, assumed loss) -> its address
            for assumed in dict.fromkeys(_assumed(args, loss) for loss in args.loss):
                for protection in args.protection:
                    argv = launch.python_module("sgi.server.cli") + ["--models", str(models)]
                    argv += ["--port", "0", "--rate", args.rate, "--quiet"]
                    if args.no_repair:
                        argv.append("--no-repair")
                    if args.no_adapt:
                        argv.append("--no-adapt")
                    if assumed is not None:
                        argv += ["--assume-loss", str(assumed), "--assume-burst", str(args.burst)]
                    # One host (loopback): room for every client at once.
                    argv += ["--max-sessions-per-host", str(4 + args.parallel)]
                    if protection == "eep":
                        argv.append("--eep")
                    each = args.assume_loss == "each"
                    name = f"server-{protection}" + (f"-{assumed:g}" if each else "")
                    server = launch.Service(name, argv, logs, launch.SERVER_START_TIMEOUT)
                    services.append(server)
                    servers[(protection, assumed)] = server.first["listening"]
            for (protection, _), upstream in servers.items() if args.fanout else ():
                for codec in args.codecs:
                    rows += _fanout_setting(
                        args,
                        original,
                        names[codec],
                        upstream,
                        logs,
                        scratch,
                        services,
                        proxy_stats,
                        {"codec": codec, "protection": protection},
                    )
            for loss in () if args.fanout else args.loss:
                for protection in args.protection:
                    upstream = servers[(protection, _assumed(args, loss))]
                    for codec in args.codecs:
                        rows += _setting(
                            args,
                            original,
                            names[codec],
                            upstream,
                            logs,
                            scratch,
                            services,
                            proxy_stats,
                            {"codec": codec, "protection": protection, "loss": loss},
                        )
        finally:
            for service in services:
                service.stop()
        _write_csv(scratch / "sweep.csv", rows)
        table = _table(rows, proxy_stats)
        (scratch / "sweep.md").write_text(table)
        (scratch / "proxies.json").write_text(json.dumps(proxy_stats, indent=1) + "\n")
        _plot(scratch / "sweep.png", rows, proxy_stats, stem)
    summary = _summary(rows, proxy_stats)
    if args.simulate:
        sources = {}
        groups = _groups(rows)
        for s in summary:
            if s["codec"] not in sources:
                path = Path(args.out) / "models" / f"{stem}-{s['codec']}.sgi"
                sources[s["codec"]] = _source(path, original, args.grids.get(s["codec"]))
            src, model = sources[s["codec"]]
            equal = s["protection"] == "eep"
            assumed = _assumed(args, s["loss"])
            prior = (0.05 if assumed is None else assumed, args.burst)
            simulated = simulate_forward_only(
                src, model, s["loss"], args.burst, args.simulate, args.seed, equal, prior
            )
            s.update(_agreement(simulated, groups[(s["codec"], s["protection"], s["loss"])], src))
        comparison = _comparison(summary)
        (Path(args.out) / "comparison.md").write_text(comparison)
        if not args.json:  # the report: stdout (issue 16)
            print(comparison)
    if not args.json:
        print(table)
        print(f"sweep: results in {args.out}")
    return {"out": str(args.out), "model": str(mesh_path), "settings": summary}


def _setting(args, original, name, upstream, logs, scratch, services, proxy_stats, key):
    """The ``--runs`` clients of one (codec, protection, loss) through their own proxy."""
    codec, protection, loss = key["codec"], key["protection"], key["loss"]
    argv = launch.python_module("sgi.netem.cli") + ["--listen", "127.0.0.1:0"]
    argv += ["--upstream", upstream, "--seed", str(args.seed)]
    if loss > 0:
        argv += ["--loss", str(loss), "--burst", str(args.burst)]
    proxy = launch.Service(
        f"netem-{codec}-{protection}-{loss:g}", argv, logs, launch.SERVICE_START_TIMEOUT
    )
    services.append(proxy)
    jobs = []
    for k in range(args.runs):
        out = scratch / "runs" / f"{codec}-{protection}-{loss:g}-{k:03d}"
        command = _client_command(args, proxy.first["listen"], name, out, logs)
        jobs.append((key | {"burst": args.burst, "receiver": "", "run": k}, command, out))
    print(f"sweep: loss {loss:g}, {protection}, {codec}: {len(jobs)} clients", file=sys.stderr)
    outcomes = launch.run_all([command for _, command, _ in jobs], args.parallel)
    rows = []
    for (row_key, _, out), outcome in zip(jobs, outcomes, strict=True):
        # A client stopped at its timeout is reported as exit status -1.
        code = -1 if outcome.timed_out else outcome.returncode
        rows.append(_row(original, row_key, out, code, *_grid_of(args, codec)))
    proxy.stop()
    final = next((x for x in reversed(proxy.lines) if isinstance(x, dict)), {})
    proxy_stats.append({"loss": loss, "protection": protection, "codec": codec, "final": final})
    return rows


def _grid_of(args, codec: str) -> tuple:
    """``(GridMeasure, layer sides)`` of a grid-only sweep's codec, else ``()``."""
    grids = getattr(args, "grids", None)
    if not grids:
        return ()
    return grids[codec], args.res if codec == "sgi" else args.res[-1:]


def _client_command(args, server: str, name: str, out: Path, logs: Path) -> launch.Command:
    argv = launch.python_module("sgi.client.cli")
    argv += ["--server", server, "--model", name]
    argv += ["--out", str(out), "--quiet", "--deadline", args.deadline]
    if args.no_render:
        argv.append("--no-render")
    if args.no_repair:
        argv.append("--no-repair")
    log = logs / f"client-{out.name}.log"
    return launch.Command(argv, log, parse_duration(args.deadline) + CLIENT_TIMEOUT_MARGIN)


def _fanout_setting(args, original, name, upstream, logs, scratch, services, proxy_stats, key):
    """``--runs`` streams of one (codec, protection), each to a client per receiver loss rate."""
    codec, protection = key["codec"], key["protection"]
    argv = launch.python_module("sgi.netem.cli") + ["--listen", "127.0.0.1:0"]
    argv += ["--upstream", upstream, "--seed", str(args.seed), "--receivers", args.receivers]
    argv += ["--burst", str(args.burst)]
    relay = launch.Service(f"fanout-{codec}-{protection}", argv, logs, launch.SERVICE_START_TIMEOUT)
    services.append(relay)
    ports = relay.first["listen"]
    print(
        f"sweep: {protection}, {codec}: {args.runs} streams to {len(ports)} receivers",
        file=sys.stderr,
    )
    rows = []
    for k in range(args.runs):
        jobs = []
        for i, (loss, server) in enumerate(zip(args.loss, ports, strict=True)):
            out = scratch / "runs" / f"{codec}-{protection}-r{i}-{loss:g}-{k:03d}"
            row_key = key | {"loss": loss, "burst": args.burst, "receiver": i, "run": k}
            jobs.append((row_key, _client_command(args, server, name, out, logs), out))
        outcomes = launch.run_all([command for _, command, _ in jobs], len(jobs))
        for (row_key, _, out), outcome in zip(jobs, outcomes, strict=True):
            code = -1 if outcome.timed_out else outcome.returncode
            rows.append(_row(original, row_key, out, code, *_grid_of(args, codec)))
    relay.stop()
    final = next((x for x in reversed(relay.lines) if isinstance(x, dict)), {})
    sent = final.get("upstream", {}).get("to_client", {})
    for i, receiver in enumerate(final.get("receivers", [])):
        down = receiver["to_receiver"]
        # The one stream's bytes (what the server sent), and this receiver's channel.
        link = {**down, "bytes": sent.get("bytes"), "receiver_bytes": down["bytes"]}
        proxy_stats.append(
            {
                "loss": args.loss[i],
                "protection": protection,
                "codec": codec,
                "receiver": i,
                "final": {"to_client": link, "relay": final},
            }
        )
    return rows


def _source(path: Path, original, grid: GridMeasure | None = None):
    """``(Source, StreamableModel)``: the Table 1 study's source of a streamed ``.sgi``.

    Its units are the server's (the model as ``sgi-server`` loads it), its
    decodes and measures the study's own; groups are the SGI layers.  A
    grid-only model (``grid`` given) is measured at the input's vertices
    rebuilt by ``grid``, as the sweep measures its clients' grid meshes.
    """
    from sgi.codec.container import read_container
    from sgi.codec.metrics import cotangent_laplacian_vectors, rms_error
    from sgi.tools.studies import table1
    from sgi.transport.streaming import StreamableModel

    container = read_container(path)
    model = StreamableModel.from_container(path.stem, container)
    V, F = original.unit_vertices, original.faces
    d_nothing = rms_error(cotangent_laplacian_vectors(V, F), np.zeros_like(V))
    if grid is None:
        return table1.Source(original, container, False, d_nothing, None, model=model), model
    return _grid_source(table1.Source, grid)(
        original, container, False, d_nothing, None, model=model
    ), model


def _grid_source(base, grid: GridMeasure):
    """A Table 1 ``Source`` class whose decodes of a grid-only model are measured through
    ``grid``."""

    class GridSource(base):
        def measure(self, partial):
            # The image as a client's grid mesh carries it: in the input's units,
            # float32 (its PLY), back in the unit cube -- so a lossless run and
            # its simulation agree exactly in every measure (the normal angle
            # moves 0.01 dB with that rounding on armadillo-15k).
            image = partial.decoded.image
            shown = partial.decoded.normalization.from_unit(image.reshape(-1, 3))
            unit = self.mesh.normalization.to_unit(shown.astype(np.float32).astype(float))
            unit = grid.vertices(unit.reshape(image.shape), partial.layers_used)
            m = _measures(self.mesh, unit)
            return m["d_H"], m["d_r"], m["normal_rms"]

    return GridSource


def simulate_forward_only(src, model, loss, burst, runs, seed, equal, prior) -> dict:
    """The Table 1 simulation of a forward-only, non-adaptive setting: per-run figures.

    The server's first pass is rebuilt as the server builds it (the blocks
    of ``ServerConfig``'s packets and datagram size, protected for ``prior =
    (loss, burst)``, ``equal`` for EEP); ``runs`` Gilbert-Elliott loss
    patterns of ``(loss, burst)`` over its data packets in the order the server
    sends them (:func:`~sgi.transport.session.server.first_pass_order`; seeded
    by ``seed``; the manifest taken as delivered, since it is repaired) go
    through :func:`sgi.tools.studies.table1.simulate`, the study's own
    simulation of a cell, with ``src`` and the served ``model``
    (:func:`_source`).  Returns its ``(runs,)`` arrays.
    """
    from sgi.tools.studies import table1
    from sgi.transport.channel import GilbertElliott
    from sgi.transport.session.server import ServedModel, ServerConfig, first_pass_order
    from sgi.transport.streaming import block_plan, channel_key

    config = ServerConfig(prior=prior, equal=equal, adaptive=False)
    cache = ServedModel(model, config).cache(config.max_datagram)
    blocks, built, pending = [], [], list(range(len(model.units)))
    while pending:
        block = cache.compute(cache.key(pending, channel_key(*prior), equal))
        layout = block_plan(model.sizes, block.unit_ids, block.runs, *block.packets.shape)
        blocks.append((np.array(block.unit_ids), layout))
        built.append(block)
        sent = set(block.unit_ids)
        pending = [u for u in pending if u not in sent]
    total = sum(layout.n_packets for _, layout in blocks)
    if loss > 0:
        channel = GilbertElliott.from_loss_and_burst(loss, burst)
        on_wire = channel.sample_losses(np.random.default_rng(seed), total, blocks=runs)
        # The pattern falls on the rows in the order the server sends them
        # (source first, parity deferred); table1.simulate takes them block by block.
        shapes = [(len(block.packets), max(block.source_rows)) for block in built]
        starts = np.cumsum([0] + [n for n, _ in shapes])
        column = [starts[b] + r for b, r in first_pass_order(shapes)]
        lost = np.empty_like(on_wire)
        lost[:, column] = on_wire
    else:
        lost = np.zeros((runs, total), bool)
    out = table1.simulate(src, blocks, lost)
    out["packets"] = total
    out["blocks"] = [layout.n_packets for _, layout in blocks]
    return out


#: The measures compared: (summary key, the simulation's per-run array, the row's field).
MEASURES = (("normal_db", "normal_db", "normal_db"), ("quality_db", "dh_db", "quality_db"))


def _mean_sem(values) -> tuple[float, float]:
    v = np.asarray(values, float)
    if v.size == 0:
        return float("nan"), float("nan")
    return float(v.mean()), float(v.std(ddof=1) / math.sqrt(v.size)) if v.size > 1 else 0.0


def _agreement(simulated: dict, rows: list[dict], src) -> dict:
    """The end-to-end runs and the simulated ones in the Table 1 study's convention.

    A run that lost the base layer counts as the study counts it, at the
    figure of nothing shown (``Source.decode`` of no units); runs that failed
    otherwise (no summary, an error before any packet) are left out.
    """
    from sgi.codec.metrics import curvature_db
    from sgi.tools.studies.table1 import normal_db

    nothing = src.decode(frozenset())
    nothing_figures = {"quality_db": curvature_db(nothing[0]), "normal_db": normal_db(nothing[2])}
    out = {"simulated_runs": int(simulated["dh_db"].size)}
    # The simulated stream's data packets per block; the runs' packets (received and
    # lost) beside them say whether it is the stream the server sent.
    out["simulated_block_packets"] = simulated.get("blocks")
    seen = [
        r["packets_received"] + r["packets_lost"]
        for r in rows
        if r.get("packets_received") is not None and r.get("packets_lost") is not None
    ]
    out["e2e_packets_median"] = float(np.median(seen)) if seen else None
    out["simulated_base_lost_share"] = float(simulated["layer1_lost"].mean())
    for key, sim_key, field in MEASURES:
        e2e = []
        for row in rows:
            value = row.get(field)
            if value is not None and np.isfinite(value):
                e2e.append(value)
            elif base_lost(row):
                e2e.append(nothing_figures[key])
        out[f"e2e_{key}"], out[f"e2e_{key}_sem"] = _mean_sem(e2e)
        out[f"simulated_{key}"], out[f"simulated_{key}_sem"] = _mean_sem(simulated[sim_key])
        out["e2e_runs"] = len(e2e)
    return out


def _z(s: dict, key: str) -> float:
    """(end to end - simulated) / combined standard error, in the Table 1 convention."""
    combined = math.hypot(s[f"e2e_{key}_sem"], s[f"simulated_{key}_sem"])
    diff = s[f"e2e_{key}"] - s[f"simulated_{key}"]
    # No spread (every run the same decode): equal to the float32 rounding of the
    # client's PLY (1e-5 dB) is agreement; a spread below that rounding is none.
    if not math.isfinite(diff):
        return math.nan
    if combined < PLY_ROUNDING_DB:
        return 0.0 if abs(diff) < PLY_ROUNDING_DB else math.inf
    return diff / combined


def _comparison(summary: list[dict]) -> str:
    """The end-to-end means beside the Table 1 simulation's, per setting, as Markdown.

    Both in the study's convention (a run that lost the base layer at the
    figure of nothing shown), in the default measure (the normal angle) and
    in 10 log10(1/d_H); the last line counts the settings within 2 combined
    standard errors.
    """
    lines = [
        "| codec | protection | loss | normal dB e2e ± s.e. | simulated | z | "
        "d_H dB e2e ± s.e. | simulated | z | base lost (e2e, sim.) | runs (e2e, sim.) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    within = total = 0
    for s in summary:
        if "simulated_quality_db" not in s:
            continue
        cells = []
        for key, _, _ in MEASURES:
            z = _z(s, key)
            s["agreement_z" if key == "quality_db" else f"agreement_z_{key}"] = z
            total += 1
            within += abs(z) <= 2
            cells.append(
                f"{s[f'e2e_{key}']:.2f} ± {s[f'e2e_{key}_sem']:.2f} | "
                f"{s[f'simulated_{key}']:.2f} ± {s[f'simulated_{key}_sem']:.2f} | {z:+.2f}"
            )
        lines.append(
            f"| {s['codec'].upper()} | {s['protection'].upper()} | {s['loss']:g} | "
            + " | ".join(cells)
            + f" | {100 * s['base_lost_share']:.1f} %, "
            f"{100 * s['simulated_base_lost_share']:.1f} % | "
            f"{s['e2e_runs']}, {s['simulated_runs']} |"
        )
    lines.append("")
    lines.append(f"agreement: {within} of {total} (setting, measure) within 2 combined s.e.")
    return "\n".join(lines) + "\n"


def _row(original, key: dict, out: Path, code: int, grid=None, res=()) -> dict:
    row = dict(key)
    try:
        summary = json.loads((out / "summary.json").read_text())
    except (OSError, ValueError):
        summary = {"error": f"client exited {code} without a summary"}
    row.update(_final_quality(original, out, summary, grid, res))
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


def _stat(values) -> tuple[float, float, int]:
    """Mean, sample standard deviation and count of the finite ``values``."""
    v = np.array([x for x in values if x is not None and np.isfinite(x)], float)
    if v.size == 0:
        return float("nan"), float("nan"), 0
    return float(v.mean()), float(v.std(ddof=1)) if v.size > 1 else 0.0, int(v.size)


def base_lost(row: dict) -> bool:
    """Packets arrived but no layer contributed to a decode: the base layer was lost."""
    return bool(row.get("packets_received")) and not row["layers_used"]


def _summary(rows, proxy_stats=()) -> list[dict]:
    """Per (codec, protection, loss): quality mean ± standard error, base-layer losses, bytes.

    The quality statistics are over the runs that decoded something; the runs
    that lost the base layer are counted in ``base_lost_share`` instead.
    ``bytes_per_run`` is what the server sent through the setting's proxy
    (downstream bytes it received) divided by the runs.
    """
    sent, measured = {}, {}
    for p in proxy_stats:
        down = p["final"].get("to_client", {})
        sent[(p.get("codec"), p["protection"], p["loss"])] = down.get("bytes")
        measured[(p.get("codec"), p["protection"], p["loss"])] = down.get("loss_rate")
    out = []
    for (codec, protection, loss), group in sorted(_groups(rows).items()):
        quality, quality_std, n = _stat(r["quality_db"] for r in group)
        normal, normal_std, n_normal = _stat(r.get("normal_db") for r in group)
        ttfp = [r["time_to_first_preview"] for r in group if r["time_to_first_preview"]]
        ttfq = [r["time_to_final_quality"] for r in group if r["time_to_final_quality"]]
        total = sent.get((codec, protection, loss))
        out.append(
            {
                "codec": codec,
                "protection": protection,
                "loss": loss,
                "measured_loss": measured.get((codec, protection, loss)),
                "runs": len(group),
                "failed": sum(1 for r in group if r.get("error")),
                "quality_db": quality,
                "quality_db_std": quality_std,
                "quality_db_sem": quality_std / math.sqrt(n) if n else float("nan"),
                "normal_db": normal,
                "normal_db_sem": normal_std / math.sqrt(n_normal) if n_normal else float("nan"),
                "base_lost_share": sum(map(base_lost, group)) / len(group),
                "bytes_per_run": None if total is None else total / len(group),
                "time_to_first_preview_median": float(np.median(ttfp)) if ttfp else None,
                "time_to_final_quality_median": float(np.median(ttfq)) if ttfq else None,
                "layers_used_mean": _stat(r["layers_used"] for r in group)[0],
            }
        )
    return out


def _table(rows, proxy_stats) -> str:
    lines = [
        "| codec | protection | loss | measured loss | runs | normal angle dB ± s.e. | "
        "10 log10(1/d_H) dB ± s.e. | base lost | kB sent per run | layers used | "
        "first preview s | final quality s | failed |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for s in _summary(rows, proxy_stats):
        m = s["measured_loss"]
        ttfp, ttfq = s["time_to_first_preview_median"], s["time_to_final_quality_median"]
        kb = s["bytes_per_run"]
        lines.append(
            f"| {s['codec'].upper()} | {s['protection'].upper()} | {s['loss']:g} | "
            f"{'' if m is None else f'{m:.3f}'} | {s['runs']} | "
            f"{s['normal_db']:.2f} ± {s['normal_db_sem']:.2f} | "
            f"{s['quality_db']:.2f} ± {s['quality_db_sem']:.2f} | "
            f"{100 * s['base_lost_share']:.1f} % | {'' if kb is None else f'{kb / 1e3:.1f}'} | "
            f"{s['layers_used_mean']:.2f} | {'' if ttfp is None else f'{ttfp:.2f}'} | "
            f"{'' if ttfq is None else f'{ttfq:.2f}'} | {s['failed']} |"
        )
    return "\n".join(lines) + "\n"


def _plot(path: Path, rows, proxy_stats, mesh_name: str) -> None:
    """Write ``sweep.png`` (:func:`_figure`)."""
    import matplotlib.pyplot as plt

    fig = _figure(rows, proxy_stats, mesh_name)
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=110)
    plt.close(fig)
    path.write_bytes(buffer.getvalue())


def _figure(rows, proxy_stats, mesh_name: str):
    """The sweep's figure: per (codec, protection) series, the quality in both measures
    (mean ± standard error over the runs) and the median times against measured loss.

    Each series has one colour in every panel, and its legend entry says how
    many runs each of its points is over.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    series: dict[tuple, list] = {}
    for s in _summary(rows, proxy_stats):
        series.setdefault((s["codec"], s["protection"]), []).append(s)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for index, ((codec, protection), points) in enumerate(sorted(series.items())):
        colour = colours[index % len(colours)]
        # Against the loss the proxy measured (the nominal rate where it said nothing).
        loss = [
            100 * (p["loss"] if p["measured_loss"] is None else p["measured_loss"]) for p in points
        ]
        runs = sorted({p["runs"] for p in points})
        count = f"{runs[0]}" if len(runs) == 1 else f"{runs[0]}-{runs[-1]}"
        label = f"{codec.upper()} {protection.upper()} ({count} runs)"
        for ax, key in zip(axes[:2], ("normal_db", "quality_db"), strict=True):
            ax.errorbar(
                loss,
                [p[key] for p in points],
                yerr=[p[f"{key}_sem"] for p in points],
                color=colour,
                marker="o",
                capsize=3,
                label=label,
            )
        for key, style in (("first_preview", "-o"), ("final_quality", "--s")):
            axes[2].plot(
                loss,
                [p[f"time_to_{key}_median"] or np.nan for p in points],
                style,
                color=colour,
                label=f"{label}, {key.replace('_', ' ')}",
            )
    axes[0].set(
        xlabel="measured loss rate (%)",
        ylabel="20 log10(pi / RMS normal angle) (dB)",
        title=f"{mesh_name}: quality, normal angle (mean ± s.e.)",
    )
    axes[1].set(
        xlabel="measured loss rate (%)",
        ylabel="10 log10(1/d_H) (dB)",
        title=f"{mesh_name}: quality, d_H (mean ± s.e.)",
    )
    axes[2].set(xlabel="measured loss rate (%)", ylabel="seconds from the request", title="medians")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize="small")
    fig.tight_layout()
    return fig
