"""Streaming over loopback: the server against a bare send loop, 50 paced clients, first preview.

    python -m bench.stream [--load-sessions 1024] [--repeats 7] [--clients 50] [--rate 2Mbit]
    python -m bench.stream --only first-preview --meshes spot koala-4k ... [--assume-loss 0]

Three measurements in one run, each against a baseline taken in the same run:

1. **Sustained datagram rate.**  The server's own send path -- the real
   :class:`server.service.StreamServer` around a :class:`ServerEndpoint`
   with ``--load-sessions`` validated sessions (handshakes fed to it
   sans-I/O), unpaced -- sending each session's manifest and first pass on
   a real socket to a UDP sink; against a bare asyncio-dgram loop awaiting
   ``send`` of as many 1200-byte datagrams to the same kind of sink.  Both
   run in this process, alternately, ``--repeats`` times.  Target: the
   server reaches 70 % of the bare loop.  The server runs as it ships (a
   session's datagrams in segmentation-offload sends) and, reported beside
   it, with one ``sendto`` per datagram.
2. **Many paced clients.**  ``--clients`` sessions at once against a server
   pacing each at ``--rate``; every client counts the data packets missing
   from its sequence numbers.  Target: none lost (no send-side bursts that a
   receive buffer drops), each session near its rate.
3. **Time to first preview.**  A real ``sgi-client`` (render included),
   for ``--model`` or every one of ``--meshes``; the limit is the base
   layer's bytes (the units the first refinement needs: layer 1's, and the
   side information's when the file has any) at ``--rate``, plus one round
   trip (the request's challenge, measured here) and one warm render of what
   the client draws first (the base layer's decode, with a kept renderer as
   the client's render child keeps one), timed here (issue 14: not the
   manifest, which used to be most of it).  Target: within 1.5 x, with a base layer of at most 4 kB.
   Beside it, what the stream cost: the manifest, the layers, and every
   byte the server sent the real client (manifest and all datagrams with the
   FEC's parity, the server's log line) over the layer bytes and per input
   vertex (issue 14's target for grid-only models: at most 1.1 x the layers).

4. **Scheduling.**  ``--schedule-sessions`` sessions paced at ``--rate``,
   sans-I/O on an explicit clock (the endpoint alone, no sockets): the
   server's CPU time per simulated second and per datagram when the sessions
   arrive 0.1 ms apart (each due at its own time: a loop turn per datagram or
   so) against the same sessions arriving at once (every turn serves them
   all).  Reported, with no target of the issue's: whether one core keeps up
   (under 1 CPU-second per second), and the ratio per datagram.

The paced clients are :class:`sgi.transport.session.client.ClientSession` state machines
driven by a minimal loop here (no decoding, no files), so the measurement is
of the server, not of the clients.  Prints one JSON object.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import asyncio_dgram
import numpy as np

from sgi.client.cli import run_session
from sgi.codec.constants import DEFAULT_BPP
from sgi.codec.mesh import DEFAULT_MESH
from sgi.quantities import parse_rate
from sgi.transport import wire
from sgi.transport.session.client import ClientSession
from sgi.transport.session.events import UnitsRecovered

DATAGRAM = 1200
RECEIVE_BUFFER = 8 << 20


# --------------------------------------------------------------------------- children


def _start(argv: list[str], log: Path, timeout: float = 900.0) -> tuple[subprocess.Popen, dict]:
    """Start a child whose first stdout line is a JSON object; return it and that line."""
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=open(log, "w"), text=True)
    t0 = time.monotonic()
    line = proc.stdout.readline()
    if not line:
        raise SystemExit(f"{argv[2]} exited before listening (after {time.monotonic() - t0:.0f} s)")
    return proc, json.loads(line)


def _stop(proc: subprocess.Popen) -> str:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.stdout.read()


def _server(models: Path, rate: str, log: Path, cache: Path, extra=()) -> tuple:
    """``sgi-server`` on the bench's coded model (a .sgi, served as it is)."""
    argv = [sys.executable, "-m", "sgi.server.cli", "--models", str(models), "--port", "0"]
    argv += ["--rate", rate, "--quiet", "--max-sessions-per-host", "100000"]  # all on loopback
    argv += ["--cache-dir", str(cache), *extra]
    proc, first = _start(argv, log)
    host, port = first["listening"].rsplit(":", 1)
    return proc, (host, int(port))


