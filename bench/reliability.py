"""Reliability and security of the stream (issue 15): one JSON line per check.

    python -m bench.reliability [--inputs N] [--soak-minutes M] [--only CHECK ...]

Checks, each against a real component:

* ``fuzz`` -- one line per fuzz target (:mod:`tests.fuzz`): inputs tried,
  crashes, hangs, over-memory inputs, peak RSS of the worker processes.  By
  default a short run (2000 inputs a parser target, 30 a decode target);
  ``--inputs N`` runs N on every target.  Targets: 0 crashes, 0 hangs, no
  input of <= 64 KB above 256 MB.
* ``declared_size`` -- a Spot ``.sgi`` (< 64 KB) whose layer 1 header and
  SIZ marker both declare an S x S image (S = 1024 .. 8192), and the
  grid-only file ``sgi encode`` writes by default with its top layer so
  (S = 1024, 2048: the grid mesh written), decoded by ``sgi decode`` in a
  fresh process: exit status, its one line, peak RSS.  Target: <= 256 MB;
  a layer above 1024 x 1024 pixels (``sgi encode --res``'s limit) refused.
* ``client_memory`` -- ``sgi-client`` with its renders (PNG and GLB) on,
  fetching Spot encoded with a 1024 x 1024 top layer (grid-only, about
  52 kB) from a real ``sgi-server``: peak RSS of the client and the server.
  Target: <= 256 MB each.
* ``amplification`` -- a real ``sgi-server`` over UDP on loopback.  Spoofed
  sources: 64 sockets each send one REQUEST (padded as the client pads it)
  and never echo; bytes the server sent each of them over bytes each sent.
  Replayed ECHOs: a client completes the handshake, closes, then its
  captured ECHO is replayed 10 times from its address; bytes the server
  sent back after the first replay over bytes replayed.  And 10 replays into
  a live session: manifest bytes sent again over bytes replayed (the
  manifest goes out again only on request).  Target: <= 3x.
* ``sessions_per_address`` -- 16 sockets of one address handshake with the
  same server; how many it gives a session (MANIFEST or DATA) and how many
  it refuses (ERROR busy).  Target: <= 4.
* ``loss`` -- realized loss against nominal: 100 seeded runs of 400
  datagrams through the real lossy proxy (:class:`sgi.netem.proxy.LossyProxy`
  on UDP sockets) at a nominal 10 % with mean bursts of 2, against the
  Gilbert-Elliott model's exact mean and variance of the loss fraction of
  400 packets from the stationary start.
* ``loss_sweep`` -- ``sgi-server`` -> ``sgi-netem`` at 0, 10, ..., 90 %
  (independent losses both ways) -> ``sgi-client`` as a process, 10 s
  deadline: exit status, summary, and the ways the run fails to tell the
  truth (:func:`client_run_problems`).  Target: none, and no crash.
* ``flood`` -- a real client's time to the first preview (median of 3)
  without and during a flood from one process (64 sockets, padded
  REQUESTs, forged ECHOs, junk, as fast as it sends), and beside the same
  process sending to a socket nobody reads (a decoy: the core the flood
  takes from the client on one machine, with no work for the server); the
  server's CPU per flood datagram it received (microseconds, over 3 s of
  flood alone).  The flood has a core to itself, as an attacker's machine
  would be (:func:`flood_cpus`).  Target: <= 2x.
* ``orphans`` -- kill -9 of a parent that has children (a child the tool
  starts through ``sgi.tools.launch``, ``sgi-server``'s start-up encode,
  ``sgi-server --workers 2``, ``sgi demo``'s server, proxy and client):
  seconds until every child has ended.  Target: a few (5).
* ``soak`` -- ``sgi-server`` behind ``sgi-netem`` at 5 % loss (mean bursts
  of 2): sessions one after another in 50 lanes at once, until at least 200
  have run and ``--soak-minutes`` have passed; sessions completed with every
  unit byte for byte the model's, and the server's RSS after the first
  minute (half-way, in a soak shorter than two minutes) and at the end.
  Target: every session completes right; RSS at the end within 10 % of the
  first minute's.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
TESTS = REPO / "tests"
if str(TESTS) not in sys.path:
    sys.path.insert(0, str(TESTS))

CHECKS = (
    "fuzz",
    "declared_size",
    "client_memory",
    "amplification",
    "sessions_per_address",
    "loss",
    "loss_sweep",
    "flood",
    "orphans",
    "soak",
)
SHORT_FAST_INPUTS = 2000
SHORT_DECODE_INPUTS = 30
QUANTILES = (0.05, 0.5, 0.95)
#: The soak: at least this many sessions, this many at a time, for --soak-minutes.
SOAK_SESSIONS = 200
SOAK_AT_ONCE = 50
#: Seconds the soak's proxy keeps a silent client's flow.  Every soak session
#: is a new client port, up to about 170 a second at the start; at the proxy's
#: default of 60 s its 1,024-flow table filled with finished clients within
#: 10 s and refused newcomers (10-minute soak at 59909f2, idle machine: 1,718
#: of 12,194 sessions "no answer from the server", 17,811 datagrams refused by
#: the proxy, 0 dropped by the server).  A live session sends a REPORT every
#: 2 s, so 10 s of silence is a client that has ended.
SOAK_PROXY_IDLE = 10.0
#: Flows the soak's proxy holds at once.  New client ports arrive at up to
#: about 170 a second at the start (61 a second on average), each held
#: SOAK_PROXY_IDLE after its last datagram: about 1,700 at the peak, over the
#: default 1,024 (10-minute soak, 2026-12-22 02:03 UTC, idle machine: 49 refused
#: at moments, 54 of 36,598 sessions "no answer from the server").  4,096 is
#: 400 new ports a second; the proxy raises its descriptor limit to match.
SOAK_PROXY_FLOWS = 4096


def emit(line: dict) -> None:
    print(json.dumps(line), flush=True)


# --------------------------------------------------------------------------- fuzz


def check_fuzz(inputs: int | None, nice: int) -> None:
    from fuzz.run import run_target
    from fuzz.targets import TARGETS

    for name, target in TARGETS.items():
        n = inputs or (SHORT_DECODE_INPUTS if target.cost == "decode" else SHORT_FAST_INPUTS)
        with tempfile.TemporaryDirectory() as failures:
            result = run_target(name, n, seed=0, failures=Path(failures), nice=nice)
        result.pop("failures_saved", None)
        emit(result)


# --------------------------------------------------------------------------- declared sizes


def declared_size_file(sgi: bytes, side: int, tile: int | None = None, layer: int = 0) -> bytes:
    """``sgi`` (a real file) with layer ``layer`` (0-based) declaring ``side x side``.

    The header and the codestream's SIZ marker both say it (in a compact file
    the SIZ is in the shared main headers, recompressed).  ``tile`` also
    changes the SIZ's tile size (the tile-parts keep their indices).
    """
    import struct
    import zlib

    from sgi.codec import model
    from sgi.codec.container import Container

    c = Container.parse(sgi)
    header = dict(c.header)
    layers = [dict(e) for e in header["layers"]]
    layers[layer]["width"] = layers[layer]["height"] = side
    header["layers"] = layers
    sections = dict(c.sections)

    def patch(cs: bytearray) -> bytes:
        at = cs.index(b"\xff\x51")  # SIZ: marker, Lsiz, Rsiz, Xsiz, Ysiz, ...
        struct.pack_into(">II", cs, at + 6, side, side)
        if tile is not None:
            struct.pack_into(">II", cs, at + 22, tile, tile)  # after Xsiz, Ysiz, XOsiz, YOsiz
        return bytes(cs)

    if model.is_compact(c):
        heads = model._main_headers(c, c.header["layers"])
        heads[layer] = patch(bytearray(heads[layer]))
        sections["main_headers"] = zlib.compress(b"".join(h for h in heads if h), 9)
    else:
        sections[f"layer{layer + 1}"] = patch(bytearray(sections[f"layer{layer + 1}"]))
    return bytes(Container(header, sections, c.version))


#: (file, layer declared large, side, tile): the SGI file's first layer (its
#: composed image stays the top layer's 128 x 128), and the grid-only file's
#: top layer, whose image is the grid mesh written.
DECLARED_CASES = (
    [("sgi", 0, side, None) for side in (1024, 2048, 4096, 8192)]
    + [("sgi", 0, 8192, 128)]
    + [("grid_only", 2, side, None) for side in (1024, 2048)]
)


def check_declared_size(files: dict[str, Path]) -> None:
    from peak_rss import run_measured, sgi_command

    with tempfile.TemporaryDirectory() as scratch:
        for kind, layer, side, tile in DECLARED_CASES:
            path = Path(scratch) / f"declared-{kind}-{side}-{tile}.sgi"
            path.write_bytes(declared_size_file(files[kind].read_bytes(), side, tile, layer))
            rc, _, err, peak = run_measured(
                sgi_command("decode", path, "-o", Path(scratch) / f"out-{side}.ply")
            )
            emit(
                {
                    "check": "declared_size",
                    "file": kind,
                    "layer": layer + 1,
                    "side": side,
                    "tile": tile or "as encoded (32)",
                    "file_bytes": path.stat().st_size,
                    "exit": rc,
                    "message": err.strip().splitlines()[-1][:200] if err.strip() else "",
                    "peak_rss_mb": round(peak, 1),
                    "target_mb": 256,
                }
            )


# --------------------------------------------------------------------------- the client's memory

#: ``sgi encode`` of Spot with a 1024 x 1024 top layer (the largest ``--res``
#: allows), grid-only as it writes by default: about 52 kB.
BIG_ENCODE = ["--res", "256", "512", "1024", "--bpp", "0.4", "--tile-size", "64", "--quiet"]


def vm_peak_mb(pid: int) -> float:
    """The peak resident set of a live process so far (VmHWM, MB)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def check_client_memory(folder: Path, cache: Path) -> None:
    """``sgi-client`` with its renders on, fetching a 1024 x 1024 grid-only model.

    Peak RSS of the client and of its render child, each as its own process
    reports it in the summary (``getrusage``), their max, the whole tree's
    (a fresh process under :func:`peak_rss.run_measured`: the largest of the
    client and the child it reaped) and the server's; the file's size, and
    how the client ended.  Target: every process within 256 MB.
    """
    from peak_rss import run_measured
    from stream_helpers import SPOT

    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "spot-1024.sgi"
    subprocess.run(
        [sys.executable, "-m", "sgi.tools.cli", "encode", str(SPOT), "-o", str(path), *BIG_ENCODE],
        check=True,
        timeout=1800,
    )
    proc, server = start_server(folder, cache)
    try:
        with tempfile.TemporaryDirectory() as scratch:
            argv = client_argv(server, Path(scratch) / "out", 120.0, model="spot-1024")
            argv.remove("--no-render")
            rc, out, err, peak = run_measured(argv, timeout=600)
            summary = json.loads(out.strip().splitlines()[-1]) if out.strip() else {}
        server_peak = vm_peak_mb(proc.pid)
    finally:
        stop(proc)
    client_peak = summary.get("client_peak_rss_mb")
    worker_peak = summary.get("render_worker_peak_rss_mb")
    worker_peak = None if worker_peak is None else round(worker_peak, 1)
    peaks = [p for p in (client_peak, worker_peak) if p is not None]
    max_peak = max(peaks) if len(peaks) == 2 else None
    emit(
        {
            "check": "client_memory",
            "file_bytes": path.stat().st_size,
            "top_layer": "1024x1024",
            "render": True,
            "exit": rc,
            "status": summary.get("status"),
            "refinements": summary.get("refinements"),
            "message": err.strip().splitlines()[-1][:200] if err.strip() else "",
            "client_peak_rss_mb": client_peak,
            "render_worker_peak_rss_mb": worker_peak,
            "max_process_peak_rss_mb": max_peak,
            "tree_peak_rss_mb": round(peak, 1),
            "server_peak_rss_mb": round(server_peak, 1),
            "target_mb": 256,
            "met": max_peak is not None and max_peak <= 256 and server_peak <= 256,
        }
    )


