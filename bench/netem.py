"""The lossy proxy's forwarding rate against a bare asyncio-dgram relay, in one run.

    python -m bench.netem [--seconds 3] [--size 1200]

Each subject runs as a child process between a sender (this process, sending
``--size``-byte datagrams as fast as it can, open loop) and a sink socket
nobody reads (the kernel drops what overflows it, so the subject's sends
always succeed).  A subject prints its running count of datagrams received
every 0.25 s; the rate is the count's growth over the saturated window, so
neither start-up nor the backlog drained at exit counts.

* ``bare relay``: asyncio-dgram receive then send, no decisions (the baseline);
* ``sgi-netem`` lossless, with ``--loss 0.05 --burst 2``, with ``--rate``
  (every datagram through the token bucket) and with ``--delay 1ms`` (every
  datagram through the delay line).

The subjects take turns for ``--rounds`` rounds and each keeps its median
(the machine may be shared).  Prints one JSON object: per subject the
datagrams per second and the subject's CPU time per datagram (user + system,
from /proc; steadier than the rate when other work shares the cores), each
sgi-netem configuration also relative to the bare relay.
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
import threading
import time

import asyncio_dgram
import numpy as np

INTERVAL = 0.25


async def _bare_relay(listen: tuple[str, int], upstream: tuple[str, int]) -> None:
    """Client-to-server forwarding with nothing in between, printing its count."""
    from sgi.netem.proxy import LISTEN_BUFFER_BYTES, UPSTREAM_BUFFER_BYTES, _grow_buffers

    inbound = await asyncio_dgram.bind(listen)
    outbound = await asyncio_dgram.connect(upstream)
    # The same kernel buffers as the proxy's, or the comparison is of buffers.
    _grow_buffers(inbound.socket, LISTEN_BUFFER_BYTES)
    _grow_buffers(outbound.socket, UPSTREAM_BUFFER_BYTES)
    host, port = inbound.sockname[:2]
    print(json.dumps({"listen": f"{host}:{port}"}), flush=True)
    count = 0

    async def report():
        while True:
            await asyncio.sleep(INTERVAL)
            print(json.dumps({"packets": count, "t": time.monotonic()}), flush=True)

    reporter = asyncio.create_task(report())
    try:
        while True:
            data, _ = await inbound.recv()
            count += 1
            await outbound.send(data)
    finally:
        reporter.cancel()


def _start(argv: list[str]) -> tuple[subprocess.Popen, tuple[str, int]]:
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, text=True)
    first = json.loads(proc.stdout.readline())
    host, port = first["listen"].rsplit(":", 1)
    return proc, (host, int(port))


def _cpu_seconds(pid: int) -> float:
    """User plus system CPU time of a process so far (Linux /proc)."""
    fields = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _count_lines(proc: subprocess.Popen, samples: list, netem: bool) -> None:
    for line in proc.stdout:
        record = json.loads(line)
        with contextlib.suppress(OSError):
            cpu = _cpu_seconds(proc.pid)
            if netem and record.get("event") == "stats":
                samples.append((record["elapsed"], record["to_server"]["packets"], cpu))
            elif not netem:
                samples.append((record["t"], record["packets"], cpu))


def measure(argv: list[str], netem: bool, seconds: float, size: int) -> tuple[float, float]:
    """Datagrams per second the subject ``argv`` takes in while saturated, and CPU us each."""
    proc, address = _start(argv)
    samples: list[tuple[float, int, float]] = []
    reader = threading.Thread(target=_count_lines, args=(proc, samples, netem), daemon=True)
    reader.start()
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sender.connect(address)
    sender.setblocking(False)
    payload = bytes(size)
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        for _ in range(64):
            try:
                sender.send(payload)
            except BlockingIOError:
                pass
    window = list(samples)
    proc.terminate()
    proc.wait(30)
    sender.close()
    # Skip the first sample (start-up); the growth over the rest is the rate.
    if len(window) < 3:
        raise RuntimeError(f"too few samples from {argv[:3]}: raise --seconds")
    (t0, n0, cpu0), (t1, n1, cpu1) = window[1], window[-1]
    return (n1 - n0) / (t1 - t0), 1e6 * (cpu1 - cpu0) / max(n1 - n0, 1)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.netem", description=__doc__)
    parser.add_argument("--seconds", type=float, default=3.0, help="load per subject")
    parser.add_argument("--size", type=int, default=1200, help="datagram bytes")
    parser.add_argument("--rounds", type=int, default=3, help="measurements per subject")
    parser.add_argument("--relay", nargs=2, metavar=("LISTEN_PORT", "UPSTREAM_PORT"))
    args = parser.parse_args(argv)
    if args.relay:
        listen, upstream = (("127.0.0.1", int(port)) for port in args.relay)
        asyncio.run(_bare_relay(listen, upstream))
        return 0

    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    upstream = f"127.0.0.1:{sink.getsockname()[1]}"
    netem = [
        sys.executable,
        "-m",
        "sgi.netem.cli",
        "--listen",
        "127.0.0.1:0",
        "--upstream",
        upstream,
    ]
    netem += ["--stats-every", str(INTERVAL)]
    relay = [sys.executable, "-m", "bench.netem", "--relay", "0", upstream.rsplit(":", 1)[1]]
    subjects = {
        "bare_relay": (relay, False),
        "netem_lossless": (netem, True),
        "netem_loss_0.05_burst_2": (netem + ["--loss", "0.05", "--burst", "2"], True),
        "netem_rate_10gbit": (netem + ["--rate", "10Gbit", "--limit", "100000"], True),
        "netem_delay_1ms": (netem + ["--delay", "1ms", "--limit", "100000"], True),
    }
    # Rounds interleave the subjects, so a busy spell on a shared machine
    # does not land on one of them only; each keeps its median.
    rates: dict[str, list[float]] = {name: [] for name in subjects}
    costs: dict[str, list[float]] = {name: [] for name in subjects}
    for round_ in range(args.rounds):
        for name, (command, is_netem) in subjects.items():
            rate, cost = measure(command, is_netem, args.seconds, args.size)
            rates[name].append(rate)
            costs[name].append(cost)
            print(
                f"round {round_ + 1}: {name} {rate:.0f} datagrams/s, {cost:.1f} us CPU each",
                file=sys.stderr,
            )
    rate = {name: float(np.median(values)) for name, values in rates.items()}
    cost = {name: float(np.median(values)) for name, values in costs.items()}
    result = {
        "datagram_bytes": args.size,
        "seconds": args.seconds,
        "rounds": args.rounds,
        "datagrams_per_second": {k: round(v) for k, v in rate.items()},
        "cpu_us_per_datagram": {k: round(v, 2) for k, v in cost.items()},
        # CPU per datagram is the steadier figure on a shared machine.
        "cpu_relative_to_bare_relay": {
            k: round(v / cost["bare_relay"], 3) for k, v in cost.items() if k != "bare_relay"
        },
        "rate_fraction_of_bare_relay": {
            k: round(v / rate["bare_relay"], 3) for k, v in rate.items() if k != "bare_relay"
        },
    }
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
