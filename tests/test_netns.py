"""Client, proxy and server as processes on three network hosts (namespaces; root only)."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from loss_statistics import loss_rate_standard_error, mean_burst
from netns import ADDRESSES, CLIENT, NETEM, NETEM_UPSTREAM, SERVER, three_hosts  # noqa: F401

from common.channel import GilbertElliott

PEERS = str(Path(__file__).with_name("udp_peers.py"))
REPO = Path(__file__).resolve().parents[1]
PYTHON = sys.executable


def read_json_line(stream) -> dict:
    line = stream.readline()
    assert line, "process ended without its JSON line"
    return json.loads(line)


def start_netem(hosts, *extra):
    proc = hosts.popen(
        NETEM,
        [
            PYTHON, "-m", "netem.cli",
            "--listen", f"{ADDRESSES[NETEM]}:9000",
            "--upstream", f"{ADDRESSES[SERVER]}:7000",
            *extra,
        ],
        stdout=subprocess.PIPE, text=True, cwd=REPO,
    )  # fmt: skip
    assert read_json_line(proc.stdout)["event"] == "listening"
    return proc


def stop(proc) -> dict:
    proc.send_signal(signal.SIGTERM)
    out, _ = proc.communicate(timeout=30)
    assert proc.returncode == 0
    return json.loads(out.strip().splitlines()[-1])


def test_hosts_are_separate_the_client_cannot_reach_the_server(three_hosts):  # noqa: F811
    hosts = three_hosts
    probe = (
        "import socket; s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)\n"
        "try:\n    s.sendto(b'x', (%r, 7000)); print('sent')\n"
        "except OSError as e:\n    print('unreachable', e.errno)\n"
    )
    to_server = hosts.run(CLIENT, [PYTHON, "-c", probe % ADDRESSES[SERVER]])
    assert to_server.stdout.startswith("unreachable"), to_server.stdout + to_server.stderr
    to_netem = hosts.run(CLIENT, [PYTHON, "-c", probe % ADDRESSES[NETEM]])
    assert to_netem.stdout.strip() == "sent"


@pytest.mark.timeout(120)
def test_proxy_across_namespaces_forwards_both_ways_with_the_configured_loss(
    three_hosts,  # noqa: F811
):
    hosts, n = three_hosts, 3000
    echo = hosts.popen(
        SERVER,
        [PYTHON, PEERS, "echo", f"{ADDRESSES[SERVER]}:7000"],
        stdout=subprocess.PIPE,
        text=True,
    )
    assert read_json_line(echo.stdout) == {"ready": True}
    netem = start_netem(hosts, "--loss", "0.1", "--burst", "2", "--seed", "4")
    sender = hosts.run(CLIENT, [PYTHON, PEERS, "send", f"{ADDRESSES[NETEM]}:9000", str(n)])
    assert sender.returncode == 0, sender.stderr
    echoed = json.loads(sender.stdout)["echoed"]
    final = stop(netem)
    echo.send_signal(signal.SIGTERM)
    at_server = json.loads(echo.communicate(timeout=30)[0].strip().splitlines()[-1])["received"]

    # The server saw only the proxy's address on its own link: it went through netem.
    assert {peer for _, peer in at_server} == {NETEM_UPSTREAM}
    up, down = final["to_server"], final["to_client"]
    assert up["packets"] == n and up["forwarded"] == len(at_server)
    assert down["packets"] == len(at_server) and down["forwarded"] == len(echoed)
    # Order is kept without jitter, on a real network too.
    server_order = [seq for seq, _ in at_server]
    assert server_order == sorted(server_order) and echoed == sorted(echoed)
    lost_up = ~np.isin(np.arange(n), server_order)
    lost_down = ~np.isin(server_order, echoed)
    channel = GilbertElliott.from_loss_and_burst(0.1, 2.0)
    for lost, stats in ((lost_up, up), (lost_down, down)):
        assert stats["lost"] == lost.sum() and stats["overflow"] == 0
        assert stats["mean_burst"] == pytest.approx(mean_burst(lost))
        assert abs(lost.mean() - 0.1) < 4 * loss_rate_standard_error(channel, len(lost))
