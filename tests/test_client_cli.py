"""``sgi-client`` when things go wrong (issue 15): a dead, restarted or stalled server, a full disk.

The client runs as a process of its own, as a user runs it, against a server
in this process on real loopback UDP sockets; every run ends with a summary
and an exit status that say what happened.
"""

from __future__ import annotations

import asyncio
import json
import os
import resource
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import trimesh
from stream_helpers import synthetic_container

from sgi.codec import model as codec
from sgi.server.service import StreamServer
from sgi.transport import wire
from sgi.transport.session.server import ServerConfig, ServerEndpoint
from sgi.transport.streaming import StreamableModel

pytestmark = pytest.mark.timeout(120)

LOOPBACK = "127.0.0.1"
#: Slow enough that a test can stop the server mid-stream (about 1.5 s for the model).
CONFIG = {"rate": 20_000, "n_packets": 8, "max_datagram": 400}


@pytest.fixture(scope="module")
def coded(tmp_path_factory):
    # Grid-only, as sgi encode writes by default (issue 14): the data are the layers.
    container = synthetic_container(tmp_path_factory.mktemp("client-harmonics"), grid_only=True)
    return container, StreamableModel.from_container("spot", container)


class DataLimit(ServerEndpoint):
    """An endpoint that lets only the first ``limit`` DATA datagrams leave."""

    def __init__(self, *args, limit: int, **kwargs):
        super().__init__(*args, **kwargs)
        self.limit, self.sent_data = limit, 0
        self.reached = threading.Event()

    def batches_to_send(self, now):
        for group, addr in super().batches_to_send(now):
            kept = []
            for data in group:
                if isinstance(wire.parse_datagram(data), wire.Data):
                    if self.sent_data >= self.limit:
                        self.reached.set()
                        continue
                    self.sent_data += 1
                kept.append(data)
            if kept:
                yield kept, addr


class ServerThread:
    """A :class:`StreamServer` on its own event loop in a thread; ``kill`` sends no CLOSE."""

    def __init__(self, endpoint: ServerEndpoint, port: int = 0):
        self.endpoint = endpoint
        self._ready = threading.Event()
        self._thread = threading.Thread(target=asyncio.run, args=(self._main(port),), daemon=True)
        self._thread.start()
        assert self._ready.wait(10)

    async def _main(self, port: int) -> None:
        self.loop = asyncio.get_running_loop()
        server = StreamServer(self.endpoint, log=lambda line: None)
        started = self.loop.create_future()
        self.task = asyncio.create_task(server.serve(LOOPBACK, port, started))
        self.address = await started
        self._ready.set()
        try:
            await self.task
        except asyncio.CancelledError:
            pass

    def kill(self) -> None:
        """The socket closed at once, as when the process dies: later datagrams get ICMP."""
        self.loop.call_soon_threadsafe(self.task.cancel)
        self._thread.join(10)


def _client(
    port: int, out: Path, deadline: str = "60s", fsize: int | None = None, render: bool = False
):
    limit = None
    if fsize is not None:

        def limit():
            resource.setrlimit(resource.RLIMIT_FSIZE, (fsize, fsize))

    return subprocess.Popen(
        [sys.executable, "-m", "sgi.client.cli", "--server", f"{LOOPBACK}:{port}"]
        + ["--model", "spot", "--out", str(out), "--deadline", deadline]
        + ([] if render else ["--no-render"]),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=limit,
    )


def _finish(proc) -> tuple[int, dict | None, str]:
    stdout, stderr = proc.communicate(timeout=90)
    assert "Traceback" not in stderr, stderr
    lines = stdout.strip().splitlines()
    return proc.returncode, json.loads(lines[-1]) if lines else None, stderr


def _endpoint(model, limit: int | None = None) -> ServerEndpoint:
    config = ServerConfig(**CONFIG)
    if limit is None:
        return ServerEndpoint({"spot": model}, config)
    return DataLimit({"spot": model}, config, limit=limit)


def test_a_stream_that_stops_after_the_manifest_is_an_error_not_a_success(coded, tmp_path):
    _, model = coded
    server = ServerThread(_endpoint(model, limit=0))  # the manifest, then never any data
    try:
        rc, summary, err = _finish(_client(server.address[1], tmp_path / "out", deadline="3s"))
    finally:
        server.kill()
    assert rc == 1, err  # it was 0, with nothing decoded and no message
    assert "nothing decoded: the stream stopped after the manifest" in err
    assert summary["final_mesh"] is None and summary["status"] == "error"
    assert summary["units_received"] == 0 and summary["units_total"] == model.sizes.size
    assert json.loads((tmp_path / "out" / "summary.json").read_text())["status"] == "error"