def _session_lines(log: Path) -> list[dict]:
    out = []
    for line in log.read_text().splitlines():
        try:
            item = json.loads(line)
        except ValueError:
            continue
        if isinstance(item, dict) and "packets_sent" in item:
            out.append(item)
    return out


# --------------------------------------------------------------------------- load clients


async def _drive(session: ClientSession, server, on_data=None) -> ClientSession:
    """Run one session to its end over a connected socket; ``on_data(size, now)`` per datagram."""
    loop = asyncio.get_running_loop()
    sock = await asyncio_dgram.connect(server)
    sock.socket.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER)
    wake = asyncio.Event()

    async def receive():
        while True:
            try:
                data, _ = await sock.recv()
            except asyncio_dgram.TransportClosed:
                return
            except OSError:
                continue
            now = loop.time()
            session.receive_datagram(data, None, now)
            if on_data is not None:
                on_data(len(data), now)
            wake.set()

    def event(e):
        if on_data is not None and isinstance(e, UnitsRecovered):
            on_data(0, loop.time(), e)

    receiver = asyncio.create_task(receive())
    try:
        await run_session(session, sock, wake, event)
    finally:
        receiver.cancel()
        sock.close()
    return session


async def _concurrent_sessions(server, model: str, clients: int) -> list[dict]:
    loop = asyncio.get_running_loop()
    sessions = [ClientSession(model, loop.time(), deadline=60.0) for _ in range(clients)]
    done = await asyncio.gather(*(_drive(s, server) for s in sessions))
    return [{**s.counters(), "complete": bool(s.complete)} for s in done]


async def _first_layer_bytes(server, model: str) -> dict:
    """Bytes a lossless link carries from the request until layer 1 decodes."""
    loop = asyncio.get_running_loop()
    seen = {"bytes": 0, "first_layer_bytes": None, "first_layer_seconds": None, "rtt": None}
    start = loop.time()

    def count(size, now, event=None):
        if seen["rtt"] is None and size:
            seen["rtt"] = now - start  # the request's challenge: one round trip
        seen["bytes"] += size
        if event is not None and event.layers_complete >= 1 and seen["first_layer_bytes"] is None:
            seen["first_layer_bytes"] = seen["bytes"]
            seen["first_layer_seconds"] = now - start

    await _drive(ClientSession(model, loop.time(), deadline=60.0), server, count)
    return seen


# --------------------------------------------------------------------------- baselines


# --------------------------------------------------------------------------- send rate


async def _server_send_rate(
    container_path: Path, sessions: int, quiet: float = 0.3, gso: bool | None = None
) -> dict:
    """The server's adapter and sessions sending a model's first pass to ``sessions`` clients.

    The clients' requests and cookie echoes are handed to the endpoint directly
    (sans-I/O); from then on the real :class:`server.service.StreamServer`
    sends manifests and blocks on a real socket to one UDP sink that never
    reads (the kernel drops what does not fit; the sender does not wait).
    Nothing comes back, so each session stops after its first pass: the rate
    is the datagrams sent over the time until the last one.  ``gso`` as
    :class:`StreamServer` takes it (None: segmentation offload where it works).
    """
    from sgi.codec.container import read_container
    from sgi.server.service import StreamServer
    from sgi.transport.session.server import ServedModel, ServerConfig, ServerEndpoint
    from sgi.transport.streaming import StreamableModel

    loop = asyncio.get_running_loop()
    model = StreamableModel.from_container("m", read_container(container_path))
    config = ServerConfig(rate=1e12, max_sessions=max(sessions, 1), max_sessions_per_host=1 << 30)
    served = ServedModel(model, config)
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    address = sink.getsockname()
    results = []
    try:
        for attempt in ("warm-up", "measured"):  # the warm-up fills the shared block cache
            endpoint = ServerEndpoint({"m": served}, config)
            now = loop.time()
            cids = [(attempt == "measured") << 32 | k for k in range(sessions)]
            clients = {cid: ClientSession("m", now, connection_id=cid) for cid in cids}
            for client in clients.values():
                for data in client.datagrams_to_send(now):
                    endpoint.receive_datagram(data, address, now)
            # Only challenges so far (no session exists yet): hand each to its client.
            for data, _ in endpoint.datagrams_to_send(now):
                clients[wire.parse_datagram(data).connection_id].receive_datagram(data, None, now)
            for client in clients.values():
                for data in client.datagrams_to_send(now):
                    endpoint.receive_datagram(data, address, now)
            assert len(endpoint.sessions) == sessions
            server = StreamServer(endpoint, log=lambda line: None, gso=gso)
            task = asyncio.create_task(server.serve("127.0.0.1", 0))
            t0 = loop.time()
            last, last_change = -1, t0
            while loop.time() - last_change < quiet:
                await asyncio.sleep(0.01)
                sent = sum(s.packets_sent for s in endpoint.sessions.values())
                if sent != last:
                    last, last_change = sent, loop.time()
            server.stop()
            await task
            results.append(
                {"datagrams": last, "seconds": last_change - t0, "gso": server.sender.gso}
            )
    finally:
        sink.close()
    return {**results[-1], "sessions": sessions}


