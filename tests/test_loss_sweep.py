"""The client from 0 to 90 % loss (issue 15): it never crashes, and it ends telling the truth.

Fast: the sans-I/O client and server with an explicit clock, seeded
independent losses both ways at 0, 10, ..., 90 %: every session ends
closed, its counters and unit fates add up, and the decode of what it holds
is the best one (every layer complete is used, the base layer decodes
whenever its units came).  Slow: the real processes, ``sgi-server`` ->
``sgi-netem`` -> ``sgi-client``, through :func:`bench.reliability.client_run_problems`
(the full sweep is ``python -m bench.reliability --only loss_sweep``).
"""

from __future__ import annotations

import subprocess

import numpy as np
import pytest
from stream_helpers import Network, synthetic_container

from bench.reliability import client_argv, client_run_problems, start_netem, start_server, stop
from sgi.transport.session.client import ClientSession
from sgi.transport.session.server import ServerConfig, ServerEndpoint
from sgi.transport.session.state import ClientState
from sgi.transport.streaming import StreamableModel, decode_units, layers_complete

pytestmark = pytest.mark.timeout(600)

LOSSES = [round(0.1 * i, 1) for i in range(10)]


@pytest.fixture(scope="module")
def coded(tmp_path_factory):
    container = synthetic_container(tmp_path_factory.mktemp("sweep"), grid_only=True)
    return container, StreamableModel.from_container("spot", container)


@pytest.mark.parametrize("loss", LOSSES)
def test_every_loss_rate_ends_closed_with_counts_that_add_up(coded, loss):
    _, model = coded
    rng_down, rng_up = np.random.default_rng(int(loss * 100)), np.random.default_rng(7)
    endpoint = ServerEndpoint(
        {"spot": model}, ServerConfig(rate=200_000, n_packets=8, max_datagram=400), b"k" * 32
    )
    client = ClientSession("spot", 0.0, connection_id=5, max_datagram=400, deadline=10.0)
    net = Network(
        endpoint,
        [client],
        lose_down=lambda i: rng_down.random() < loss,
        lose_up=lambda i: rng_up.random() < loss,
    )
    net.run(until=60.0)
    assert client.state is ClientState.CLOSED
    counters = client.counters()
    assert counters["packets_received"] >= 0 and counters["packets_lost"] >= 0
    if client.manifest is None:
        assert not client.units and loss > 0
        return
    n = client.manifest.n_units
    have = np.zeros(n, dtype=bool)
    have[list(client.units)] = True
    partial = decode_units(client.manifest, dict(client.units))
    complete = layers_complete(client.manifest, have)
    assert partial.layers_complete == complete
    assert partial.layers_used >= complete  # every complete layer is used, and more if it can
    if complete:
        assert partial.decoded is not None
    assert partial.exact == client.complete
    fates = client.unit_fates(partial.layers_used)
    assert fates["units_direct"] + fates["units_by_fec"] == len(client.units)
    assert sum(fates.values()) == n
    if loss == 0:
        assert client.complete and client.close_reason == "complete"
        assert counters["packets_lost"] == 0


@pytest.mark.slow
def test_real_processes_at_0_50_and_90_percent_tell_the_truth(coded, tmp_path):
    container, _ = coded
    models = tmp_path / "models"
    models.mkdir()
    (models / "spot.sgi").write_bytes(bytes(container))
    cache = tmp_path / "cache"
    cache.mkdir()
    server_proc, server = start_server(models, cache)
    runs = {}
    try:
        for loss in (0.0, 0.5, 0.9):
            netem, via = start_netem(server, loss, seed=3)
            out = tmp_path / f"out-{loss}"
            client = subprocess.Popen(
                client_argv(via, out, 8.0),
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
            )
            runs[loss] = (netem, client, out)
        results = {}
        for loss, (_, client, out) in runs.items():
            stdout, stderr = client.communicate(timeout=300)
            rc = client.returncode
            results[loss] = (rc, *client_run_problems(rc, stdout, stderr, out))
    finally:
        for netem, client, _ in runs.values():
            if client.poll() is None:
                client.kill()
            stop(netem)
        stop(server_proc)
    for loss, (_, _, problems) in results.items():
        assert problems == [], (loss, problems)
    rc, summary, _ = results[0.0]
    assert rc == 0 and summary["status"] == "complete"
    rc, summary, _ = results[0.9]
    assert summary["status"] != "complete"  # 90 % both ways: 1 % of round trips get through
