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

from sgi.transport.channel import GilbertElliott

#: Sockets and subprocesses: never let one hang the suite.
pytestmark = pytest.mark.timeout(180)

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
            PYTHON,
            "-m",
            "sgi.netem.cli",
            "--listen",
            f"{ADDRESSES[NETEM]}:9000",
            "--upstream",
            f"{ADDRESSES[SERVER]}:7000",
            *extra,
        ],
        stdout=subprocess.PIPE,
        text=True,
        cwd=REPO,
    )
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


@pytest.fixture
def spot_models(three_hosts, tmp_path):  # noqa: F811
    """A models directory with the small coded spot (made only when namespaces work)."""
    from stream_helpers import encode_spot

    models = tmp_path / "models"
    models.mkdir()
    return encode_spot(models)


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_spot_streams_from_server_through_netem_to_client_on_three_hosts(
    three_hosts,  # noqa: F811
    spot_models,
    tmp_path,
):
    import trimesh

    from sgi.codec import model as codec
    from sgi.codec.container import read_container

    hosts, out = three_hosts, tmp_path / "out"
    server = hosts.popen(
        SERVER,
        [
            PYTHON,
            "-m",
            "sgi.server.cli",
            "--models",
            str(spot_models.parent),
            "--host",
            ADDRESSES[SERVER],
            "--port",
            "7000",
            "--rate",
            "4Mbit",
            "--cache-dir",
            str(tmp_path / "cache"),
            "--quiet",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=REPO,
    )
    assert read_json_line(server.stdout) == {
        "listening": f"{ADDRESSES[SERVER]}:7000",
        "models": ["spot"],
    }
    netem = start_netem(hosts, "--loss", "0.2", "--burst", "2", "--seed", "3")
    client = hosts.run(
        CLIENT,
        [
            PYTHON,
            "-m",
            "sgi.client.cli",
            "--server",
            f"{ADDRESSES[NETEM]}:9000",
            "--model",
            "spot",
            "--out",
            str(out),
            "--deadline",
            "30s",
            "--quiet",
        ],
        cwd=REPO,
        timeout=120,
    )
    assert client.returncode == 0, client.stderr
    final = stop(netem)
    server.send_signal(signal.SIGTERM)
    _, server_log = server.communicate(timeout=30)
    assert server.returncode == 0, server_log

    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"] and summary["layers_complete"] == summary["layers_total"] == 3
    # It lost datagrams on the way and still has every layer: FEC or repair rounds
    # (which of them depends on where the seed's losses fall) made up for them.
    # (Seed 3 when written: 21 of 92 datagrams to the client lost, 6 rebuilt by FEC.)
    assert summary["packets_lost"] > 0
    # The geometry that crossed two links is the offline decode, to the float32 of the PLY.
    decoded = codec.decode_container(read_container(spot_models))
    expected = decoded.normalization.from_unit(decoded.vertices).astype(np.float32)
    received = trimesh.load(out / summary["final_mesh"], process=False)
    np.testing.assert_array_equal(np.asarray(received.vertices), expected)
    renders = sorted(out.glob("refine-*.png"))
    progress = (out / "progress.jsonl").read_text().splitlines()
    assert len(renders) == len(progress) == summary["refinements"] >= 1

    # The server's one session came from netem's address on the server's link.
    sessions = [json.loads(line) for line in server_log.splitlines() if line.startswith("{")]
    (session,) = [s for s in sessions if "session" in s]
    assert session["client"].rsplit(":", 1)[0] == NETEM_UPSTREAM and session["end"] == "complete"
    # What the client saw against what the proxy did.
    down = final["to_client"]
    assert down["lost"] > 0 and final["to_server"]["packets"] >= 4
    assert summary["packets_received"] <= down["forwarded"]
    assert summary["packets_received"] + summary["packets_lost"] <= down["packets"]
    assert session["packets_sent"] <= down["packets"]
    print(
        json.dumps(
            {
                "proxy_to_client": {k: down[k] for k in ("packets", "lost", "loss_rate")},
                "client": {k: summary[k] for k in ("packets_received", "packets_lost")},
                "recovered": summary["packets_recovered"],
                "server_reported_loss": session["reported_loss"],
                "time_to_final_quality": summary["time_to_final_quality"],
            }
        )
    )