# --------------------------------------------------------------------------- a real server


def start_server(models: Path, cache: Path, *extra: str) -> tuple[subprocess.Popen, tuple]:
    argv = [sys.executable, "-m", "sgi.server.cli", "--models", str(models), "--port", "0"]
    argv += ["--quiet", "--cache-dir", str(cache), *extra]
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    line = proc.stdout.readline()
    if not line:
        raise SystemExit("sgi-server exited before listening")
    host, port = json.loads(line)["listening"].rsplit(":", 1)
    return proc, (host, int(port))


def stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(2)
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def _drain(sock: socket.socket, seconds: float) -> list[bytes]:
    """Every datagram arriving on ``sock`` within ``seconds``."""
    out, end = [], time.monotonic() + seconds
    while (left := end - time.monotonic()) > 0:
        sock.settimeout(left)
        try:
            out.append(sock.recv(65536))
        except (TimeoutError, ConnectionRefusedError):
            continue
    return out


def _handshake(server, cid: int) -> tuple[socket.socket, bytes, list[bytes]]:
    """A socket that sent a padded REQUEST and its ECHO; the ECHO and what came back first."""
    from sgi.transport import wire

    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
    sock.connect(server)
    sock.send(bytes(wire.Request.padded(cid, "spot", 1200, 1200)))
    got = _drain(sock, 1.0)
    challenges = [p for p in map(wire.parse_datagram, got) if isinstance(p, wire.Challenge)]
    if not challenges:
        raise SystemExit("no challenge from the server")
    echo = bytes(wire.Echo(cid, challenges[0].cookie, "spot", 1200))
    sock.send(echo)
    return sock, echo, got


