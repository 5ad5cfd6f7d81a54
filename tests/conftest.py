"""Shared test helpers: one way to find the real meshes, one way to build small ones."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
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


def icosphere(subdivisions: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit sphere mesh ``(V (n, 3), F (m, 3))`` with outward orientation."""
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    return np.asarray(sphere.vertices, float), np.asarray(sphere.faces, np.int64)
