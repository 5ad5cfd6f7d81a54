"""``sgi-server --encode-workers N`` / ``--scheduler``: the catalog encoded on Dask at start.

The server listens once the first model is servable and serves each further
model as soon as its encode on the cluster is done; a mesh the encoder
refuses is reported and skipped.  Tested as a real process on a two-worker
local cluster with real UDP clients: a client gets the small model while
the larger one is still encoding (a request for it is answered "no model"),
then gets the larger one too once it is served; SIGTERM leaves no Dask
worker and no encode child behind.
"""

from __future__ import annotations

import asyncio
import json
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from stream_helpers import synthetic_container
from test_catalog import alive, descendants, write_mesh

from sgi.transport import wire
from tests.conftest import icosphere

pytest.importorskip("distributed")

LOOPBACK = "127.0.0.1"
SPOT = Path(__file__).resolve().parents[1] / "common" / "data" / "spot.ply"


def _start(models: Path, cache: Path, *extra) -> subprocess.Popen:
    argv = [sys.executable, "-m", "sgi.server.cli", "--models", str(models)]
    argv += ["--cache-dir", str(cache), "--port", "0", *extra]
    return subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


class Lines:
    """A process's stderr read on a thread, so a test can wait for a line."""

    def __init__(self, stream):
        self.lines: list[str] = []
        self._thread = threading.Thread(target=self._read, args=(stream,), daemon=True)
        self._thread.start()

    def _read(self, stream) -> None:
        for line in stream:
            self.lines.append(line.rstrip("\n"))

    def wait_for(self, text: str, timeout: float) -> str:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for line in list(self.lines):
                if text in line:
                    return line
            time.sleep(0.2)
        raise AssertionError(f"no line with {text!r} in {timeout} s:\n" + "\n".join(self.lines))