def check_amplification(models: Path, cache: Path) -> None:
    from sgi.transport import wire

    proc, server = start_server(models, cache, "--rate", "4Mbit")
    try:
        # Spoofed sources: a request each, never an echo.
        socks = []
        for _ in range(64):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.connect(server)
            s.setblocking(False)
            socks.append(s)
        sent = [0] * len(socks)
        for k, s in enumerate(socks):
            data = bytes(wire.Request.padded(10_000 + k, "spot", 1200, 1200))
            s.send(data)
            sent[k] += len(data)
        time.sleep(3.0)
        received = []
        for s in socks:
            total = 0
            with contextlib.suppress(BlockingIOError):
                while True:
                    total += len(s.recv(65536))
            received.append(total)
            s.close()
        ratios = [r / s for r, s in zip(received, sent, strict=True)]
        emit(
            {
                "check": "amplification",
                "case": "spoofed sources (a request each, never an echo)",
                "sources": len(socks),
                "bytes_in": sum(sent),
                "bytes_out": sum(received),
                "max_ratio": round(max(ratios), 3),
                "target": 3.0,
            }
        )
        # Replayed echo: a real handshake, the session closed, the echo sent again.
        sock, echo, _ = _handshake(server, 777)
        first = _drain(sock, 2.0)
        sock.send(bytes(wire.Close(777, wire.CloseReason.COMPLETE, "bench")))
        closing = _drain(sock, 1.5)
        replayed = 0
        for _ in range(10):
            sock.send(echo)
            replayed += len(echo)
            time.sleep(0.05)
        after = _drain(sock, 3.0)
        kinds = sorted({wire.PacketType(d[3]).name for d in after})
        emit(
            {
                "check": "amplification",
                "case": "10 replays of a captured ECHO after its session closed",
                "session_bytes": sum(map(len, first)),
                "close_answers": len(closing),
                "bytes_replayed": replayed,
                "bytes_out_after": sum(map(len, after)),
                "ratio": round(sum(map(len, after)) / replayed, 3),
                "answer_types": kinds,
                "target": 3.0,
            }
        )
        sock.close()
        # Replayed echo into a live session: does the manifest go out again?
        sock, echo, _ = _handshake(server, 778)
        first = _drain(sock, 1.0)
        replayed = 0
        for _ in range(10):
            sock.send(echo)
            replayed += len(echo)
        after = _drain(sock, 1.0)
        manifest_before = [d for d in first if d[3] == wire.PacketType.MANIFEST]
        manifest_after = [d for d in after if d[3] == wire.PacketType.MANIFEST]
        emit(
            {
                "check": "amplification",
                "case": "10 replays of a live session's ECHO",
                "manifest_datagrams_before": len(manifest_before),
                "manifest_datagrams_after_replays": len(manifest_after),
                "bytes_replayed": replayed,
                "manifest_bytes_after": sum(map(len, manifest_after)),
                "ratio": round(sum(map(len, manifest_after)) / replayed, 3),
                "target": 3.0,
            }
        )
        sock.close()
    finally:
        stop(proc)


def check_sessions_per_address(models: Path, cache: Path, sockets: int = 16) -> None:
    from sgi.transport import wire

    proc, server = start_server(models, cache, "--rate", "200kbit")
    try:
        socks = []
        for k in range(sockets):  # every handshake at once: the sessions overlap
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.connect(server)
            sock.send(bytes(wire.Request.padded(50_000 + k, "spot", 1200, 1200)))
            socks.append(sock)
        time.sleep(0.5)
        for k, sock in enumerate(socks):
            got = _drain(sock, 0.05)
            cookie = next(p.cookie for p in map(wire.parse_datagram, got) if p.TYPE == 2)
            sock.send(bytes(wire.Echo(50_000 + k, cookie, "spot", 1200)))
        time.sleep(0.5)
        held = refused = other = 0
        for sock in socks:
            kinds = {d[3] for d in _drain(sock, 0.05)}
            if kinds & {wire.PacketType.MANIFEST, wire.PacketType.DATA}:
                held += 1
            elif wire.PacketType.ERROR in kinds:
                refused += 1
            else:
                other += 1
        emit(
            {
                "check": "sessions_per_address",
                "address": server[0],
                "tried_at_once": sockets,
                "held": held,
                "refused_busy": refused,
                "no_answer": other,
                "target": 4,
            }
        )
        for sock in socks:
            sock.close()
    finally:
        stop(proc)


