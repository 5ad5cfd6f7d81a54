"""The client's render child (issues 14 and 15): the same pictures, and no hang, orphan or lie.

Every test here runs the real child (``python -m sgi.client.render_worker``:
pyrender over OSMesa) through :class:`sgi.client.render_worker.RenderWorker`,
or the real ``sgi-client`` that starts it.
"""

from __future__ import annotations

import io
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from conftest import SPOT
from PIL import Image

from sgi.client.render_worker import (
    FRAME_HEAD,
    RenderWorker,
    RenderWorkerError,
    pack_frame,
    pack_request,
    parse_frame_head,
    parse_request,
)

pytestmark = [
    pytest.mark.timeout(180),
    pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's"),
]


@pytest.fixture(scope="module")
def worker():
    with RenderWorker().start() as w:
        w.wait_ready()
        yield w


@pytest.fixture(scope="module")
def spot():
    from sgi.codec.mesh import load_mesh

    mesh = load_mesh(SPOT)
    return mesh.unit_vertices, mesh.faces


def _rgb(png: bytes) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)


def _decoded(h: int = 48, w: int = 48):
    """A grid-only decode of a bumpy ellipsoid's ``h x w`` geometry image."""
    from sgi.codec.geometry_image import grid_mesh
    from sgi.codec.mesh import Normalization
    from sgi.codec.model import DecodedModel

    theta = np.pi * (np.arange(h) + 0.5) / h
    phi = 2 * np.pi * np.arange(w) / w
    t, p = np.meshgrid(theta, phi, indexing="ij")
    xyz = np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], -1)
    image = 0.5 + 0.3 * (1 + 0.05 * np.cos(5 * p))[..., None] * xyz * [1.0, 0.8, 0.6]
    vertices, faces = grid_mesh(image)
    image = vertices[: len(vertices) - 2].reshape(image.shape)
    header = {"grid_only": True, "layers": [{}, {}]}
    norm = Normalization(center=np.zeros(3), scale=1.0)
    return DecodedModel("sgi", vertices, faces, image, norm, 1, header)


# --------------------------------------------------------------------------- the protocol


def test_a_request_round_trips_and_broken_frames_are_refused():
    rng = np.random.default_rng(0)
    vertices = rng.random((7, 3))
    faces = rng.integers(0, 7, (5, 3))
    faces[0] = [6, 0, 1]
    frame = pack_request(vertices, faces, (64, 48), (0.0, 0.6, 0.8))
    head_len, body_len = parse_frame_head(frame[: FRAME_HEAD.size])
    header = json.loads(frame[FRAME_HEAD.size : FRAME_HEAD.size + head_len])
    body = frame[FRAME_HEAD.size + head_len :]
    assert len(body) == body_len == 12 * (7 + 5)
    v, f, size, view = parse_request(header, body)
    np.testing.assert_array_equal(v, vertices.astype(np.float32))
    np.testing.assert_array_equal(f, faces)
    assert size == (64, 48) and view == (0.0, 0.6, 0.8)
    with pytest.raises(RenderWorkerError, match="bad magic"):
        parse_frame_head(b"XXXX" + frame[4 : FRAME_HEAD.size])
    with pytest.raises(RenderWorkerError, match="too large"):
        parse_frame_head(FRAME_HEAD.pack(b"SGRW", 1 << 20, 0))
    with pytest.raises(RenderWorkerError, match="body bytes"):
        parse_request(header, body[:-1])
    with pytest.raises(RenderWorkerError, match=r"a face index outside 0\.\.5"):
        parse_request({**header, "vertices": 6, "faces": 5}, body[12:])
    with pytest.raises(RenderWorkerError, match="bad header"):
        parse_request({"size": [1, 1]}, b"")
    assert pack_frame({"ok": True})[:4] == b"SGRW"


# --------------------------------------------------------------------------- the pictures


def test_the_child_draws_what_an_in_process_render_draws(worker, spot):
    from sgi.render import render_mesh, view_direction

    vertices, faces = spot
    view = tuple(view_direction(30.0, 20.0))
    frame = worker.render(vertices, faces, (320, 240), view)
    got = _rgb(frame.png)
    assert got.shape == (240, 320, 3)
    # The child draws the float32 vertices it was sent: the same picture, to the bit.
    same = render_mesh(
        vertices.astype(np.float32).astype(float), faces, (320, 240), view_direction=view
    )
    np.testing.assert_array_equal(got, same)
    # Against the float64 mesh: float32's rounding (6e-8 of the cube) moves edge pixels at most.
    full = render_mesh(vertices, faces, (320, 240), view_direction=view).astype(int)
    covered = (full < 250).any(-1)
    assert covered.mean() > 0.1
    off = (np.abs(got - full).max(-1) > 16).sum() / covered.sum()
    assert off < 1e-3, off
    assert frame.render_seconds > 0 and frame.png_seconds > 0
    assert 50 < worker.peak_rss_mb < 1024