def _answer_to_request(port: int, model: str) -> wire.Packet:
    """The server's first answer to a REQUEST for ``model`` (a challenge, or an error)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.settimeout(5.0)
        s.sendto(bytes(wire.Request.padded(7, model, 1200, 1200)), (LOOPBACK, port))
        return wire.parse_datagram(s.recv(2048))


def _stream(port: int, model: str, out: Path) -> dict:
    from sgi.client.cli import StreamClient
    from sgi.client.refine import RefinementWriter
    from sgi.transport.session.client import ClientSession

    async def scenario():
        loop = asyncio.get_running_loop()
        session = ClientSession(model, loop.time(), deadline=30.0)
        start = time.monotonic()
        client = StreamClient(session, lambda: RefinementWriter(out, start, render_size=None))
        return await client.run((LOOPBACK, port))

    return asyncio.run(scenario())


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_a_model_is_served_while_another_still_encodes_on_two_dask_workers(tmp_path):
    import trimesh

    models = tmp_path / "models"
    models.mkdir()
    V, F = icosphere(2)  # 162 vertices: encodes in seconds
    write_mesh(models / "pebble.obj", V * [1.0, 0.7, 0.5], F)
    # 2,930 vertices: far longer, and stretched 1 % so that no eigenpairs an
    # earlier test cached for spot itself make it quick (CI at b33f496 served
    # spot first).
    spot = trimesh.load(SPOT, process=False)
    write_mesh(models / "spot.ply", spot.vertices * [1.0, 1.0, 1.01], spot.faces)
    torus = trimesh.creation.torus(1.0, 0.35, major_sections=24, minor_sections=12)
    write_mesh(models / "torus.ply", torus.vertices, torus.faces)  # genus 1: refused
    proc = _start(models, tmp_path / "cache", "--encode-workers", "2")
    err = Lines(proc.stderr)
    try:
        listening = json.loads(proc.stdout.readline() or "{}")
        assert listening, "\n".join(err.lines)
        port = int(listening["listening"].rsplit(":", 1)[1])
        assert listening["models"] == ["pebble"]
        assert any("local cluster of 2 worker processes" in line for line in err.lines)
        # The small model streams at once, while spot is still on its worker.
        summary = _stream(port, "pebble", tmp_path / "out-pebble")
        assert summary["complete"]
        not_yet = _answer_to_request(port, "spot")
        assert isinstance(not_yet, wire.Error), not_yet
        assert not_yet.code == wire.ErrorCode.UNKNOWN_MODEL
        assert not any("spot.ply: encoded" in line for line in err.lines)
        err.wait_for("skipped torus.ply", 300)
        served = err.wait_for("spot.ply: encoded", 600)
        assert "served" in served
        assert isinstance(_answer_to_request(port, "spot"), wire.Challenge)
        assert _stream(port, "spot", tmp_path / "out-spot")["complete"]
        family = descendants(proc.pid)
        assert family, "no Dask worker process"
    finally:
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 0
    assert json.loads(out.strip().splitlines()[-1])["sessions"] == 2
    time.sleep(1.0)
    assert not [p for p in family if alive(p)]
    # The encodes were cached: a plain server (no Dask) serves both from the cache at once.
    proc = _start(models, tmp_path / "cache", "--quiet")
    try:
        assert sorted(json.loads(proc.stdout.readline())["models"]) == ["pebble", "spot"]
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.communicate(timeout=30)


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_sigterm_while_every_model_still_encodes_closes_the_cluster_and_its_encodes(tmp_path):
    models = tmp_path / "models"
    models.mkdir()
    (models / "spot.ply").write_bytes(SPOT.read_bytes())
    proc = _start(models, tmp_path / "cache", "--encode-workers", "1")
    err = Lines(proc.stderr)
    err.wait_for("local cluster of 1 worker processes", 300)
    end = time.monotonic() + 120
    while time.monotonic() < end:  # the encode child has started on the worker
        family = descendants(proc.pid)
        if any("encode" in _cmdline(p) for p in family):
            break
        time.sleep(0.2)
    else:
        raise AssertionError("no encode child started")
    proc.send_signal(signal.SIGTERM)
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 0
    assert json.loads(out.strip().splitlines()[-1]) == {"stopped": True, "sessions": 0}
    time.sleep(1.0)
    assert not [p for p in family if alive(p)]
    assert not list((tmp_path / "cache").glob("spot-*.sgi"))


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def test_cached_models_start_no_cluster(tmp_path):
    """Nothing left to encode: --encode-workers starts no Dask cluster and listens at once."""
    models = tmp_path / "models"
    models.mkdir()
    (models / "m.sgi").write_bytes(bytes(synthetic_container(tmp_path)))
    proc = _start(models, tmp_path / "cache", "--encode-workers", "2")
    try:
        assert json.loads(proc.stdout.readline())["models"] == ["m"]
    finally:
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=30)
    assert "dask:" not in err
    assert proc.returncode == 0


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--scheduler", "localhost:8786"], "expected tcp://HOST:PORT"),
        (["--scheduler", "tcp://nowhere"], "expected tcp://HOST:PORT"),
        (["--encode-workers", "2", "--scheduler", "tcp://127.0.0.1:8786"], "not allowed with"),
        (["--encode-workers", "0"], "--encode-workers"),
    ],
)
def test_bad_dask_options_exit_2_before_anything_starts(tmp_path, extra, message):
    models = tmp_path / "models"
    models.mkdir()
    (models / "spot.ply").write_bytes(SPOT.read_bytes())
    proc = subprocess.run(
        [sys.executable, "-m", "sgi.server.cli", "--models", str(models), *extra],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2
    assert message in proc.stderr
    assert proc.stdout == ""


def test_the_worker_task_reports_a_refused_mesh_in_one_line(tmp_path):
    """encode_task outside a worker: a genus-1 mesh comes back as an error, not a raise."""
    import trimesh

    from sgi.server.cli import _encode_options, build_parser, encode_task

    torus = trimesh.creation.torus(1.0, 0.35, major_sections=16, minor_sections=8)
    path = write_mesh(tmp_path / "t.ply", torus.vertices, torus.faces)
    args = build_parser().parse_args(["--models", str(tmp_path)])
    outcome = encode_task(".ply", path.read_bytes(), _encode_options(args))
    assert outcome["status"] == "error"
    assert outcome["message"].startswith("sgi encode failed (status 2)")
    assert "\n" not in outcome["message"] and "genus" in outcome["message"]


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_a_real_scheduler_and_two_workers_encode_the_servers_folder(tmp_path, dask_scheduler):
    """``--scheduler ADDRESS``: a ``dask scheduler`` and two ``dask worker`` processes on
    127.0.0.1; every good mesh of the folder is encoded there and served, the torus skipped."""
    import trimesh

    address = dask_scheduler
    models = tmp_path / "models"
    models.mkdir()
    V, F = icosphere(2)
    write_mesh(models / "pebble.obj", V * [1.0, 0.7, 0.5], F)
    write_mesh(models / "bean.obj", V * [1.0, 0.5, 0.4], F)
    torus = trimesh.creation.torus(1.0, 0.35, major_sections=24, minor_sections=12)
    write_mesh(models / "torus.ply", torus.vertices, torus.faces)
    # What is tested is where the encodes run, not their fidelity: 2 bpp at a fixed split
    # (no split search) instead of the server's 12 bpp default.
    small = ["--bpp", "2", "--split", "0.4", "0.3", "0.3"]
    proc = _start(models, tmp_path / "cache", "--scheduler", address, *small)
    try:
        err = Lines(proc.stderr)
        listening = json.loads(proc.stdout.readline() or "{}")
        assert listening, "\n".join(err.lines)
        port = int(listening["listening"].rsplit(":", 1)[1])
        assert any(f"dask: 3 meshes to encode on {address}" in line for line in err.lines)
        err.wait_for("skipped torus.ply", 300)
        for name in ("pebble", "bean"):
            if name not in listening["models"]:
                assert "served" in err.wait_for(f"{name}.obj: encoded", 600)
            assert _stream(port, name, tmp_path / f"out-{name}")["complete"]
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.communicate(timeout=60)
    assert proc.returncode == 0
