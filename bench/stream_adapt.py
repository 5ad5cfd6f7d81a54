"""How much the receiver reports' adaptive protection helps on a lossy channel.

    python -m bench.stream_adapt [--loss 0.2] [--burst 2] [--runs 20] [--seed 0]

The model (spot, 3-layer SGI of ``--res`` at ``--bpp``, 64-pixel tiles) is
streamed by :class:`~sgi.transport.session.server.ServerEndpoint` to one
:class:`~sgi.transport.session.client.ClientSession` through a simulated link with an
explicit clock (no sockets, no wall time: every figure is deterministic for a
seed).  Server -> client datagrams are lost by a seeded Gilbert-Elliott
channel of ``--loss`` and ``--burst``; the other direction is lossless.  The
server assumes ``--prior-loss`` / ``--prior-burst`` before the first report.

Three senders, each over the same ``--runs`` loss patterns:

* ``fixed``: protection from the prior for the whole stream (no adaptation);
* ``adaptive``: the same prior, then the loss and burst length the client
  reports every 250 ms (the default server);
* ``oracle``: the true channel from the start (what adaptation aims for);
* ``adaptive_eep``: adaptive, but equal protection of every unit of a block.

Two measurements per sender:

1. **One pass, no repairs** (``max_rounds = 0``): the share of units and of
   layers recovered after one pass over the model, and the quality of the
   concealed decode, 10 log10(1 / d_H) against the original mesh.
2. **With repair rounds** (the default server): the simulated time from the
   request until every unit is in, the data bytes sent (the manifest
   excluded: it is the same for all) and the repair rounds used.

Prints one JSON object.  Means over the runs; ``time_to_complete_s`` over the
runs that completed, ``curvature_db`` over those that decoded at all.

Measured (``--runs 20``, seed 0, spot 128/128/256 at 4 bpp: 27 units, 32.9 kB
of layers and a 50 kB manifest; 20 % loss, burst 2, prior 2 %, 2 Mbit/s,
1200-byte datagrams), fixed / adaptive / oracle:

* 16-packet blocks, one pass: units 0.39 / 0.91 / 0.97, layers complete
  0.9 / 2.15 / 2.4, complete 1 / 12 / 15 of 20;
  with repairs: complete 18 / 20 / 20, 1.89 / 1.18 / 1.15 s, 201 / 139 / 131 kB
  sent, 2.85 / 0.55 / 0.35 repair rounds.
* 32-packet blocks, one pass: units 0.23 / 0.88 / 1.0; with repairs complete
  16 / 20 / 20, 2.12 / 1.16 / 1.07 s, 239 / 144 / 133 kB.
* 8-packet blocks, one pass: units 0.62 / 0.82 / 0.80; with repairs complete
  17 / 18 / 20, 1.63 / 1.23 / 1.17 s, 171 / 148 / 140 kB.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from sgi.codec import model as codec
from sgi.codec.container import read_container
from sgi.codec.mesh import load_mesh
from sgi.transport.channel import GilbertElliott
from sgi.transport.session.client import ClientSession
from sgi.transport.session.events import SessionClosed
from sgi.transport.session.server import ServerConfig, ServerEndpoint
from sgi.transport.session.state import ClientState
from sgi.transport.streaming import StreamableModel, decode_units

REPO = Path(__file__).resolve().parents[1]


def simulate(endpoint, client, lost, latency=0.01, until=120.0):
    """Drive one endpoint and one client on an explicit clock; ``lost[i]`` drops datagram i.

    Returns the simulated time the client had every unit (None if never) and
    the server's :class:`SessionClosed`.
    """
    import heapq
    import itertools

    now, queue, order, down = 0.0, [], itertools.count(), 0
    address = ("10.0.0.1", 5000)
    ended = complete_at = None
    while now <= until:
        for data, _ in endpoint.datagrams_to_send(now):
            if not lost[down % lost.size]:
                heapq.heappush(queue, (now + latency, next(order), "c", data))
            down += 1
        if endpoint.compute_wanted_blocks():
            continue
        for data in client.datagrams_to_send(now):
            heapq.heappush(queue, (now + latency, next(order), "s", data))
        while (event := endpoint.next_event()) is not None:
            if isinstance(event, SessionClosed):
                ended = event
        while client.next_event() is not None:
            pass
        if complete_at is None and client.complete:
            complete_at = now
        if client.state is ClientState.CLOSED and not endpoint.sessions and not queue:
            break
        times = [t for t in (endpoint.get_timer(), client.get_timer()) if t is not None]
        if queue:
            times.append(queue[0][0])
        if not times:
            break
        now = max(now, min(times))
        while queue and queue[0][0] <= now:
            _, _, dest, data = heapq.heappop(queue)
            if dest == "c":
                client.receive_datagram(data, None, now)
            else:
                endpoint.receive_datagram(data, address, now)
        for machine in (endpoint, client):
            timer = machine.get_timer()
            if timer is not None and timer <= now:
                machine.handle_timer(now)
    return complete_at, ended


def run_sender(model, mesh, patterns, prior, adaptive, max_rounds, args, equal=False):
    rows = []
    for lost in patterns:
        config = ServerConfig(
            rate=args.rate / 8,
            n_packets=args.block_packets,
            max_datagram=args.datagram,
            prior=prior,
            adaptive=adaptive,
            max_rounds=max_rounds,
            equal=equal,
        )
        endpoint = ServerEndpoint({"spot": model}, config, secret=b"bench" * 8)
        client = ClientSession(
            "spot", 0.0, connection_id=1, max_datagram=args.datagram, deadline=args.deadline
        )
        complete_at, ended = simulate(endpoint, client, lost)
        row = {
            "complete": client.complete,
            "units": len(client.units) / len(model.units),
            "complete_time": complete_at,
            "rounds": ended.rounds if ended else None,
            "bytes_sent": ended.bytes_sent if ended else None,
            "measured_loss": client.meter.loss_rate,
        }
        partial = decode_units(client.manifest, client.units) if client.manifest else None
        row["layers_complete"] = 0 if partial is None else partial.layers_complete
        if partial is not None and partial.decoded is not None:
            figures = codec.evaluate(mesh, partial.decoded)
            row["curvature_db"] = figures["curvature_db"]
        else:
            row["curvature_db"] = None
        rows.append(row)
    return rows


def summarize(rows):
    def mean(key):
        values = [r[key] for r in rows if r[key] is not None]
        return float(np.mean(values)) if values else None

    return {
        "runs": len(rows),
        "complete": sum(r["complete"] for r in rows),
        "units_recovered": mean("units"),
        "layers_complete": mean("layers_complete"),
        "curvature_db": mean("curvature_db"),
        "decodable": sum(r["curvature_db"] is not None for r in rows),
        "time_to_complete_s": mean("complete_time"),
        "bytes_sent": mean("bytes_sent"),
        "repair_rounds": mean("rounds"),
        "measured_loss": mean("measured_loss"),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--mesh", default=str(REPO / "common" / "data" / "spot.ply"))
    p.add_argument("--res", nargs=3, default=["128", "128", "256"])
    p.add_argument("--bpp", type=float, default=4.0)
    p.add_argument("--loss", type=float, default=0.2)
    p.add_argument("--burst", type=float, default=2.0)
    p.add_argument("--prior-loss", type=float, default=0.02)
    p.add_argument("--prior-burst", type=float, default=1.0)
    p.add_argument("--runs", type=int, default=20)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--rate", type=float, default=2e6, help="bits per second")
    p.add_argument("--datagram", type=int, default=1200)
    p.add_argument("--block-packets", type=int, default=16)
    p.add_argument("--deadline", type=float, default=60.0)
    args = p.parse_args(argv)

    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        sgi = Path(tmp) / "model.sgi"
        subprocess.run(
            [
                sys.executable,
                "-m",
                "sgi.tools.cli",
                "encode",
                args.mesh,
                "-o",
                str(sgi),
                "--res",
                *args.res,
                "--bpp",
                str(args.bpp),
                "--split",
                "0.4",
                "0.3",
                "0.3",
                "--tile-size",
                "64",
                "--quiet",
                "--connectivity",
                "raw",
                "--budget-scope",
                "layers",
            ],
            check=True,
        )
        container = read_container(sgi)
    model = StreamableModel.from_container("spot", container)
    mesh = load_mesh(args.mesh)
    full = codec.evaluate(mesh, codec.decode_container(container))
    channel = GilbertElliott.from_loss_and_burst(args.loss, args.burst)
    rng = np.random.default_rng(args.seed)
    patterns = [channel.sample_losses(rng, 20000)[0] for _ in range(args.runs)]
    prior = (args.prior_loss, args.prior_burst)
    senders = {
        "fixed": (prior, False, False),
        "adaptive": (prior, True, False),
        "oracle": ((args.loss, args.burst), False, False),
        "adaptive_eep": (prior, True, True),
    }
    result = {
        "model": {
            "units": len(model.units),
            "layer_bytes": int(model.sizes.sum()),
            "manifest_bytes": len(model.manifest),
            "lossless_curvature_db": full["curvature_db"],
        },
        "channel": {"loss": args.loss, "burst": args.burst, "seed": args.seed},
        "prior": {"loss": args.prior_loss, "burst": args.prior_burst},
        "link": {
            "rate_bps": args.rate,
            "datagram": args.datagram,
            "block_packets": args.block_packets,
        },
        "one_pass": {},
        "with_repairs": {},
    }
    for name, (sender_prior, adaptive, equal) in senders.items():
        one = run_sender(model, mesh, patterns, sender_prior, adaptive, 0, args, equal)
        result["one_pass"][name] = summarize(one)
        full_run = run_sender(model, mesh, patterns, sender_prior, adaptive, 8, args, equal)
        result["with_repairs"][name] = summarize(full_run)
    result["seconds"] = time.perf_counter() - t0
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
