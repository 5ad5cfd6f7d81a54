"""Shared test helpers: one way to find the real meshes, one way to build small ones."""

from __future__ import annotations

import os
import signal
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]

# The tests of Ctrl-C (a service stopped by SIGINT, an interrupted client) need
# children that can receive it.  A suite started in the background by a shell
# without job control (`nohup ./scripts/test.sh &`) inherits SIGINT ignored, and
# every child it starts would keep it ignored across exec (at 74d2102: three
# tests of tools.launch ended by SIGTERM, one client ran to its own end).  A
# handler of our own is reset to the default across exec, as in a terminal.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)
SHARED_MESHES = Path(os.environ.get("SGI_SHARED_MESHES", REPO.parent / "shared" / "meshes"))
SPOT = REPO / "common" / "data" / "spot.ply"


def shared_mesh_path(name: str) -> Path:
    """Path of a mesh in ../shared/meshes (spot is also bundled in data/)."""
    if name == "spot":
        return SPOT
    matches = sorted(SHARED_MESHES.glob(f"{name}*.ply"))
    if not matches:
        pytest.skip(f"{name} mesh not found in {SHARED_MESHES}")
    return matches[0]


@pytest.fixture(scope="session")
def load_shared():
    """``load_shared(name) -> Mesh`` for spot, armadillo, nefertiti (cached per session)."""
    from sgi.codec.mesh import load_mesh

    cache = {}

    def load(name: str):
        if name not in cache:
            cache[name] = load_mesh(shared_mesh_path(name))
        return cache[name]

    return load


@pytest.fixture
def cache_dir(tmp_path, monkeypatch):
    """An empty eigenpair cache for the test, so no test reads another's entries."""
    path = tmp_path / "cache"
    monkeypatch.setenv("SGI_CACHE_DIR", str(path))
    return path


@pytest.fixture(scope="session")
def dask_scheduler(tmp_path_factory):
    """The address ``tcp://127.0.0.1:PORT`` of a ``dask scheduler`` with two ``dask worker``
    processes (one thread each), as the compose profile runs them, started once for the
    session's ``--scheduler`` tests and stopped at its end.

    The workers' eigenpair and encode caches are a folder of their own
    (``SGI_CACHE_DIR``), empty at the start; their scratch space is another.
    """
    import json
    import subprocess
    import sys
    import time

    dask = Path(sys.executable).with_name("dask")
    if not dask.exists():
        pytest.skip("no dask command next to this interpreter")
    root = tmp_path_factory.mktemp("dask-cluster")
    info = root / "scheduler.json"
    env = {**os.environ, "SGI_CACHE_DIR": str(root / "cache")}
    quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL, "env": env, "cwd": root}
    scheduler = [dask, "scheduler", "--host", "127.0.0.1", "--port", "0"]
    started = [subprocess.Popen([*scheduler, "--scheduler-file", info, "--no-dashboard"], **quiet)]
    try:
        deadline = time.monotonic() + 120
        while not info.exists() and time.monotonic() < deadline:
            time.sleep(0.2)
        address = json.loads(info.read_text())["address"]
        for _ in range(2):
            worker = [dask, "worker", address, "--nthreads", "1", "--no-dashboard"]
            started.append(subprocess.Popen(worker, **quiet))
        from distributed import Client

        with Client(address, timeout=60) as client:
            client.wait_for_workers(2, timeout=180)
        yield address
    finally:
        for p in reversed(started):
            p.terminate()
        for p in reversed(started):
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()


def icosphere(subdivisions: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit sphere mesh ``(V (n, 3), F (m, 3))`` with outward orientation."""
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    return np.asarray(sphere.vertices, float), np.asarray(sphere.faces, np.int64)


def star_body(arms: int = 5, length: float = 2.5, radius: float = 0.22):
    """A closed genus-0 star: a sphere pushed out along five directions into thin arms."""
    V, F = icosphere(5)
    import trimesh

    dirs = trimesh.creation.icosphere(subdivisions=0).vertices[:arms]
    dirs = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    cos = V @ dirs.T
    best = cos.argmax(axis=1)
    c = cos[np.arange(len(V)), best]
    # Points within an angle of an arm's axis move out along it: a thin limb.
    threshold = np.cos(radius)
    t = np.clip((c - threshold) / (1 - threshold), 0, 1)
    r = 1 + length * t**0.5
    return V * r[:, None], F