def test_a_dead_server_ends_the_stream_with_a_truthful_summary(coded, tmp_path):
    _, model = coded
    # 5 data packets: the first block's source rows are 6 (blocks follow layers,
    # their parity after), so the server dies inside a block.
    endpoint = _endpoint(model, limit=5)
    server = ServerThread(endpoint)
    proc = _client(server.address[1], tmp_path / "out", deadline="60s")
    assert endpoint.reached.wait(30)  # 5 data packets out: the server dies mid-stream
    server.kill()
    rc, summary, err = _finish(proc)
    # The reports and the re-requests met ICMP port-unreachable; the client gave
    # up after its retries instead of waiting out its 60 s deadline.
    assert summary["server_unreachable"] > 0 and summary["resumes"] == 1
    assert not summary["deadline_reached"] and summary["end"].startswith("server unreachable")
    # Lost: at least the unsent rest of the last block begun (it was 0 before).
    assert summary["packets_lost"] >= 1
    assert not summary["complete"] and summary["status"] in ("partial", "error")
    assert rc == (0 if summary["final_mesh"] else 1), err


def test_the_client_resumes_after_a_server_restart_and_keeps_what_it_had(coded, tmp_path):
    container, model = coded
    endpoint = _endpoint(model, limit=8)
    server = ServerThread(endpoint)
    port = server.address[1]
    proc = _client(port, tmp_path / "out", deadline="60s")
    assert endpoint.reached.wait(30)
    server.kill()
    time.sleep(1.0)  # down long enough for a few reports to meet ICMP port-unreachable
    restarted = ServerThread(_endpoint(model), port)  # the same port, a new process's state
    try:
        rc, summary, err = _finish(proc)
    finally:
        restarted.kill()
    assert rc == 0, err
    assert summary["complete"] and summary["status"] == "complete"
    assert summary["resumes"] == 1 and summary["server_unreachable"] >= 1
    assert summary["units_received"] == summary["units_total"]
    decoded = codec.decode_container(container)
    expected = decoded.normalization.from_unit(decoded.vertices).astype(np.float32)
    mesh = trimesh.load(tmp_path / "out" / summary["final_mesh"], process=False)
    np.testing.assert_array_equal(np.asarray(mesh.vertices), expected)


def test_a_full_disk_ends_the_run_cleanly_with_a_summary(coded, tmp_path):
    _, model = coded
    server = ServerThread(_endpoint(model))
    try:
        # Files above 20 kB fail with EFBIG, as writes to a full disk fail with ENOSPC:
        # the progress lines and the summary fit, a refinement's PLY does not.
        proc = _client(server.address[1], tmp_path / "out", deadline="30s", fsize=20_000)
        rc, summary, err = _finish(proc)
    finally:
        server.kill()
    assert rc == 1, err  # it was 1 with a traceback, no summary and an empty progress.jsonl
    lines = err.strip().splitlines()
    assert lines and all(line.startswith("sgi-client: error: cannot write") for line in lines)
    assert "File too large" in lines[-1]
    assert summary["status"] == "error" and "File too large" in summary["disk_error"]
    assert not summary["deadline_reached"]  # the stream was ended at once, not waited out
    on_disk = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert on_disk["disk_error"] == summary["disk_error"]


@pytest.mark.slow  # about 6 s on the loaded machine: the child's start and a render per layer
def test_a_client_with_renders_has_a_png_per_refinement_from_its_render_child(coded, tmp_path):
    _, model = coded
    server = ServerThread(_endpoint(model))
    try:
        rc, summary, err = _finish(_client(server.address[1], tmp_path / "out", render=True))
    finally:
        server.kill()
    assert rc == 0, err
    assert summary["status"] == "complete" and summary["refinements"] >= 2
    assert summary["render_error"] is None and summary["renders_missing"] == 0
    lines = [json.loads(x) for x in (tmp_path / "out" / "progress.jsonl").read_text().splitlines()]
    assert len(lines) == summary["refinements"]
    for line in lines:
        assert (tmp_path / "out" / line["png"]).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert line["render_seconds"] > 0 and line["preview_seconds"] <= line["seconds"]
    # Each process's own peak: the renderer's memory is the child's (issue 15).
    assert 30 < summary["client_peak_rss_mb"] < 1024
    assert 30 < summary["render_worker_peak_rss_mb"] < 1024


def test_a_render_child_killed_at_start_costs_the_renders_and_says_so(coded, tmp_path):
    from bench.reliability import descendants

    _, model = coded
    server = ServerThread(_endpoint(model))
    try:
        proc = _client(server.address[1], tmp_path / "out", render=True)
        # Until the child has exec'd its command line is empty (seen once in a loaded run).
        end = time.monotonic() + 60
        workers = []
        while not workers and time.monotonic() < end:
            found = descendants(proc.pid)
            workers = [pid for pid, cmd in found.items() if "sgi.client.render_worker" in cmd]
            time.sleep(0.02)
        (child,) = workers
        assert len(descendants(proc.pid)) == 1  # the render child is the client's one child
        os.kill(child, signal.SIGKILL)
        rc, summary, err = _finish(proc)
    finally:
        server.kill()
    # The stream and the meshes are whole; the renders the user asked for are not.
    assert rc == 1, err
    assert summary["status"] == "complete" and summary["final_mesh"] is not None
    assert (tmp_path / "out" / summary["final_mesh"]).stat().st_size > 0
    assert "killed by SIGKILL" in summary["render_error"]
    assert summary["renders_missing"] == summary["refinements"] >= 1
    assert not list((tmp_path / "out").glob("*.png"))
    assert f"{summary['refinements']} of {summary['refinements']} refinements have no render" in err
    assert descendants(proc.pid) == {}