# --------------------------------------------------------------------------- the loss sampler


def exact_loss_fraction_moments(channel, n: int) -> tuple[float, float]:
    """Mean and variance of the lost fraction of ``n`` packets from the stationary start.

    With ``lam = 1 - p - r`` and ``v = Var_S(l_S)`` (the variance of the
    state's loss probability under the stationary law), the loss indicators
    have ``Var L = P (1 - P)`` and ``Cov(L_0, L_j) = v lam^j``, so
    ``Var(sum L) = n P (1 - P) + 2 v sum_{j=1}^{n-1} (n - j) lam^j``.
    """
    pi, ell = channel.stationary, channel.loss_probabilities
    loss = channel.loss_rate
    lam = 1.0 - channel.p - channel.r
    v = float(pi @ ell**2) - loss**2
    j = np.arange(1, n)
    var_sum = n * loss * (1 - loss) + 2 * v * float(np.sum((n - j) * lam**j))
    return loss, var_sum / n**2


async def _proxy_run(seed: int, packets: int, loss: float, burst: float) -> int:
    """Datagrams of ``packets`` sent through a fresh seeded proxy that arrive at a sink."""
    from sgi.netem.proxy import LossyProxy
    from sgi.transport.forwarding import ForwardingConfig, LinkModel

    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
    sink.bind(("127.0.0.1", 0))
    sink.setblocking(False)

    def drain() -> int:
        n = 0
        with contextlib.suppress(BlockingIOError):
            while True:
                sink.recv(2048)
                n += 1
        return n

    from sgi.transport.channel import GilbertElliott

    lossy = LinkModel(channel=GilbertElliott.from_loss_and_burst(loss, burst))
    config = ForwardingConfig(to_server=lossy, to_client=LinkModel(), seed=seed)
    proxy = LossyProxy(config, ("127.0.0.1", 0), sink.getsockname())
    await proxy.start()
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sender.connect(proxy.listen_address)
    got = 0
    try:
        for i in range(packets):
            sender.send(i.to_bytes(4, "big") + bytes(60))
            if i % 20 == 19:
                await asyncio.sleep(0.002)
                got += drain()
        await asyncio.sleep(0.2)
        got += drain()
        report = proxy.report()
    finally:
        sender.close()
        await proxy.close()
        sink.close()
    return got, report


def check_loss(runs: int = 100, packets: int = 400, loss: float = 0.10, burst: float = 2.0) -> None:
    from sgi.transport.channel import GilbertElliott
    from sgi.transport.forwarding import TO_SERVER

    channel = GilbertElliott.from_loss_and_burst(loss, burst)
    mean, var = exact_loss_fraction_moments(channel, packets)

    async def all_runs():
        return [await _proxy_run(seed, packets, loss, burst) for seed in range(runs)]

    results = asyncio.run(all_runs())
    realized = np.array([1 - got / packets for got, _ in results])
    # The proxy's own count of channel drops: the sampler alone, without the sockets.
    sampled = np.array([r[TO_SERVER]["lost"] / packets for _, r in results])
    m, s2 = float(realized.mean()), float(realized.var(ddof=1))
    emit(
        {
            "check": "loss",
            "runs": runs,
            "packets": packets,
            "nominal_loss": loss,
            "mean_burst": burst,
            "realized_mean": round(m, 5),
            "exact_mean": round(mean, 5),
            "mean_z": round((m - mean) / np.sqrt(var / runs), 2),
            "realized_variance": round(s2, 7),
            "exact_variance": round(var, 7),
            # (runs - 1) s^2 / var ~ chi^2(runs - 1) for a near-normal fraction: 95 % band.
            "variance_ratio": round(s2 / var, 3),
            "variance_ratio_95": [round(v / (runs - 1), 3) for v in _chi2_band(runs - 1)],
            "sampler_drops_mean": round(float(sampled.mean()), 5),
            "socket_losses": int(round((realized - sampled).sum() * packets)),
            "realized_min": round(float(realized.min()), 4),
            "realized_max": round(float(realized.max()), 4),
            "quantiles_5_50_95": [
                round(float(q), 4) for q in np.quantile(realized, [0.05, 0.5, 0.95])
            ],
        }
    )


def _chi2_band(dof: int) -> tuple[float, float]:
    from scipy.stats import chi2

    return float(chi2.ppf(0.025, dof)), float(chi2.ppf(0.975, dof))


# --------------------------------------------------------------------------- soak