async def _bare_send_rate(address, count: int) -> dict:
    """A bare asyncio-dgram loop awaiting ``count`` sends of 1200 bytes to ``address``."""
    loop = asyncio.get_running_loop()
    sock = await asyncio_dgram.connect(address)
    payload = os.urandom(DATAGRAM)
    t0 = loop.time()
    for _ in range(count):
        try:
            await sock.send(payload)
        except OSError:
            pass
    seconds = loop.time() - t0
    sock.close()
    return {"datagrams": count, "seconds": seconds}


async def _rate_pair(container_path: Path, sessions: int) -> dict:
    """The server (with and without segmentation offload) and the bare loop, one after another."""
    server = await _server_send_rate(container_path, sessions)
    plain = await _server_send_rate(container_path, sessions, gso=False)
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    try:
        bare = await _bare_send_rate(sink.getsockname(), max(server["datagrams"], 1000))
    finally:
        sink.close()
    return {
        "server_datagrams": server["datagrams"],
        "server_gso": server["gso"],
        "server_datagrams_per_s": server["datagrams"] / server["seconds"],
        "server_no_gso_datagrams_per_s": plain["datagrams"] / plain["seconds"],
        "bare_datagrams_per_s": bare["datagrams"] / bare["seconds"],
    }


def _schedule_cost(container_path: Path, sessions: int, rate: float, apart: float) -> dict:
    """The endpoint's CPU time serving ``sessions`` paced sessions arriving ``apart`` s apart."""
    from sgi.codec.container import read_container
    from sgi.transport.session.server import ServedModel, ServerConfig, ServerEndpoint
    from sgi.transport.streaming import StreamableModel

    model = StreamableModel.from_container("m", read_container(container_path))
    config = ServerConfig(rate=rate, max_sessions=sessions, max_sessions_per_host=max(sessions, 1))
    endpoint = ServerEndpoint({"m": ServedModel(model, config)}, config)
    clients = {
        ("10.0.0.1", k + 1): ClientSession("m", 0.0, connection_id=k) for k in range(sessions)
    }
    for addr, client in clients.items():
        for data in client.datagrams_to_send(0.0):
            endpoint.receive_datagram(data, addr, 0.0)
    challenges = {addr: data for data, addr in endpoint.datagrams_to_send(0.0)}
    for addr, client in clients.items():
        client.receive_datagram(challenges[addr], None, 0.0)
    arrivals = [(k * apart, addr) for k, addr in enumerate(clients)]
    echoes = {addr: client.datagrams_to_send(0.0) for addr, client in clients.items()}
    endpoint.compute_wanted_blocks()  # the first blocks, as the server precomputes them
    start = arrivals[-1][0]  # measured once every session streams
    end = start + 0.25
    now, datagrams, turns, cpu = 0.0, 0, 0, 0.0
    while now < end:
        t0 = time.process_time()
        due = endpoint.get_timer()
        if arrivals and (due is None or arrivals[0][0] <= due):
            now, addr = arrivals.pop(0)
            for data in echoes[addr]:
                endpoint.receive_datagram(data, addr, now)
        elif due is None:
            break
        else:
            now = max(now, due)
        endpoint.handle_timer(now)
        sent = sum(len(group) for group, _ in endpoint.batches_to_send(now))
        t1 = time.process_time()
        endpoint.compute_wanted_blocks()  # off the loop in the server: not timed
        if now >= start:
            cpu += t1 - t0
            datagrams += sent
            turns += 1
    return {
        "sessions": sessions,
        "arrival_spacing_s": apart,
        "simulated_seconds": end - start,
        "datagrams": datagrams,
        "turns": turns,
        "cpu_seconds_per_second": cpu / (end - start),
        "cpu_us_per_datagram": cpu / max(datagrams, 1) * 1e6,
    }