def test_a_mesh_the_child_cannot_draw_is_an_error_and_the_child_stays_up(worker, spot):
    vertices, faces = spot
    bad = faces.copy()
    bad[0, 0] = len(vertices) + 5
    with pytest.raises(RenderWorkerError, match="render failed: .*outside"):
        worker.render(vertices, bad, (64, 48))
    assert worker.error is None
    assert _rgb(worker.render(vertices, faces, (64, 48)).png).shape == (48, 64, 3)


# --------------------------------------------------------------------------- no hang, no orphan


def test_a_hung_child_is_killed_after_the_timeout_and_later_renders_fail_at_once(spot):
    vertices, faces = spot
    with RenderWorker(render_timeout=1.0).start() as w:
        w.wait_ready()
        os.kill(w.pid, signal.SIGSTOP)
        t0 = time.monotonic()
        with pytest.raises(RenderWorkerError, match="more than 1 s to render; killed"):
            w.render(vertices, faces, (64, 48))
        assert time.monotonic() - t0 < 30  # the timeout, not a hang (generous for a loaded machine)
        assert w.proc.returncode == -signal.SIGKILL  # killed and reaped
        with pytest.raises(RenderWorkerError, match="more than 1 s"):
            w.render(vertices, faces, (64, 48))


def test_a_child_that_cannot_start_is_an_error_not_a_hang(monkeypatch):
    # An interpreter that exits at once stands in for a renderer that crashes on import.
    monkeypatch.setattr(sys, "executable", "/bin/false")
    w = RenderWorker().start()
    with pytest.raises(RenderWorkerError, match=r"ended \(exit status 1\) to start"):
        w.wait_ready()
    w.close()


def test_the_child_dies_with_a_client_killed_by_sigkill(tmp_path):
    from bench.reliability import orphans_after_kill

    # The real client, asking a port where nothing listens: it starts its render
    # child first of all and then waits for its request's answer.
    argv = [sys.executable, "-m", "sgi.client.cli", "--server", "127.0.0.1:9", "--model", "m"]
    argv += ["--out", str(tmp_path / "out"), "--deadline", "60s", "--quiet"]
    parent = subprocess.Popen(
        argv,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    result = orphans_after_kill(
        parent, lambda c: any("sgi.client.render_worker" in x for x in c.values())
    )
    # The render child, and at moments a short-lived helper of its own (PyOpenGL's
    # library lookup runs ldconfig: CI at ee5980e caught two): none outlives the client.
    assert result["children"] >= 1 and result["survivors"] == [], result
    assert result["alive_after_s"] is not None


def test_a_client_interrupted_by_ctrl_c_ends_and_reaps_its_child(tmp_path):
    from bench.reliability import _alive, descendants

    argv = [sys.executable, "-m", "sgi.client.cli", "--server", "127.0.0.1:9", "--model", "m"]
    argv += ["--out", str(tmp_path / "out"), "--deadline", "60s", "--quiet"]
    client = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    end = time.monotonic() + 60
    while not (children := descendants(client.pid)) and time.monotonic() < end:
        time.sleep(0.02)
    (child,) = children
    time.sleep(0.5)  # the child in its warm-up, the client awaiting it
    client.send_signal(signal.SIGINT)  # what a terminal's Ctrl-C sends the client (not the
    _, stderr = client.communicate(timeout=60)  # child: it runs in a process group of its own)
    assert client.returncode == 130, stderr
    assert "Traceback" not in stderr
    assert not _alive(child)


# --------------------------------------------------------------------------- the writer's truth


def test_a_child_killed_mid_run_costs_the_renders_not_the_meshes_or_the_summary(tmp_path):
    from sgi.client.cli import EXIT_FAILED, exit_status
    from sgi.client.refine import RefinementWriter

    decoded = _decoded()
    writer = RefinementWriter(tmp_path, started=time.monotonic(), render_size=(96, 72))
    first, png = writer.write(decoded, 1)
    assert png is not None and first.render_error is None
    assert (tmp_path / first.png).read_bytes() == png
    os.kill(writer.renderer.pid, signal.SIGKILL)
    second, png = writer.write(decoded, 2, final=True)
    assert png is None and second.png is None
    assert "killed by SIGKILL" in second.render_error
    assert (tmp_path / second.ply).stat().st_size > 0 and (tmp_path / second.glb).stat().st_size > 0
    lines = [json.loads(x) for x in (tmp_path / "progress.jsonl").read_text().splitlines()]
    assert [x["render_error"] is None for x in lines] == [True, False]
    summary = writer.finish({"model": "m"})
    assert summary["renders_missing"] == 1 and "killed by SIGKILL" in summary["render_error"]
    assert summary["final_mesh"] == second.ply and summary["time_to_first_preview"] is not None
    assert json.loads((tmp_path / "summary.json").read_text()) == summary

    class Session:
        manifest, close_reason = object(), ""

    status, reason = exit_status(summary, Session())
    assert status == EXIT_FAILED and "1 of 2 refinements have no render" in reason