def check_soak(
    models: Path, cache: Path, sgi_path: Path, minutes: float, at_once: int = SOAK_AT_ONCE
) -> None:
    from bench.stream import _drive
    from sgi.codec.container import read_container
    from sgi.transport.session.client import ClientSession
    from sgi.transport.streaming import StreamableModel

    truth = [u.data for u in StreamableModel.from_container("spot", read_container(sgi_path)).units]
    proc, server = start_server(
        models, cache, "--rate", "2Mbit", "--max-sessions-per-host", "100000"
    )
    netem = subprocess.Popen(
        [sys.executable, "-m", "sgi.netem.cli", "--listen", "127.0.0.1:0"]
        + ["--upstream", f"{server[0]}:{server[1]}", "--loss", "0.05", "--burst", "2"]
        + ["--idle-timeout", f"{SOAK_PROXY_IDLE:g}s", "--max-flows", str(SOAK_PROXY_FLOWS)],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    try:
        first = json.loads(netem.stdout.readline())
        host, port = first["listen"].rsplit(":", 1)
        via = (host, int(port))
        counts = {"started": 0, "complete": 0, "right_model": 0, "failed": 0}
        reasons: dict[str, int] = {}
        samples: list[tuple[float, float]] = []
        failed: list[dict] = []
        lags: list[float] = []
        t0 = time.monotonic()
        loop_t0 = 0.0

        async def one():
            loop = asyncio.get_running_loop()
            counts["started"] += 1
            begun = loop.time()
            s = await _drive(ClientSession("spot", begun, deadline=60.0), via)
            if s.complete:
                counts["complete"] += 1
                counts["right_model"] += all(s.units.get(i) == data for i, data in enumerate(truth))
            else:
                counts["failed"] += 1
                reason = str(s.close_reason)[:60]
                reasons[reason] = reasons.get(reason, 0) + 1
                if len(failed) < 20:
                    # What the failed session saw, to tell overload from a protocol fault.
                    failed.append(
                        {
                            "reason": reason,
                            "at_s": round(begun - loop_t0, 1),
                            "seconds": round(loop.time() - begun, 2),
                            "rtt": None if s.rtt is None else round(s.rtt, 3),
                            "manifest": s.manifest is not None,
                            "units": len(s.units),
                            "resumes": s.resumes,
                            "unreachable": s.unreachable,
                            "dropped": s.dropped,
                            **s.counters(),
                        }
                    )

        async def run():
            nonlocal loop_t0
            loop_t0 = asyncio.get_running_loop().time()
            end = t0 + minutes * 60.0

            async def lane():
                while counts["started"] < SOAK_SESSIONS or time.monotonic() < end:
                    await one()

            async def sampler():
                while not lanes.done():
                    samples.append((time.monotonic() - t0, rss_mb(proc.pid)))
                    await asyncio.sleep(2.0)

            async def lag_meter():
                # How late the clients' own event loop wakes: a starved loop
                # reads nothing and lets every retransmission timer run out.
                while not lanes.done():
                    before = time.monotonic()
                    await asyncio.sleep(0.1)
                    lags.append(time.monotonic() - before - 0.1)

            lanes = asyncio.gather(*(lane() for _ in range(at_once)))
            await asyncio.gather(lanes, sampler(), lag_meter())

        asyncio.run(run())
        end_rss = rss_mb(proc.pid)
        server_drops = udp_drops(server[1])
        netem_stats = _final_stats(netem)
        elapsed = time.monotonic() - t0
        # The first minute's figure; in a shorter soak, half-way.
        mark = min(60.0, elapsed / 2)
        reference = (
            next(s for s in samples if s[0] >= mark) if samples[-1][0] >= mark else samples[-1]
        )
        emit(
            {
                "check": "soak",
                "minutes": round(elapsed / 60, 2),
                "loss": 0.05,
                **counts,
                "failure_reasons": reasons,
                "failed_sessions": failed,
                "lanes": at_once,
                "client_loop_lag_s": {
                    "p50": round(float(np.quantile(lags, 0.5)), 3) if lags else None,
                    "p95": round(float(np.quantile(lags, 0.95)), 3) if lags else None,
                    "max": round(max(lags), 3) if lags else None,
                },
                "server_socket_drops": server_drops,
                "netem": netem_stats,
                "rss_reference_at_s": round(reference[0], 1),
                "rss_reference_mb": round(reference[1], 1),
                "rss_end_mb": round(end_rss, 1),
                "rss_growth": round(end_rss / reference[1] - 1, 4),
                "target_growth": 0.10,
            }
        )
    finally:
        stop(netem)
        stop(proc)


# --------------------------------------------------------------------------- the 0-90 % loss sweep

#: Nominal loss rates of the client sweep (independent losses, both directions).
SWEEP_LOSSES = tuple(round(0.1 * i, 1) for i in range(10))


def start_netem(upstream: tuple, loss: float, seed: int = 1, *extra: str):
    """A real ``sgi-netem`` in front of ``upstream``; ``(process, (host, port))``."""
    argv = [sys.executable, "-m", "sgi.netem.cli", "--listen", "127.0.0.1:0"]
    argv += ["--upstream", f"{upstream[0]}:{upstream[1]}", "--loss", str(loss)]
    argv += ["--seed", str(seed), *extra]
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    first = json.loads(proc.stdout.readline())
    host, port = first["listen"].rsplit(":", 1)
    return proc, (host, int(port))


def client_argv(server: tuple, out: Path, deadline: float, model: str = "spot") -> list[str]:
    """``sgi-client`` as a user runs it, without renders."""
    return [sys.executable, "-m", "sgi.client.cli", "--server", f"{server[0]}:{server[1]}"] + [
        "--model",
        model,
        "--out",
        str(out),
        "--deadline",
        f"{deadline}s",
        "--no-render",
        "--quiet",
    ]


def client_run_problems(rc: int, stdout: str, stderr: str, out: Path) -> tuple[dict | None, list]:
    """The summary of one ``sgi-client`` run and every way it fails to tell the truth.

    A run must not crash (no traceback, exit 0 or 1), must print its summary,
    and the summary, the exit status and the files must agree: a final mesh
    and exit 0 exactly when something decoded, ``complete`` exactly when
    every unit came, unit fates that add up, and a final refinement made of
    every unit received (the best decode the client could make).
    """
    problems = []
    if "Traceback" in stderr:
        problems.append("traceback: " + stderr.strip().splitlines()[-1][:120])
    if rc not in (0, 1):
        problems.append(f"exit {rc}")
    lines = stdout.strip().splitlines()
    try:
        summary = json.loads(lines[-1]) if lines else None
    except json.JSONDecodeError:
        summary = None
    if not isinstance(summary, dict):
        return None, [*problems, "no summary on stdout"]
    decoded = summary.get("final_mesh") is not None
    if decoded != (rc == 0):
        problems.append(f"exit {rc} with final_mesh {summary.get('final_mesh')}")
    status = summary.get("status")
    if status != ("error" if not decoded else "complete" if summary["complete"] else "partial"):
        problems.append(f"status {status} (complete {summary['complete']}, decoded {decoded})")
    total, got = summary["units_total"], summary["units_received"]
    if summary["complete"] != (total > 0 and got == total):
        problems.append(f"complete {summary['complete']} with {got} of {total} units")
    fates = [summary.get(k, 0) for k in ("units_direct", "units_by_fec")]
    rest = [summary.get(k, 0) for k in ("units_concealed", "units_missing")]
    if sum(fates) != got or sum(fates) + sum(rest) != total:
        problems.append(f"unit fates {fates + rest} do not add up to {got} of {total}")
    if rc == 1:
        last = stderr.strip().splitlines()[-1] if stderr.strip() else ""
        if not last.startswith("sgi-client: error: "):
            problems.append(f"exit 1 without a one-line reason: {last[:80]!r}")
    if decoded:
        on_disk = out / "summary.json"
        if not on_disk.exists() or json.loads(on_disk.read_text()) != summary:
            problems.append("summary.json differs from the printed summary")
        if not (out / summary["final_mesh"]).exists():
            problems.append("the final mesh is not on disk")
        records = [json.loads(x) for x in (out / "progress.jsonl").read_text().splitlines()]
        final = records[-1] if records else {}
        if not final.get("final") or final.get("units_received") != got:
            problems.append(
                f"the last refinement (final {final.get('final')}, "
                f"{final.get('units_received')} units) is not made of all {got} units"
            )
        if final.get("layers_complete") != summary["layers_complete"]:
            problems.append("the last refinement's layers differ from the summary's")
    return summary, problems


def check_loss_sweep(models: Path, cache: Path, deadline: float = 10.0) -> None:
    """``sgi-server`` -> ``sgi-netem`` at 0 .. 90 % -> ``sgi-client``: one line per loss rate."""
    proc, server = start_server(models, cache)
    try:
        for loss in SWEEP_LOSSES:
            netem, via = start_netem(server, loss, seed=int(loss * 100) + 1)
            try:
                with tempfile.TemporaryDirectory() as scratch:
                    out = Path(scratch) / "out"
                    t0 = time.monotonic()
                    run = subprocess.run(
                        client_argv(via, out, deadline),
                        capture_output=True,
                        text=True,
                        timeout=deadline + 120,
                    )
                    seconds = time.monotonic() - t0
                    summary, problems = client_run_problems(
                        run.returncode, run.stdout, run.stderr, out
                    )
            finally:
                stop(netem)
            s = summary or {}
            emit(
                {
                    "check": "loss_sweep",
                    "loss": loss,
                    "exit": run.returncode,
                    "status": s.get("status"),
                    "end": s.get("end"),
                    "layers_complete": s.get("layers_complete"),
                    "layers_total": s.get("layers_total"),
                    "units_received": s.get("units_received"),
                    "units_total": s.get("units_total"),
                    **{k: s.get(k) for k in ("units_by_fec", "units_concealed", "units_missing")},
                    "packets_received": s.get("packets_received"),
                    "packets_lost": s.get("packets_lost"),
                    "seconds": round(seconds, 2),
                    "message": run.stderr.strip().splitlines()[-1][:160]
                    if run.stderr.strip()
                    else "",
                    "truthful": not problems,
                    "problems": problems,
                }
            )
    finally:
        stop(proc)


# ------------------------------------------------------------------ first preview under a flood

#: The flood: one process, 64 sockets, as fast as it can, a mix of padded
#: REQUESTs under fresh connection ids, ECHOs with forged cookies and junk.
FLOOD_SCRIPT = """
import os, socket, sys, time
from sgi.transport import wire
host, port = sys.argv[1], int(sys.argv[2])
socks = []
for _ in range(64):
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.connect((host, port)); s.setblocking(False); socks.append(s)
request = bytes(wire.Request.padded(1, "spot", 1200, 1200))
echo = bytes(wire.Echo(2, bytes(16), "spot", 1200))
junk = os.urandom(1200)
sent, i, t0 = 0, 0, time.monotonic()
while True:
    s = socks[i % 64]
    data = (request, echo, junk)[i % 3]
    if i % 3 == 0:
        data = bytes(wire.Request.padded(i, "spot", 1200, 1200))
    try:
        s.send(data); sent += 1
    except OSError:
        pass
    i += 1
    if i % 20000 == 0:
        print(sent, time.monotonic() - t0, flush=True)
"""
#: Seconds of flood alone over which the server's CPU per flood datagram is measured.
FLOOD_CPU_WINDOW = 3.0


def flood_cpus() -> tuple[set[int], set[int]] | None:
    """``(served, flood)``: the cores of the server and its clients, and the flood's.

    A flood comes from other machines: on one host its sender would take a
    core from the client it slows, which no server can help.  With two cores
    or more the flood gets its own (the last) and the rest serve; None on
    one core (nothing pinned).
    """
    cores = sorted(os.sched_getaffinity(0))
    return (set(cores[:-1]), {cores[-1]}) if len(cores) >= 2 else None


def _pinned(cores: set[int] | None):
    return None if cores is None else (lambda: os.sched_setaffinity(0, cores))


def _start_flood(target: tuple, cores: set[int] | None = None) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-c", FLOOD_SCRIPT, target[0], str(target[1])],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
        preexec_fn=_pinned(cores),
    )