def _warm_render_times(container_path: Path, repeats: int = 5) -> list[float]:
    """Seconds of ``repeats`` warm 640 x 480 renders of the first preview (after one cold one).

    What the client draws first: the model decoded from its base layer alone
    (``decode_container(upto_layer=1)``, for a grid-only model the grid mesh,
    strided as ``client.refine.render_grid`` strides it).  Warm as the
    client's render child is warm: one kept renderer (its OSMesa context and
    compiled shaders), as ``sgi.client.render_worker`` keeps one.
    """
    from sgi.client.refine import render_grid
    from sgi.codec.container import read_container
    from sgi.codec.model import decode_container
    from sgi.render import pyrender_module, render_mesh

    vertices, faces = render_grid(decode_container(read_container(container_path), upto_layer=1))
    renderer = pyrender_module().OffscreenRenderer(640, 480)
    try:
        render_mesh(vertices, faces, size=(640, 480), renderer=renderer)  # cold
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            render_mesh(vertices, faces, size=(640, 480), renderer=renderer)
            times.append(time.perf_counter() - t0)
    finally:
        renderer.delete()
    return times


# --------------------------------------------------------------------------- main

PARTS = ("rate", "scheduling", "paced", "first-preview")
#: Where ``--meshes`` names are looked up (the tests' variable, then the checkout's sibling).
SHARED_MESHES = Path(
    os.environ.get("SGI_SHARED_MESHES", Path(__file__).resolve().parents[2] / "shared" / "meshes")
)


def _mesh_path(token: str) -> Path:
    path = Path(token)
    if path.suffix:
        return path
    if token == "spot" and not (SHARED_MESHES / "spot.ply").exists():
        return Path(DEFAULT_MESH)
    return SHARED_MESHES / f"{token}.ply"


def _encode(mesh: Path, out: Path, args) -> None:
    """The mesh coded as ``sgi-server`` codes it: its own encode options (grid-only,
    ``--bpp`` of the layers, the progressive split, the base layer's cap)."""
    from sgi.server.cli import _encode_options
    from sgi.server.cli import build_parser as server_parser

    served = server_parser().parse_args(
        ["--models", str(mesh.parent), "--res", *args.res, "--bpp", str(args.bpp)]
    )
    argv = [sys.executable, "-m", "sgi.tools.cli", "encode", str(mesh), "-o", str(out), "--quiet"]
    argv += _encode_options(served)
    subprocess.run(argv, check=True, capture_output=True)


def _model_figures(container_path: Path) -> dict:
    """Bytes of the manifest, the layers, the side information and the base layer."""
    from sgi.codec.container import read_container
    from sgi.transport.streaming import SIDE_TILE, StreamableModel

    container = read_container(container_path)
    model = StreamableModel.from_container(container_path.stem, container)
    layer0 = sum(len(u.data) for u in model.units if u.layer == 0 and u.tile != SIDE_TILE)
    return {
        "file_bytes": container_path.stat().st_size,
        "grid_only": container.header.get("grid_only") is True,
        "input_vertices": int(container.header["mesh"]["vertices"]),
        "manifest_bytes": len(model.manifest),
        "layer_bytes": model.layer_bytes,
        "side_bytes": model.side_bytes,
        "base_layer_bytes": layer0,
        # What the first refinement waits for: the side units (if any) and layer 1's.
        "first_refinement_bytes": layer0 + model.side_bytes,
    }


