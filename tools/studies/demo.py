"""``sgi demo``: the streaming system on loopback, server, lossy proxy and client.

Starts ``sgi-server`` on the bundled model (or MESH), ``sgi-netem`` in front of
it at 5 % Gilbert-Elliott loss (mean burst 2, seeded), and one ``sgi-client``
through the proxy, as three processes on 127.0.0.1; when the client is done,
stops the other two and leaves in --out the client's renders, meshes,
``progress.jsonl`` and ``summary.json``, the proxy's statistics and every
process's log.
"""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

from sgi.codec.mesh import DEFAULT_MESH
from sgi.errors import SGIError
from sgi.files import check_output_dir
from sgi.quantities import parse_duration
from sgi.tools import launch
from sgi.tools.studies.sweep import resolve_model

#: Seconds the client may run past its --deadline before it is stopped.
CLIENT_TIMEOUT_MARGIN = 120.0


def register(sub) -> None:
    p = sub.add_parser(
        "demo",
        help="server, 5%% lossy proxy and client on loopback, with renders of every refinement",
        description=(
            "Run sgi-server on MESH (default: the bundled Spot), sgi-netem in front of it at "
            "--loss (Gilbert-Elliott, mean burst --burst, seeded) and sgi-client through the "
            "proxy, as processes on 127.0.0.1. Leaves the client's refine-NN.png/.ply/.glb, "
            "progress.jsonl and summary.json, the proxy's statistics (netem.json) and the logs "
            "in --out, and prints where they are."
        ),
    )
    p.add_argument("mesh", nargs="?", default=str(DEFAULT_MESH), help="mesh (default: Spot)")
    p.add_argument("--out", default="out/demo", metavar="DIR", help="output (default out/demo)")
    p.add_argument("--loss", type=float, default=0.05, help="proxy loss rate (default 0.05)")
    p.add_argument("--burst", type=float, default=2.0, help="mean loss burst (default 2)")
    p.add_argument("--seed", type=int, default=1, help="proxy seed (default 1)")
    p.add_argument("--rate", default="2Mbit", help="server rate per client (default 2Mbit)")
    p.add_argument(
        "--bpp",
        type=float,
        default=4.0,
        help="budget of the served model, layer bits per top-layer pixel (default 4: on Spot "
        "at the server's 64/64/128 layers the split search then keeps all three layers; at 1 "
        "bpp it codes only the base)",
    )
    p.add_argument("--deadline", default="10s", help="client deadline (default 10s)")
    p.add_argument(
        "--preview-port", type=int, help="also serve the client's live preview on this port"
    )
    p.add_argument("--json", action="store_true", help="print the summary as JSON on stdout")
    p.set_defaults(func=run)


def run(args):
    if not 0.0 <= args.loss < 1.0:
        raise SGIError(f"--loss must be in [0, 1), got {args.loss}")
    if not args.bpp > 0:
        raise SGIError(f"--bpp must be positive, got {args.bpp}")
    if args.burst < 1.0:
        raise SGIError(f"--burst must be >= 1, got {args.burst}")
    deadline = parse_duration(args.deadline)
    mesh = resolve_model(args.mesh)
    out = check_output_dir(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for stale in ("progress.jsonl", "summary.json"):
        (out / stale).unlink(missing_ok=True)
    logs = out / "logs"
    logs.mkdir(exist_ok=True)
    models = out / "models"
    shutil.rmtree(models, ignore_errors=True)
    models.mkdir()
    shutil.copy(mesh, models / mesh.name)
    services: list[launch.Service] = []
    try:
        print(f"demo: starting sgi-server on {mesh.name} (encodes it first)", file=sys.stderr)
        server_argv = launch.python_module("sgi.server.cli") + ["--models", str(models)]
        server_argv += ["--port", "0", "--rate", args.rate, "--bpp", str(args.bpp)]
        server = launch.Service("server", server_argv, logs, launch.SERVER_START_TIMEOUT)
        services.append(server)
        netem_argv = launch.python_module("sgi.netem.cli") + ["--listen", "127.0.0.1:0"]
        netem_argv += ["--upstream", server.first["listening"], "--seed", str(args.seed)]
        if args.loss > 0:
            netem_argv += ["--loss", str(args.loss), "--burst", str(args.burst)]
        netem = launch.Service("netem", netem_argv, logs, launch.SERVICE_START_TIMEOUT)
        services.append(netem)
        print(
            f"demo: sgi-netem {netem.first['listen']} -> {server.first['listening']} at "
            f"{args.loss:.0%} loss, burst {args.burst:g}; running sgi-client",
            file=sys.stderr,
        )
        client_argv = launch.python_module("sgi.client.cli") + ["--server", netem.first["listen"]]
        client_argv += ["--model", mesh.stem, "--out", str(out), "--deadline", args.deadline]
        if args.preview_port is not None:
            client_argv += ["--preview-port", str(args.preview_port)]
        client_log = logs / "client.log"
        client_timeout = deadline + CLIENT_TIMEOUT_MARGIN
        client = launch.run(launch.Command(client_argv, client_log, client_timeout))
        netem.stop()
        final = next((x for x in reversed(netem.lines) if isinstance(x, dict)), {})
        (out / "netem.json").write_text(json.dumps(final, indent=1) + "\n")
    finally:
        for service in services:
            service.stop()
    shutil.rmtree(models, ignore_errors=True)
    if client.timed_out:
        raise SGIError(f"the client did not end within {client_timeout:g} s; see {client_log}")
    if client.returncode != 0 or not (out / "summary.json").is_file():
        raise SGIError(f"the client failed (exit {client.returncode}); see {client_log}")
    summary = json.loads((out / "summary.json").read_text())
    renders = sorted(p.name for p in Path(out).glob("refine-*.png"))
    if not args.json:
        print(
            f"demo: {summary['refinements']} refinements, {summary['layers_complete']}/"
            f"{summary['layers_total']} layers complete, {summary['packets_lost']} of "
            f"{summary['packets_received'] + summary['packets_lost']} packets lost, first "
            f"preview after {summary['time_to_first_preview']:.2f} s, final after "
            f"{summary['time_to_final_quality']:.2f} s",
            file=sys.stderr,
        )
        print(
            f"demo: renders {', '.join(renders)}; meshes and summary.json",
            file=sys.stderr,
        )
        print(f"demo: all in {out.resolve()}", file=sys.stderr)
    return {"out": str(out.resolve()), "renders": renders, "summary": summary, "netem": final}