def _flood_count(flood: subprocess.Popen) -> tuple[int, float]:
    """The flood's next progress line: datagrams sent so far, seconds since it started."""
    sent, seconds = (flood.stdout.readline() or "0 nan").split()
    return int(sent), float(seconds)


def cpu_seconds(pid: int) -> float:
    """User and system CPU time of ``pid`` so far (seconds, from /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _server_cost(proc: subprocess.Popen, port: int, flood: subprocess.Popen) -> dict:
    """The server's CPU per flood datagram it received, over the flood's next few seconds."""
    sent0, t0 = _flood_count(flood)
    cpu0, drops0 = cpu_seconds(proc.pid), udp_drops(port) or 0
    sent1, t1 = sent0, t0
    while t1 - t0 < FLOOD_CPU_WINDOW:
        sent1, t1 = _flood_count(flood)
    cpu1, drops1 = cpu_seconds(proc.pid), udp_drops(port) or 0
    received = max(sent1 - sent0 - (drops1 - drops0), 1)
    return {
        "flood_datagrams_per_s": round((sent1 - sent0) / (t1 - t0)),
        "server_cpu_fraction": round((cpu1 - cpu0) / (t1 - t0), 3),
        "server_us_per_flood_datagram": round(1e6 * (cpu1 - cpu0) / received, 2),
        "kernel_drop_fraction": round((drops1 - drops0) / max(sent1 - sent0, 1), 4),
    }


def _first_preview(server: tuple, runs: int, deadline: float = 30.0, cores=None) -> list:
    """Each run's time to the first preview (seconds), or how it ended when it had none."""
    times = []
    for _ in range(runs):
        with tempfile.TemporaryDirectory() as scratch:
            out = Path(scratch) / "out"
            run = subprocess.run(
                client_argv(server, out, deadline),
                capture_output=True,
                text=True,
                timeout=300,
                preexec_fn=_pinned(cores),
            )
            lines = run.stdout.strip().splitlines()
            summary = json.loads(lines[-1]) if lines else {}
            first = summary.get("time_to_first_preview")
            ended = summary.get("end") or (run.stderr.strip().splitlines() or ["?"])[-1][:120]
            times.append(first if first is not None else f"exit {run.returncode}: {ended}")
    return times