def _first_preview(mesh: Path, container_path: Path, args, rate: float, work: Path, cache: Path):
    """A real client's time to the first preview against the base layer's limit, and bytes."""
    name = container_path.stem
    models = container_path.parent
    figures = _model_figures(container_path)
    extra = ["--assume-loss", str(args.assume_loss)]
    fast, fast_addr = _server(models, "100Gbit", work / f"{name}-fast.log", cache, extra)
    try:
        first = asyncio.run(_first_layer_bytes(fast_addr, name))
    finally:
        _stop(fast)
    # The warm render, the limit's largest term, timed before and after the client's
    # run (its median over both): on a loaded machine a render's time drifts by tens
    # of percent within a minute, and the client's render lies between the two.
    renders = _warm_render_times(container_path)
    log = work / f"{name}-paced.log"
    paced, paced_addr = _server(models, args.rate, log, cache, extra)
    try:
        out = work / f"{name}-client"
        argv = ["--server", f"{paced_addr[0]}:{paced_addr[1]}", "--model", name]
        argv += ["--out", str(out), "--quiet"]
        proc = subprocess.run(
            [sys.executable, "-m", "sgi.client.cli", *argv],
            capture_output=True,
            text=True,
            timeout=300,
        )
        time.sleep(0.3)
    finally:
        _stop(paced)
    (session,) = _session_lines(log) or [{}]
    summary = json.loads((out / "summary.json").read_text()) if proc.returncode == 0 else {}
    stages = _first_preview_stages(out) if proc.returncode == 0 else {}
    renders += _warm_render_times(container_path)
    render = float(np.median(renders))
    rtt = first["rtt"] or 0.0
    transmission = figures["first_refinement_bytes"] * 8 / rate
    limit = transmission + rtt + render
    ttfp = summary.get("time_to_first_preview")
    sent = session.get("bytes_sent")
    return {
        "mesh": mesh.stem,
        **figures,
        "client_exit": proc.returncode,
        "time_to_first_preview": ttfp,
        # Refinements the client wrote (issue 16: one per layer for a lossless client).
        "refinements": summary.get("refinements"),
        "transmission_seconds": transmission,
        "rtt_seconds": rtt,
        "warm_render_seconds": render,
        "warm_render_before_after": [float(np.median(renders[:5])), float(np.median(renders[5:]))],
        "limit_seconds": limit,
        "ratio": None if not ttfp else ttfp / limit,
        # The client's first preview in stages (seconds): what its progress line times.
        "first_preview_stages": stages,
        "target": 1.5,
        "met": bool(ttfp and ttfp / limit <= 1.5 and figures["base_layer_bytes"] <= 4096),
        # The old limit's numerator: every byte until layer 1 decoded, manifest included.
        "bytes_until_first_layer": first["first_layer_bytes"],
        "stream_bytes": sent,
        "stream_over_layers": None if not sent else sent / figures["layer_bytes"],
        "stream_bits_per_input_vertex": None if not sent else sent * 8 / figures["input_vertices"],
        "stream_target": 1.1,
        "assume_loss": args.assume_loss,
    }


