"""Server, lossy proxy and clients on real loopback UDP sockets."""

from __future__ import annotations

import asyncio
import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import asyncio_dgram
import numpy as np
import pytest
import trimesh
from conftest import SPOT
from loss_statistics import loss_rate_standard_error
from stream_helpers import encode_spot, grid_only_copy

from sgi.client.cli import StreamClient
from sgi.client.refine import RefinementWriter
from sgi.codec import model as codec
from sgi.codec.container import read_container
from sgi.netem.proxy import LossyProxy
from sgi.server.service import StreamServer
from sgi.transport import wire
from sgi.transport.channel import GilbertElliott
from sgi.transport.forwarding import TO_CLIENT, TO_SERVER, ForwardingConfig, LinkModel
from sgi.transport.session.client import ClientSession
from sgi.transport.session.server import ServedModel, ServerConfig, ServerEndpoint
from sgi.transport.streaming import (
    Manifest,
    StreamableModel,
    block_plan,
    channel_key,
    decode_units,
    surviving_units,
)

pytestmark = pytest.mark.timeout(180)

LOOPBACK = "127.0.0.1"


@pytest.fixture(scope="module")
def spot_sgi(tmp_path_factory):
    path = encode_spot(tmp_path_factory.mktemp("e2e"))
    container = read_container(path)
    return path, container, StreamableModel.from_container("spot", container)


def _offline_vertices(container) -> np.ndarray:
    decoded = codec.decode_container(container)
    return decoded.normalization.from_unit(decoded.vertices)


async def _serve(model, **config):
    endpoint = ServerEndpoint({"spot": model}, ServerConfig(**config))
    lines: list[str] = []
    server = StreamServer(endpoint, log=lines.append)
    started = asyncio.get_running_loop().create_future()
    task = asyncio.create_task(server.serve(LOOPBACK, 0, started))
    address = await started
    return server, task, address, lines


async def _client(address, out: Path, deadline=20.0, model="spot", connection_id=None):
    loop = asyncio.get_running_loop()
    session = ClientSession(model, loop.time(), connection_id=connection_id, deadline=deadline)
    started = time.monotonic()
    client = StreamClient(session, lambda: RefinementWriter(out, started, render_size=None))
    summary = await client.run(address)
    return client, summary


def _final_mesh(out: Path, summary: dict) -> np.ndarray:
    mesh = trimesh.load(out / summary["final_mesh"], process=False)
    return np.asarray(mesh.vertices)


def _assert_same_mesh(out: Path, summary: dict, expected: np.ndarray) -> None:
    """The written PLY holds float32: the decode rounded to it, exactly."""
    np.testing.assert_array_equal(_final_mesh(out, summary), expected.astype(np.float32))


def _assert_exact(client: StreamClient, container) -> None:
    """The client's own decode (float64) equals the offline decode bit for bit."""
    partial = decode_units(client.session.manifest, client.session.units)
    assert partial.exact
    np.testing.assert_array_equal(
        partial.decoded.vertices, codec.decode_container(container).vertices
    )


# --------------------------------------------------------------------------- CLI


def _start_server(models: Path, cache: Path, *extra) -> tuple[subprocess.Popen, int]:
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "sgi.server.cli",
            "--models",
            str(models),
            "--port",
            "0",
            "--cache-dir",
            str(cache),
            "--res",
            "64",
            "64",
            "128",
            "--bpp",
            "2",
            "--tile-size",
            "32",
            "--split",
            "0.4",
            "0.3",
            "0.3",
            *extra,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    line = proc.stdout.readline()
    assert line, proc.stderr.read()
    listening = json.loads(line)
    assert listening["models"] == ["spot"]
    return proc, int(listening["listening"].rsplit(":", 1)[1])