def check_flood(models: Path, cache: Path, runs: int = 5) -> None:
    """Time to the first preview of a real client: without, beside a decoy, during a flood.

    The flood runs on a core of its own, the server and its clients on the
    others (:func:`flood_cpus`).  The decoy is the same flood process sent
    to a socket nobody reads: what the flood costs the client with no work
    for the server (the kernel's, the other processes' on the machine).  The
    three kinds of run take turns, ``runs`` rounds, so that a machine whose
    load drifts (other work on it) weighs on each alike.
    """
    pins = flood_cpus()
    served, flooding = pins if pins is not None else (None, None)
    proc, server = start_server(models, cache)
    if served is not None:
        os.sched_setaffinity(proc.pid, served)  # before its worker threads start
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    quiet, beside_decoy, flooded, rates = [], [], [], {"decoy": [], "flood": []}
    sender = None
    try:
        sender = _start_flood(server, flooding)
        cost = _server_cost(proc, server[1], sender)
        sender.kill()
        sender.wait()
        for _ in range(runs):
            quiet += _first_preview(server, 1, cores=served)
            for kind, target, times in (
                ("decoy", sink.getsockname(), beside_decoy),
                ("flood", server, flooded),
            ):
                sender = _start_flood(target, flooding)
                sent0, t0 = _flood_count(sender)
                times += _first_preview(server, 1, cores=served)
                sender.kill()
                # Its last progress line (the ones before it wait unread in the pipe).
                last = (sender.communicate()[0].strip().splitlines() or [f"{sent0} {t0}"])[-1]
                sent1, t1 = int(last.split()[0]), float(last.split()[1])
                rates[kind].append((sent1 - sent0) / max(t1 - t0, 1e-9))
        alive = proc.poll() is None
    finally:
        if sender is not None and sender.poll() is None:
            sender.kill()
            sender.wait()
        sink.close()
        stop(proc)
    cost["flood_datagrams_per_s"] = round(float(np.median(rates["flood"])))
    decoy_rate = round(float(np.median(rates["decoy"])))

    def median(xs):
        xs = [x for x in xs if isinstance(x, float)]
        return float(np.median(xs)) if xs else None

    q, d, f = median(quiet), median(beside_decoy), median(flooded)
    emit(
        {
            "check": "flood_first_preview",
            "runs": runs,
            "without_s": quiet,
            "beside_decoy_s": beside_decoy,
            "with_s": flooded,
            "median_without_s": q,
            "median_beside_decoy_s": d,
            "median_with_s": f,
            "ratio": None if q is None or f is None else round(f / q, 2),
            "ratio_over_decoy": None if d is None or f is None else round(f / d, 2),
            "decoy_datagrams_per_s": decoy_rate,
            **cost,
            "server_alive": alive,
            "cores_served_flood": None if pins is None else [sorted(c) for c in pins],
            "target_ratio": 2.0,
        }
    )


# --------------------------------------------------------------------------- kill -9 orphans

#: Seconds a child may outlive its parent's SIGKILL (the target: a few).
ORPHAN_GRACE = 5.0


def descendants(pid: int) -> dict[int, str]:
    """Every live descendant of ``pid``: ``{pid: command line}`` (from /proc)."""
    found: dict[int, str] = {}
    todo = [pid]
    while todo:
        parent = todo.pop()
        for task in Path(f"/proc/{parent}/task").glob("*"):
            try:
                children = (task / "children").read_text().split()
            except OSError:
                continue
            for child in map(int, children):
                if child not in found:
                    found[child] = _cmdline(child)
                    todo.append(child)
    return found


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode().strip()
    except OSError:
        return ""


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state != "Z"  # a zombie has ended (its new parent reaps it)


def orphans_after_kill(
    parent: subprocess.Popen, wait_for, timeout: float = 120.0, grace: float = ORPHAN_GRACE
) -> dict:
    """Wait until ``wait_for(descendants)`` holds, SIGKILL ``parent``, watch its children.

    Returns ``{"children": n, "alive_after_s": seconds until the last child
    ended (None if one outlived the grace), "survivors": [command lines]}``;
    the survivors are then killed, so nothing is left behind.
    """
    end = time.monotonic() + timeout
    children: dict[int, str] = {}
    while time.monotonic() < end and parent.poll() is None:
        children = descendants(parent.pid)
        if wait_for(children):
            break
        time.sleep(0.1)
    else:
        parent.kill()
        parent.wait()
        for pid in descendants(parent.pid):
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, 9)
        raise RuntimeError(f"the children never came: {sorted(children.values())}")
    parent.kill()
    killed = time.monotonic()
    parent.wait()
    gone_at = None
    while time.monotonic() - killed < grace:
        if not any(_alive(pid) for pid in children):
            gone_at = time.monotonic() - killed
            break
        time.sleep(0.05)
    survivors = [cmd for pid, cmd in children.items() if _alive(pid)]
    for pid in children:
        with contextlib.suppress(ProcessLookupError):
            if _alive(pid):
                os.kill(pid, 9)
    return {
        "children": len(children),
        "alive_after_s": None if gone_at is None else round(gone_at, 2),
        "survivors": survivors,
    }


