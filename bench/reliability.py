"""Reliability and security of the stream (issue 15): one JSON line per check.

    python -m bench.reliability [--inputs N] [--soak-minutes M] [--only CHECK ...]

Checks, each against a real component:

* ``fuzz`` -- one line per fuzz target (:mod:`tests.fuzz`): inputs tried,
  crashes, hangs, over-memory inputs, peak RSS of the worker processes.  By
  default a short run (2000 inputs a parser target, 30 a decode target);
  ``--inputs N`` runs N on every target.  Targets: 0 crashes, 0 hangs, no
  input of <= 64 KB above 256 MB.
* ``declared_size`` -- a Spot ``.sgi`` (< 64 KB) whose layer 1 header and
  SIZ marker both declare an S x S image (S = 1024 .. 8192), decoded by
  ``sgi decode`` in a fresh process: exit status, its one line, peak RSS.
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

CHECKS = ("fuzz", "declared_size", "amplification", "sessions_per_address", "loss", "soak")
SHORT_FAST_INPUTS = 2000
SHORT_DECODE_INPUTS = 30
QUANTILES = (0.05, 0.5, 0.95)
#: The soak: at least this many sessions, this many at a time, for --soak-minutes.
SOAK_SESSIONS = 200
SOAK_AT_ONCE = 50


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


def declared_size_file(sgi: bytes, side: int, tile: int | None = None) -> bytes:
    """``sgi`` (a real file) with layer 1 declaring ``side x side`` in its header and its SIZ.

    ``tile`` also changes the SIZ's tile size (the tile-parts keep their indices).
    """
    import struct

    from sgi.codec.container import Container

    c = Container.parse(sgi)
    header = dict(c.header)
    layers = [dict(e) for e in header["layers"]]
    layers[0]["width"] = layers[0]["height"] = side
    header["layers"] = layers
    sections = dict(c.sections)
    cs = bytearray(sections["layer1"])
    at = cs.index(b"\xff\x51")  # SIZ: marker, Lsiz, Rsiz, Xsiz, Ysiz, ...
    struct.pack_into(">II", cs, at + 6, side, side)
    if tile is not None:
        struct.pack_into(">II", cs, at + 22, tile, tile)  # after Xsiz, Ysiz, XOsiz, YOsiz
    sections["layer1"] = bytes(cs)
    return bytes(Container(header, sections, c.version))


def check_declared_size(sgi_path: Path) -> None:
    from peak_rss import run_measured, sgi_command

    sgi = sgi_path.read_bytes()
    with tempfile.TemporaryDirectory() as scratch:
        for side, tile in ((1024, None), (2048, None), (4096, None), (8192, None), (8192, 128)):
            path = Path(scratch) / f"declared-{side}-{tile}.sgi"
            path.write_bytes(declared_size_file(sgi, side, tile))
            rc, _, err, peak = run_measured(
                sgi_command("decode", path, "-o", Path(scratch) / f"out-{side}.ply")
            )
            emit(
                {
                    "check": "declared_size",
                    "side": side,
                    "tile": tile or "as encoded (32)",
                    "file_bytes": path.stat().st_size,
                    "exit": rc,
                    "message": err.strip().splitlines()[-1][:200] if err.strip() else "",
                    "peak_rss_mb": round(peak, 1),
                    "target_mb": 256,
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


def check_soak(models: Path, cache: Path, sgi_path: Path, minutes: float) -> None:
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
        + ["--upstream", f"{server[0]}:{server[1]}", "--loss", "0.05", "--burst", "2"],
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
        t0 = time.monotonic()

        async def one():
            loop = asyncio.get_running_loop()
            counts["started"] += 1
            s = await _drive(ClientSession("spot", loop.time(), deadline=60.0), via)
            if s.complete:
                counts["complete"] += 1
                counts["right_model"] += all(s.units.get(i) == data for i, data in enumerate(truth))
            else:
                counts["failed"] += 1
                reason = str(s.close_reason)[:60]
                reasons[reason] = reasons.get(reason, 0) + 1

        async def run():
            end = t0 + minutes * 60.0

            async def lane():
                while counts["started"] < SOAK_SESSIONS or time.monotonic() < end:
                    await one()

            async def sampler():
                while not lanes.done():
                    samples.append((time.monotonic() - t0, rss_mb(proc.pid)))
                    await asyncio.sleep(2.0)

            lanes = asyncio.gather(*(lane() for _ in range(SOAK_AT_ONCE)))
            await asyncio.gather(lanes, sampler())

        asyncio.run(run())
        end_rss = rss_mb(proc.pid)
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


# --------------------------------------------------------------------------- main


def encode_spot(folder: Path) -> Path:
    from stream_helpers import encode_spot as encode

    return encode(folder)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--inputs", type=int, help="inputs per fuzz target (default: short)")
    parser.add_argument("--soak-minutes", type=float, default=1.0)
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
            check_declared_size(sgi_path)
        if "amplification" in checks:
            check_amplification(models, cache)
        if "sessions_per_address" in checks:
            check_sessions_per_address(models, cache)
        if "loss" in checks:
            check_loss()
        if "soak" in checks:
            check_soak(models, cache, sgi_path, args.soak_minutes)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