def _first_preview_stages(out: Path) -> dict:
    """The client's first refinement in stages, from its first progress line.

    ``until_decode`` is the time from the request until its decode began
    (the base layer's bytes, one round trip, the client's wait for them), then
    ``decode``, ``render`` (the offscreen render alone) and ``png`` (encoded
    and on disk): they add up to ``time_to_first_preview``.
    """
    lines = (out / "progress.jsonl").read_text().splitlines()
    if not lines:
        return {}
    first = json.loads(lines[0])
    decode, render = first.get("decode_seconds", 0.0), first.get("render_seconds", 0.0)
    png = first.get("png_seconds", 0.0)
    total = first.get("preview_seconds") or 0.0
    return {
        "until_decode": total - decode - render - png,
        "decode": decode,
        "render": render,
        "png": png,
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.stream", description=__doc__.split("\n")[0])
    p.add_argument(
        "--load-sessions", type=int, default=1024, help="sessions of the send-rate test (1024)"
    )
    p.add_argument("--clients", type=int, default=50, help="concurrent paced clients (50)")
    p.add_argument("--rate", default="2Mbit", help="pacing of the paced clients (2Mbit)")
    p.add_argument(
        "--bpp",
        type=float,
        default=DEFAULT_BPP,
        help=f"budget of the served model (sgi-server's {DEFAULT_BPP:g})",
    )
    p.add_argument("--res", nargs="+", default=["64", "64", "128"], help="its layer resolutions")
    p.add_argument("--model", default=str(DEFAULT_MESH), help="mesh to serve (bundled Spot)")
    p.add_argument(
        "--meshes",
        nargs="+",
        metavar="MESH",
        help="measure the first preview on each (names in $SGI_SHARED_MESHES or paths)",
    )
    p.add_argument(
        "--sgi",
        metavar="DIR",
        help="serve DIR/NAME.sgi for each mesh instead of encoding it here",
    )
    p.add_argument(
        "--only", nargs="+", choices=PARTS, default=list(PARTS), help="measurements to run (all)"
    )
    p.add_argument(
        "--assume-loss",
        type=float,
        default=0.05,
        help="the first-preview servers' loss before a report (sgi-server's 0.05)",
    )
    p.add_argument("--repeats", type=int, default=7, help="repeats of the rate comparison (7)")
    p.add_argument(
        "--schedule-sessions", type=int, default=200, help="sessions of the scheduling test (200)"
    )
    args = p.parse_args(argv)
    rate = parse_rate(args.rate)
    work = Path(tempfile.mkdtemp(prefix="bench-stream-"))
    cache = work / "server-cache"  # fresh: blocks cached by an older packetizer never served

    def coded(mesh: Path) -> Path:
        folder = work / "models" / mesh.stem
        path = folder / f"{mesh.stem}.sgi"
        if path.exists():
            return path
        folder.mkdir(parents=True)
        if args.sgi:
            shutil.copy(Path(args.sgi) / path.name, path)
        else:
            _encode(mesh, path, args)
        return path

    try:
        model_path = _mesh_path(args.model)
        name = model_path.stem
        result = {"model": name, "bpp": args.bpp, "res": args.res, "datagram": DATAGRAM}
        served_here = {"rate", "scheduling", "paced"} & set(args.only) or not args.meshes
        container_path = coded(model_path) if served_here else None
        models = None if container_path is None else container_path.parent

        # 1. sustained datagram rate: the server's send path against a bare send loop.
        if "rate" in args.only:
            runs = [
                asyncio.run(_rate_pair(container_path, args.load_sessions))
                for _ in range(args.repeats)
            ]
            ratios = [r["server_datagrams_per_s"] / r["bare_datagrams_per_s"] for r in runs]
            no_gso = [r["server_no_gso_datagrams_per_s"] / r["bare_datagrams_per_s"] for r in runs]
            result["datagram_rate"] = {
                "model_file": container_path.name,
                "sessions": args.load_sessions,
                "runs": runs,
                "bare_median": float(np.median([r["bare_datagrams_per_s"] for r in runs])),
                "server_median": float(np.median([r["server_datagrams_per_s"] for r in runs])),
                "ratio_median": float(np.median(ratios)),
                "server_no_gso_median": float(
                    np.median([r["server_no_gso_datagrams_per_s"] for r in runs])
                ),
                "ratio_no_gso_median": float(np.median(no_gso)),
                "target": 0.7,
                "met": bool(np.median(ratios) >= 0.7),
            }

        # 4. (first: no sockets) the scheduler, sessions arriving apart against at once.
        if "scheduling" in args.only:
            together = _schedule_cost(container_path, args.schedule_sessions, rate / 8, 0.0)
            apart = _schedule_cost(container_path, args.schedule_sessions, rate / 8, 1e-4)
            result["scheduling"] = {
                "together": together,
                "apart": apart,
                "apart_over_together_per_datagram": apart["cpu_us_per_datagram"]
                / together["cpu_us_per_datagram"],
                "keeps_up": apart["cpu_seconds_per_second"] < 1.0,
            }

        # 2. many clients at once, each paced at --rate.
        if "paced" in args.only:
            paced, paced_addr = _server(models, args.rate, work / "server-paced.log", cache)
            try:
                t0 = time.monotonic()
                clients = asyncio.run(_concurrent_sessions(paced_addr, name, args.clients))
                wall = time.monotonic() - t0
                time.sleep(0.3)
                lines = _session_lines(work / "server-paced.log")
            finally:
                _stop(paced)
            rates = [x["bytes_sent"] * 8 / x["duration_s"] for x in lines if x["duration_s"] > 0]
            lost = sum(c["packets_lost"] for c in clients)
            result["paced_clients"] = {
                "clients": args.clients,
                "complete": sum(c["complete"] for c in clients),
                "packets_received": sum(c["packets_received"] for c in clients),
                "packets_lost": lost,
                "session_rate_bits_median": float(np.median(rates)) if rates else None,
                "configured_rate_bits": rate,
                "wall_seconds": wall,
                "target": "no packet lost",
                "met": lost == 0 and all(c["complete"] for c in clients),
            }

        # 3. a real client's time to the first preview at --rate, per mesh.
        if "first-preview" in args.only:
            meshes = [_mesh_path(m) for m in args.meshes] if args.meshes else [model_path]
            previews = []
            for mesh in meshes:
                path = coded(mesh)
                previews.append(_first_preview(mesh, path, args, rate, work, cache))
                print(json.dumps(previews[-1]), file=sys.stderr, flush=True)
            result["first_preview"] = previews if args.meshes else previews[0]
    finally:
        shutil.rmtree(work, ignore_errors=True)
    print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