def _has(*modules: str):
    return lambda children: all(any(m in cmd for cmd in children.values()) for m in modules)


def check_orphans(models: Path, cache: Path) -> None:
    """kill -9 of each parent that starts children; one line each."""
    import shutil

    py = sys.executable
    cases = {
        # The tool's children (sgi demo, sgi sweep) start through sgi.tools.launch.
        "launch_child": (
            [
                py,
                "-c",
                "import sys, time; from sgi.tools import launch; launch._spawn("
                "[sys.executable, '-c', 'import time; time.sleep(120)'], None, None); "
                "time.sleep(120)",
            ],
            _has("time.sleep(120)"),
        ),
    }
    meshes = Path(tempfile.mkdtemp(prefix="orphans-"))
    shutil.copy(REPO / "common" / "data" / "spot.ply", meshes / "spot.ply")
    empty = Path(tempfile.mkdtemp(prefix="orphans-cache-"))
    cases["server_encode"] = (
        [py, "-m", "sgi.server.cli", "--models", str(meshes), "--port", "0"]
        + ["--cache-dir", str(empty), "--quiet"],
        _has("sgi.tools.cli encode"),
    )
    cases["server_workers"] = (
        [py, "-m", "sgi.server.cli", "--models", str(models), "--port", "0"]
        + ["--cache-dir", str(cache), "--quiet", "--workers", "2"],
        lambda c: sum("sgi.server.cli" in cmd for cmd in c.values()) >= 2,
    )
    demo_out = Path(tempfile.mkdtemp(prefix="orphans-demo-"))
    cases["demo"] = (
        [py, "-m", "sgi.tools.cli", "demo", "--out", str(demo_out / "run"), "--no-preview"],
        _has("sgi.server.cli", "sgi.netem.cli", "sgi.client.cli"),
    )
    try:
        for name, (argv, ready) in cases.items():
            parent = subprocess.Popen(
                argv,
                stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
                start_new_session=True,
            )
            try:
                result = orphans_after_kill(parent, ready, timeout=600.0)
            except RuntimeError as exc:
                result = {"children": 0, "alive_after_s": None, "survivors": [], "error": str(exc)}
            emit({"check": "orphans", "parent": name, **result, "target_s": ORPHAN_GRACE})
    finally:
        for folder in (meshes, empty, demo_out):
            shutil.rmtree(folder, ignore_errors=True)


def udp_drops(port: int) -> int | None:
    """Datagrams the kernel dropped at the UDP sockets bound to ``port`` (full buffers)."""
    total, found = 0, False
    for table in ("/proc/net/udp", "/proc/net/udp6"):
        with contextlib.suppress(OSError):
            for line in Path(table).read_text().splitlines()[1:]:
                fields = line.split()
                if int(fields[1].rsplit(":", 1)[1], 16) == port:
                    total, found = total + int(fields[-1]), True
    return total if found else None


def _final_stats(netem: subprocess.Popen) -> dict | None:
    """The proxy's statistics line on exit (SIGINT), its overflow and refused counts among them."""
    netem.send_signal(2)
    try:
        out, _ = netem.communicate(timeout=20)
    except subprocess.TimeoutExpired:
        return None
    lines = [json.loads(x) for x in out.splitlines() if x.startswith("{")]
    return lines[-1] if lines else None


# --------------------------------------------------------------------------- main


def encode_spot(folder: Path) -> Path:
    from stream_helpers import encode_spot as encode

    return encode(folder)


def encode_spot_grid_only(folder: Path) -> Path:
    """The same layers as :func:`encode_spot`, written as ``sgi encode`` does by default.

    A grid-only compact file (it decodes to its top layer's grid mesh).
    """
    from stream_helpers import SPOT, SPOT_ENCODE

    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "spot-grid.sgi"
    argv = [a for a in SPOT_ENCODE if a not in ("--connectivity", "raw")]
    subprocess.run(
        [sys.executable, "-m", "sgi.tools.cli", "encode", str(SPOT), "-o", str(path), *argv],
        check=True,
        timeout=600,
    )
    return path


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--inputs", type=int, help="inputs per fuzz target (default: short)")
    parser.add_argument("--soak-minutes", type=float, default=1.0)
    parser.add_argument(
        "--soak-lanes", type=int, default=SOAK_AT_ONCE, help="soak sessions at once (50)"
    )
    parser.add_argument("--only", nargs="+", choices=CHECKS, help="run only these checks")
    parser.add_argument("--nice", type=int, default=0, help="niceness of the fuzz workers")
    args = parser.parse_args(argv)
    checks = args.only or CHECKS
    with tempfile.TemporaryDirectory(prefix="bench-reliability-") as scratch:
        scratch = Path(scratch)
        models, cache = scratch / "models", scratch / "cache"
        models.mkdir()
        cache.mkdir()
        sgi_path = None
        if set(checks) - {"fuzz", "loss"}:
            sgi_path = encode_spot(models)
        if "fuzz" in checks:
            check_fuzz(args.inputs, args.nice)
        if "declared_size" in checks:
            grid = encode_spot_grid_only(scratch / "grid-only")
            check_declared_size({"sgi": sgi_path, "grid_only": grid})
        if "client_memory" in checks:
            check_client_memory(scratch / "big", cache)
        if "amplification" in checks:
            check_amplification(models, cache)
        if "sessions_per_address" in checks:
            check_sessions_per_address(models, cache)
        if "loss" in checks:
            check_loss()
        if "loss_sweep" in checks:
            check_loss_sweep(models, cache)
        if "flood" in checks:
            check_flood(models, cache)
        if "orphans" in checks:
            check_orphans(models, cache)
        if "soak" in checks:
            check_soak(models, cache, sgi_path, args.soak_minutes, args.soak_lanes)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
