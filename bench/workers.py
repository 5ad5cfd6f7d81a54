"""Server throughput: ``sgi-server --workers N`` against one process, sessions on loopback.

    python -m bench.workers --workers 1 2 --seconds 20 --concurrency 32 [--clients protocol|full]

For each ``--workers`` value (the first is the baseline, timed in the same
run) a real ``sgi-server`` serves the bundled Spot, encoded once into a
cache shared by the runs (grid-only, the server's defaults), at a rate no
client limits (``--rate 1Gbit``) and with session limits no client reaches.
``--concurrency`` client sessions, each from its own socket so the kernel
spreads them over the workers, fetch the model again and again for
``--seconds``: with ``--clients protocol`` (the default) sessions of the
client's own protocol (:func:`sgi.client.cli.run_session` driving a
:class:`~sgi.transport.session.client.ClientSession`: cookie, manifest,
blocks and their FEC, receiver reports, close) that decode and write
nothing, shared among ``--processes`` generator processes; with ``--clients
full`` real client sessions (:class:`sgi.client.cli.StreamClient` over UDP,
no renders) that decode and write every refinement, in this process.
Reported per run: sessions completed and failed, datagrams the clients
received, both per second, and the load average before and after (the
machine may be shared).  The speed-up is run over baseline, in datagrams per
second.  One JSON object on stdout.

The clients run in this one process, on the same cores as the server: with
2 cores, one server worker and the clients already share the machine, so the
figure is a lower bound of what a second worker buys on a host of its own.

Measured 2026-12-21 (load average 2.1-2.7, ``--seconds 15 --concurrency 32``):
1 worker 69.4 datagrams/s (11.6 sessions/s), 2 workers 83.0 (13.8): 1.19x.
The clients bound it: each session decodes and writes its meshes in this
process (Spot grid-only is 6 datagrams a session), so the server is far
from busy.  Without decodes (``--clients protocol``, load average 4-5,
``--seconds 15 --concurrency 32``): 1 worker 1846 datagrams/s (301
sessions/s), 2 workers 1958 (324): 1.06x; with ``--processes 2`` 2049 (325)
against 1826 (301): 0.89x.  So one worker serves about 27x what the decoding
clients asked of it, and on 2 cores that the generators share a second
worker has no core of its own to add: the speed-up needs a host where the
load comes from elsewhere.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _start_server(models: Path, cache: Path, workers: int) -> tuple[subprocess.Popen, int]:
    argv = [sys.executable, "-m", "sgi.server.cli", "--models", str(models), "--port", "0"]
    argv += ["--cache-dir", str(cache), "--rate", "1Gbit", "--quiet", "--workers", str(workers)]
    argv += ["--max-sessions", "100000", "--max-sessions-per-host", "100000"]
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    line = proc.stdout.readline()
    if not line:
        raise SystemExit(f"bench.workers: sgi-server --workers {workers} did not start")
    return proc, int(json.loads(line)["listening"].rsplit(":", 1)[1])


async def _protocol_load(port: int, seconds: float, concurrency: int) -> dict:
    """Sessions of the client's protocol (:func:`sgi.client.cli.run_session`: request,
    cookie, manifest, blocks with their FEC, receiver reports, repairs, close) that decode
    and write nothing: what the server serves, without the decodes that bound ``_load``."""
    import asyncio_dgram

    from sgi.client.cli import run_session
    from sgi.transport.session.client import ClientSession

    loop = asyncio.get_running_loop()
    end = loop.time() + seconds
    totals = {"sessions": 0, "failed": 0, "datagrams": 0}

    async def one_client() -> None:
        while loop.time() < end:
            session = ClientSession("spot", loop.time(), deadline=10.0)
            wake = asyncio.Event()
            sock = await asyncio_dgram.connect(("127.0.0.1", port))

            async def receive(sock=sock, session=session, wake=wake) -> None:
                while True:
                    try:
                        data, _ = await sock.recv()
                    except asyncio_dgram.TransportClosed:
                        return
                    except OSError:
                        continue
                    session.receive_datagram(data, None, loop.time())
                    wake.set()

            receiver = asyncio.create_task(receive())
            try:
                await run_session(session, sock, wake)
            except Exception:  # a failed session is counted, the load goes on
                totals["failed"] += 1
                continue
            finally:
                receiver.cancel()
                sock.close()
            totals["sessions" if session.complete else "failed"] += 1
            totals["datagrams"] += session.counters()["packets_received"]

    started = time.perf_counter()
    await asyncio.gather(*(one_client() for _ in range(concurrency)))
    elapsed = time.perf_counter() - started
    return {**totals, "seconds": elapsed}


async def _load(port: int, seconds: float, concurrency: int, out: Path) -> dict:
    from sgi.client.cli import StreamClient
    from sgi.client.refine import RefinementWriter
    from sgi.transport.session.client import ClientSession

    loop = asyncio.get_running_loop()
    end = loop.time() + seconds
    totals = {"sessions": 0, "failed": 0, "datagrams": 0}

    async def one_client(k: int) -> None:
        while loop.time() < end:
            session = ClientSession("spot", loop.time(), deadline=10.0)
            start = time.monotonic()
            folder = out / f"c{k}"
            client = StreamClient(
                session, lambda f=folder, s=start: RefinementWriter(f, s, render_size=None)
            )
            try:
                summary = await client.run(("127.0.0.1", port))
            except Exception:  # a failed session is counted, the load goes on
                totals["failed"] += 1
                continue
            totals["sessions" if summary.get("complete") else "failed"] += 1
            totals["datagrams"] += session.counters()["packets_received"]

    started = time.perf_counter()
    await asyncio.gather(*(one_client(k) for k in range(concurrency)))
    elapsed = time.perf_counter() - started
    return {
        **totals,
        "seconds": elapsed,
        "sessions_per_second": totals["sessions"] / elapsed,
        "datagrams_per_second": totals["datagrams"] / elapsed,
    }


def _generators(port: int, args) -> dict:
    """``--processes`` load generators (this module, ``--generator``) at once; their sums."""
    share = [args.concurrency // args.processes] * args.processes
    for k in range(args.concurrency % args.processes):
        share[k] += 1
    procs = [
        subprocess.Popen(
            [sys.executable, "-m", "bench.workers", "--generator", str(port)]
            + ["--seconds", str(args.seconds), "--concurrency", str(n)],
            stdout=subprocess.PIPE,
            text=True,
            cwd=REPO,
        )
        for n in share
        if n
    ]
    parts = [json.loads(p.communicate()[0].strip().splitlines()[-1]) for p in procs]
    elapsed = max(part["seconds"] for part in parts)
    totals = {k: sum(part[k] for part in parts) for k in ("sessions", "failed", "datagrams")}
    return {
        **totals,
        "seconds": elapsed,
        "sessions_per_second": totals["sessions"] / elapsed,
        "datagrams_per_second": totals["datagrams"] / elapsed,
        "generators": len(parts),
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m bench.workers", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--seconds", type=float, default=20.0, help="load per run (default 20)")
    parser.add_argument("--concurrency", type=int, default=32, help="clients at once (32)")
    parser.add_argument(
        "--clients",
        choices=("protocol", "full"),
        default="protocol",
        help="protocol (default): sessions that run the client's protocol and decode nothing, "
        "in --processes generator processes; full: real sgi-client sessions that decode every "
        "refinement, in this process",
    )
    parser.add_argument(
        "--processes", type=int, default=1, help="load generator processes (protocol; 1)"
    )
    parser.add_argument("--generator", type=int, metavar="PORT", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.generator is not None:  # one generator process of --clients protocol
        result = asyncio.run(_protocol_load(args.generator, args.seconds, args.concurrency))
        print(json.dumps(result))
        return 0
    if any(w < 1 for w in args.workers) or args.seconds <= 0 or args.concurrency < 1:
        parser.error("--workers >= 1, --seconds > 0 and --concurrency >= 1")
    if not 1 <= args.processes <= args.concurrency:
        parser.error("--processes must be 1..--concurrency")
    work = Path(tempfile.mkdtemp(prefix="bench-workers-"))
    try:
        models = work / "models"
        models.mkdir()
        shutil.copy(REPO / "common" / "data" / "spot.ply", models / "spot.ply")
        cache = work / "cache"
        runs = []
        for workers in args.workers:
            proc, port = _start_server(models, cache, workers)
            try:
                before = os.getloadavg()[0]
                if args.clients == "full":
                    result = asyncio.run(_load(port, args.seconds, args.concurrency, work / "out"))
                else:
                    result = _generators(port, args)
                result.update(workers=workers, load_before=before, load_after=os.getloadavg()[0])
            finally:
                proc.send_signal(signal.SIGTERM)
                proc.communicate(timeout=60)
            runs.append(result)
            print(f"bench.workers: {workers} worker(s): {result}", file=sys.stderr, flush=True)
        base = runs[0]["datagrams_per_second"]
        for run in runs:
            run["speedup"] = run["datagrams_per_second"] / base if base else None
        print(
            json.dumps(
                {
                    "clients": args.clients,
                    "concurrency": args.concurrency,
                    "seconds": args.seconds,
                    "runs": runs,
                }
            )
        )
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