def test_cli_lossless_final_mesh_equals_the_offline_decode(tmp_path):
    models = tmp_path / "models"
    models.mkdir()
    shutil.copy(SPOT, models / "spot.ply")  # a mesh: the server encodes it at start
    cache = tmp_path / "cache"
    server, port = _start_server(models, cache, "--rate", "8Mbit")
    try:
        out = tmp_path / "out"
        client = subprocess.run(
            [
                sys.executable,
                "-m",
                "sgi.client.cli",
                "--server",
                f"{LOOPBACK}:{port}",
                "--model",
                "spot",
                "--out",
                str(out),
                "--deadline",
                "30s",
            ],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert client.returncode == 0, client.stderr
    finally:
        server.send_signal(signal.SIGINT)
        stdout, stderr = server.communicate(timeout=30)
    assert server.returncode == 0, stderr
    summary = json.loads((out / "summary.json").read_text())
    assert json.loads(client.stdout) == summary
    assert summary["complete"] and summary["close_acknowledged"]
    assert summary["packets_lost"] == 0 and summary["slices_concealed"] == 0
    assert summary["layers_complete"] == summary["layers_total"] == 3
    assert 0 < summary["time_to_first_preview"] <= summary["time_to_final_quality"]
    # The final mesh is the offline decode of the very file the server encoded.
    (sgi,) = cache.glob("spot-*.sgi")
    expected = _offline_vertices(read_container(sgi))
    _assert_same_mesh(out, summary, expected)
    lines = [json.loads(x) for x in (out / "progress.jsonl").read_text().splitlines()]
    # One refinement per layer (issue 16): the server's blocks follow layers and the
    # client shows a layer more each time, however fast the layers came.
    assert [x["layers_complete"] for x in lines] == [1, 2, 3]
    assert summary["refinements"] == 3
    assert lines[-1]["final"] and lines[-1]["exact"] and (out / lines[-1]["png"]).stat().st_size
    # One log line for the session, and the server's own final line.
    sessions = [json.loads(x) for x in stderr.splitlines() if x.startswith("{")]
    assert len(sessions) == 1 and sessions[0]["end"] == "complete"
    session = sessions[0]
    # Grid-only (issue 14): every byte sent is the layers', their parity and a small manifest.
    assert session["bytes_sent"] > session["layer_bytes"] > 0 and session["reported_loss"] == 0
    assert session["side_bytes"] == 0
    assert session["bits_per_input_vertex"] == round(session["bytes_sent"] * 8 / 2930, 3)
    assert summary["bytes_received"] >= session["bytes_sent"] - 200  # less the pre-validation
    assert summary["layer_bytes"] == session["layer_bytes"]
    assert json.loads(stdout.splitlines()[-1]) == {"stopped": True, "sessions": 1}
    # The protected first-pass blocks were cached on disk next to the encode.
    assert len(list(cache.glob("spot-*-blocks-*.npz"))) == 1


def test_server_knows_the_mesh_formats(tmp_path):
    from sgi.files import MESH_SUFFIXES
    from sgi.server.cli import model_files

    names = [f"m{i}{suffix.upper() if i % 2 else suffix}" for i, suffix in enumerate(MESH_SUFFIXES)]
    for name in [*names, "model.sgi", "notes.txt", "image.png"]:
        (tmp_path / name).write_bytes(b"")
    assert [p.name for p in model_files(tmp_path)] == sorted([*names, "model.sgi"])


def test_cli_bad_arguments_exit_2_without_output(tmp_path):
    def run(prog, *args):
        return subprocess.run(
            [sys.executable, "-m", prog, *args], capture_output=True, text=True, timeout=60
        )

    for args in (
        ["--models", str(tmp_path / "none")],
        ["--models", str(tmp_path), "--rate", "fast"],
        ["--models", str(tmp_path), "--port", "70000"],
        ["--models", str(tmp_path)],  # no models in it
    ):
        proc = run("sgi.server.cli", *args)
        assert proc.returncode == 2, (args, proc.stderr)
        assert proc.stderr.strip().splitlines()[-1].startswith(("sgi-server: error", "usage"))
    out = tmp_path / "out"
    for args in (
        ["--server", "nohost", "--model", "spot", "--out", str(out)],
        ["--server", "127.0.0.1:1", "--model", "spot", "--out", str(out), "--deadline", "x"],
    ):
        proc = run("sgi.client.cli", *args)
        assert proc.returncode == 2 and not out.exists()
    assert "progressively" in run("sgi.client.cli", "--help").stdout
    assert (
        "anti" in run("sgi.server.cli", "--help").stdout
        or "3x" in run("sgi.server.cli", "--help").stdout
    )


# --------------------------------------------------------------------------- loss


def test_twenty_percent_loss_through_the_proxy_completes(spot_sgi, tmp_path):
    _, container, model = spot_sgi
    channel = GilbertElliott.from_loss_and_burst(0.2, 2.0)
    config = ForwardingConfig(
        to_server=LinkModel(channel=channel), to_client=LinkModel(channel=channel), seed=1
    )

    async def scenario():
        server, task, address, lines = await _serve(model, rate=4e6 / 8, n_packets=16)
        proxy = LossyProxy(config, (LOOPBACK, 0), address)
        await proxy.start()
        client, summary = await _client(proxy.listen_address, tmp_path / "out", deadline=30.0)
        report = proxy.report()
        server.stop()
        await task
        await proxy.close()
        return client, summary, report, lines

    client, summary, report, lines = asyncio.run(scenario())
    down = report[TO_CLIENT]
    # Within sampling error of the stream's ~100 packets (bursts correlate them: 0.07).
    error = loss_rate_standard_error(channel, down["packets"])
    assert down["loss_rate"] == pytest.approx(0.2, abs=3 * error)
    # Every layer recovered (or, past the deadline, concealed): here all of them.
    assert summary["complete"], summary
    assert summary["layers_complete"] == 3 and summary["slices_concealed"] == 0
    _assert_same_mesh(tmp_path / "out", summary, _offline_vertices(container))
    _assert_exact(client, container)
    # The client's counts against the proxy's: it can only see what was forwarded,
    # and it measures the proxy's loss rate (on its sequenced datagrams).
    assert summary["packets_received"] <= down["forwarded"]
    assert summary["packets_received"] + summary["packets_lost"] <= down["packets"]
    measured = summary["packets_lost"] / (summary["packets_received"] + summary["packets_lost"])
    assert measured == pytest.approx(down["loss_rate"], abs=0.05)
    assert summary["packets_recovered"] > 0  # the FEC did work
    # Upstream, the request, echo, reports and close crossed the lossy link too.
    assert report[TO_SERVER]["packets"] >= 4
    (line,) = [json.loads(x) for x in lines]
    assert line["reported_loss"] == pytest.approx(measured, abs=0.05)


class CuttingForwarder:
    """One client's UDP relay that passes only the first ``keep`` datagrams to the client."""

    def __init__(self, upstream, keep: int):
        self.upstream_address, self.keep, self.passed = upstream, keep, 0

    async def start(self):
        self.listen = await asyncio_dgram.bind((LOOPBACK, 0))
        self.upstream = await asyncio_dgram.connect(self.upstream_address)
        self.client = None
        self.tasks = [asyncio.create_task(self._up()), asyncio.create_task(self._down())]
        return self.listen.sockname

    async def _up(self):
        while True:
            data, self.client = await self.listen.recv()
            await self.upstream.send(data)

    async def _down(self):
        while True:
            data, _ = await self.upstream.recv()
            if self.passed < self.keep:
                self.passed += 1
                await self.listen.send(data, self.client)

    def close(self):
        for t in self.tasks:
            t.cancel()
        self.listen.close()
        self.upstream.close()


def test_deadline_conceals_what_did_not_arrive(spot_sgi, tmp_path):
    _, full, _ = spot_sgi
    # Grid-only (the first block is the base layer's, not side units): the challenge,
    # the manifest and the first w packets of the first block, w the source rows of
    # its first run of units: those units recover, and of the later runs exactly the
    # units whose bytes lie wholly in those w rows.
    container = grid_only_copy(full)
    model = StreamableModel.from_container("spot", container)
    chunks = -(-len(model.manifest) // (wire.DEFAULT_MAX_DATAGRAM - wire.OVERHEAD - 12))
    # Not adaptive: the first block is the one protected for the prior, computed here.
    config = ServerConfig(rate=2e6 / 8, n_packets=16, adaptive=False)
    cache = ServedModel(model, config).cache(wire.DEFAULT_MAX_DATAGRAM)
    first = cache.compute(cache.key(range(len(model.units)), channel_key(*config.prior), False))
    assert len(first.runs) > 1
    keep = 1 + chunks + first.runs[0][1]

    async def scenario():
        server, task, address, lines = await _serve(
            model, rate=2e6 / 8, n_packets=16, adaptive=False
        )
        relay = CuttingForwarder(address, keep=keep)
        relay_address = await relay.start()
        client, summary = await _client(relay_address, tmp_path / "out", deadline=2.0)
        server.stop()
        await task
        relay.close()
        return client, summary

    client, summary = asyncio.run(scenario())
    assert summary["deadline_reached"] and not summary["complete"], json.dumps(summary)
    assert not summary["close_acknowledged"]  # the link is dead: a clear timeout
    assert summary["refinements"] >= 1 and summary["final_mesh"] is not None
    rows = np.arange(first.packets.shape[0]) < first.runs[0][1]
    layout = block_plan(model.sizes, first.unit_ids, first.runs, *first.packets.shape)
    recovered = int(surviving_units(layout, rows).sum())
    assert first.runs[0][0] <= summary["units_received"] == recovered < summary["units_total"]
    assert summary["slices_concealed"] > 0
    lines = [json.loads(x) for x in (tmp_path / "out" / "progress.jsonl").read_text().splitlines()]
    assert lines[-1]["final"] and not lines[-1]["exact"]
    vertices = _final_mesh(tmp_path / "out", summary)
    # Blocks follow layers (issue 14): the first block is layer 1's alone, so what
    # is concealed is part of the base layer.  The client's final mesh is the
    # offline concealing decode of exactly the units that survived the cut.
    survived = surviving_units(layout, rows)
    units = {u: model.units[u].data for u, ok in zip(first.unit_ids, survived, strict=True) if ok}
    partial = decode_units(Manifest.parse(model.manifest), units)
    assert partial.layers_used == summary["final_layers_used"] >= 1
    offline = partial.decoded.normalization.from_unit(partial.decoded.vertices)
    assert vertices.shape == offline.shape and np.all(np.isfinite(vertices))
    size = np.ptp(offline, axis=0).max()
    np.testing.assert_allclose(vertices, offline, atol=1e-6 * size)  # the PLY's float32


# --------------------------------------------------------------------------- many clients


def test_several_clients_at_once_get_correct_independent_streams(spot_sgi, tmp_path):
    _, container, model = spot_sgi
    expected = _offline_vertices(container)

    async def scenario():
        server, task, address, lines = await _serve(model, rate=2e6 / 8)
        results = await asyncio.gather(
            *(_client(address, tmp_path / f"c{i}", connection_id=100 + i) for i in range(4))
        )
        server.stop()
        await task
        return results, lines

    results, lines = asyncio.run(scenario())
    for i, (client, summary) in enumerate(results):
        assert summary["complete"] and summary["close_acknowledged"]
        _assert_same_mesh(tmp_path / f"c{i}", summary, expected)
        _assert_exact(client, container)
    logged = sorted(json.loads(x)["session"] for x in lines)
    assert logged == sorted(f"{100 + i:016x}" for i in range(4))


def test_shutdown_closes_running_sessions(spot_sgi, tmp_path):
    _, _, model = spot_sgi

    async def scenario():
        server, task, address, lines = await _serve(model, rate=100e3)  # ~0.5 s of manifest
        running = asyncio.create_task(_client(address, tmp_path / "out", deadline=20.0))
        await asyncio.sleep(0.3)
        server.stop()
        await task
        return await running, lines

    (client, summary), lines = asyncio.run(scenario())
    assert summary["end"].startswith("server closed: server shutting down")
    assert json.loads(lines[0])["end"] == "server shutting down"


def test_anti_amplification_for_an_address_that_never_echoes(spot_sgi):
    _, _, model = spot_sgi

    async def scenario():
        server, task, address, _ = await _serve(model)
        sock = await asyncio_dgram.connect(address)
        sent = received = 0
        kinds = set()
        for i in range(30):
            for packet in (
                wire.Request(i, "spot", 1200),
                wire.Request.padded(i, "spot", 1200, 1200),
                wire.Request(i, "unknown", 1200),
                wire.Echo(i, bytes(20), "spot", 1200),
            ):
                data = bytes(packet)
                await sock.send(data)
                sent += len(data)
        loop = asyncio.get_running_loop()
        end = loop.time() + 1.0
        while (left := end - loop.time()) > 0:
            try:
                data, _ = await asyncio.wait_for(sock.recv(), left)
            except TimeoutError:
                break
            received += len(data)
            kinds.add(type(wire.parse_datagram(data)))
        sessions = len(server.endpoint.sessions)
        sock.close()
        server.stop()
        await task
        return sent, received, kinds, sessions

    sent, received, kinds, sessions = asyncio.run(scenario())
    assert 0 < received <= 3 * sent
    assert kinds <= {wire.Challenge, wire.Error} and sessions == 0


# --------------------------------------------------------------------------- forward only


def test_cli_forward_only_through_a_lossy_proxy_conceals_what_the_fec_lost(spot_sgi, tmp_path):
    _, full, _ = spot_sgi
    # Grid-only (the blocks are the layers', with room for parity even at no assumed loss).
    container = grid_only_copy(full)
    models = tmp_path / "models"
    models.mkdir()
    (models / "spot.sgi").write_bytes(bytes(container))
    channel = GilbertElliott.from_loss_and_burst(0.2, 2.0)
    config = ForwardingConfig(to_client=LinkModel(channel=channel), seed=3)
    server, port = _start_server(
        models,
        tmp_path / "cache",
        "--rate",
        "4Mbit",
        "--block-packets",
        "16",
        "--no-repair",
        "--no-adapt",  # the protection chosen for 2 % loss, whatever the client reports
        "--assume-loss",
        "0.02",  # (at 0 the blocks carry no parity at all: nothing for the FEC to recover)
    )
    out = tmp_path / "out"

    async def scenario():
        proxy = LossyProxy(config, (LOOPBACK, 0), (LOOPBACK, port))
        await proxy.start()
        host, proxy_port = proxy.listen_address
        client = await asyncio.create_subprocess_exec(
            sys.executable,
            "-m",
            "sgi.client.cli",
            "--server",
            f"{host}:{proxy_port}",
            "--model",
            "spot",
            "--out",
            str(out),
            "--deadline",
            "8s",
            "--no-repair",
            "--no-render",
            stdout=asyncio.subprocess.PIPE,
            stderr=asyncio.subprocess.PIPE,
        )
        stdout, stderr = await asyncio.wait_for(client.communicate(), 120)
        report = proxy.report()
        await proxy.close()
        return client.returncode, stdout.decode(), stderr.decode(), report

    try:
        code, stdout, stderr, report = asyncio.run(scenario())
    finally:
        server.send_signal(signal.SIGINT)
        _, server_log = server.communicate(timeout=30)
    summary = json.loads(stdout)
    down = report[TO_CLIENT]
    assert down["loss_rate"] == pytest.approx(0.2, abs=0.08)
    # One pass and no repair round, so the server ended the stream well before the deadline.
    (session,) = [json.loads(x) for x in server_log.splitlines() if x.startswith("{")]
    # The server ends the stream after one pass (or the client, if it has every unit).
    assert session["repair_rounds"] == 0, session
    assert session["end"] == "complete" or session["end"].startswith("forward only"), session
    assert summary["repair"] is False and not summary["deadline_reached"], summary
    assert summary["end"] == "complete" or summary["end"].startswith("server closed: forward")
    # Each packet went out once: the server sent no more than the manifest and the blocks.
    # Plus the challenge, once more for each REQUEST or ECHO the client had to repeat
    # because the proxy dropped it upstream (20 %: a second challenge in a CI run).
    assert down["packets"] <= session["packets_sent"] + 3
    # What every unit became adds up, and agrees with the other counts.
    fates = [summary[k] for k in ("units_direct", "units_by_fec", "units_concealed")]
    assert sum(fates) + summary["units_missing"] == summary["units_total"]
    assert summary["units_direct"] + summary["units_by_fec"] == summary["units_received"]
    assert summary["units_by_fec"] > 0  # at 20 % loss the FEC recovered some units
    lost = summary["units_total"] - summary["units_received"]
    assert (lost > 0) == (not summary["complete"])
    assert summary["packets_received"] + summary["packets_lost"] <= down["packets"]
    if summary["final_mesh"] is not None:
        assert code == 0
        vertices = _final_mesh(out, summary)
        assert vertices.shape == _offline_vertices(container).shape
        assert np.all(np.isfinite(vertices))
    else:
        assert code == 1  # the base layer itself was lost: nothing to show
