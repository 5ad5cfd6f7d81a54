"""The demo's shipped Spot (issue 16): used only while it is what the server would encode now.

``sgi/data/spot.sgi`` is Spot encoded as ``sgi demo``'s server encodes it, and
``spot.sgi.json`` records what that encode depended on.  The fast tests hold
the record against the server's own option code and the file's hash; the slow
one encodes Spot afresh and compares the bytes, so a change in the codec that
changes the encode fails here until ``python -m sgi.tools.studies.demo
--refresh`` rewrites the file.
"""

from __future__ import annotations

import fnmatch
import hashlib
import json
import os
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from sgi.codec.container import read_container
from sgi.codec.mesh import DEFAULT_MESH
from sgi.tools.studies import demo

REPO = Path(__file__).resolve().parents[1]
REFRESH = "python -m sgi.tools.studies.demo --refresh (or scripts/refresh_demo_model.sh)"


def demo_arguments(bpp=demo.DEMO_BPP, split=demo.DEMO_SPLIT, search=False) -> list[str]:
    return demo.server_encode_arguments(bpp, split, search)


def test_the_shipped_fingerprint_is_what_the_server_would_use_now():
    recorded = json.loads(demo.SHIPPED_FINGERPRINT.read_text())
    now = demo.encode_fingerprint(DEFAULT_MESH, demo_arguments())
    assert {k: v for k, v in recorded.items() if k != "sgi_sha256"} == now, f"stale: {REFRESH}"
    data = demo.SHIPPED_MODEL.read_bytes()
    assert hashlib.sha256(data).hexdigest() == recorded["sgi_sha256"], f"damaged: {REFRESH}"
    assert demo.shipped_model(DEFAULT_MESH, demo_arguments()) == (demo.SHIPPED_MODEL, "")
    # A grid-only model of three layers in the recorded format, as the server would serve.
    container = read_container(demo.SHIPPED_MODEL)
    assert container.version == recorded["format_version"]
    assert container.header.get("grid_only") is True
    assert len(container.header["layers"]) == 3


def test_the_server_options_reach_the_fingerprint():
    options = demo.encode_fingerprint(DEFAULT_MESH, demo_arguments())["encode_options"]
    assert options[options.index("--bpp") + 1] == repr(demo.DEMO_BPP)
    split = options[options.index("--split") + 1 : options.index("--split") + 4]
    assert [float(x) for x in split] == list(demo.DEMO_SPLIT)
    searched = demo.encode_fingerprint(DEFAULT_MESH, demo_arguments(search=True))
    assert "--split" not in searched["encode_options"]


def test_another_budget_split_mesh_or_format_leaves_the_shipped_model_unused(tmp_path, monkeypatch):
    path, why = demo.shipped_model(DEFAULT_MESH, demo_arguments(bpp=8.0))
    assert path is None and why.startswith("the shipped spot.sgi is stale: its encode_options")
    assert "\n" not in why
    path, why = demo.shipped_model(DEFAULT_MESH, demo_arguments(search=True))
    assert path is None and "encode_options" in why
    # Another mesh: nothing is shipped for it, and nothing needs saying.
    other = tmp_path / "other.ply"
    other.write_bytes(DEFAULT_MESH.read_bytes().replace(b"2930", b"2931", 1))
    assert demo.shipped_model(other, demo_arguments()) == (None, "")
    # The same mesh under another name is the same model.
    same = tmp_path / "cow.ply"
    same.write_bytes(DEFAULT_MESH.read_bytes())
    assert demo.shipped_model(same, demo_arguments())[0] == demo.SHIPPED_MODEL
    # A fingerprint of another format version, then a file that is not the one recorded.
    recorded = json.loads(demo.SHIPPED_FINGERPRINT.read_text())
    fingerprint = tmp_path / "spot.sgi.json"
    fingerprint.write_text(json.dumps({**recorded, "format_version": 2}))
    monkeypatch.setattr(demo, "SHIPPED_FINGERPRINT", fingerprint)
    path, why = demo.shipped_model(DEFAULT_MESH, demo_arguments())
    assert path is None and "its format_version is 2" in why
    fingerprint.write_text(json.dumps(recorded))
    model = tmp_path / "spot.sgi"
    model.write_bytes(demo.SHIPPED_MODEL.read_bytes()[:-1] + b"\0")
    monkeypatch.setattr(demo, "SHIPPED_MODEL", model)
    assert demo.shipped_model(DEFAULT_MESH, demo_arguments()) == (
        None,
        "the shipped spot.sgi does not match its recorded SHA-256",
    )
    model.unlink()
    path, why = demo.shipped_model(DEFAULT_MESH, demo_arguments())
    assert path is None and why.startswith("no usable shipped spot.sgi")


def test_the_shipped_model_and_its_fingerprint_are_package_data():
    setuptools = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
    patterns = setuptools["package-data"]["sgi.data"]
    for path in (demo.SHIPPED_MODEL, demo.SHIPPED_FINGERPRINT):
        assert any(fnmatch.fnmatch(path.name, p) for p in patterns), (path.name, patterns)


def test_check_says_current_and_exits_0():
    proc = subprocess.run(
        [sys.executable, "-m", "sgi.tools.studies.demo", "--check"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert proc.stdout.strip() == f"{demo.SHIPPED_MODEL}: current"


@pytest.mark.slow
def test_the_shipped_model_is_byte_for_byte_a_fresh_encode(cache_dir, tmp_path):
    # cache_dir: an empty eigenpair cache, so the encode solves from nothing.
    from sgi.tools.cli import main

    options = json.loads(demo.SHIPPED_FINGERPRINT.read_text())["encode_options"]
    fresh = tmp_path / "spot.sgi"
    assert main(["encode", str(DEFAULT_MESH), "-o", str(fresh), *options]) == 0
    assert fresh.read_bytes() == demo.SHIPPED_MODEL.read_bytes(), (
        f"the shipped model is not what Spot encodes to now: {REFRESH}"
    )


@pytest.mark.slow
def test_a_cold_demo_serves_the_shipped_model_and_writes_the_final_turntable(tmp_path):
    from sgi.codec.mesh import read_mesh_arrays
    from sgi.codec.png import decode_png
    from sgi.render import render_turntable

    out = tmp_path / "demo"
    env_cache = tmp_path / "cache"
    proc = subprocess.run(
        [sys.executable, "-m", "sgi.tools.cli", "demo", "--out", str(out)]
        + ["--preview-linger", "0s", "--turntable", "4", "--view=-40,25", "--json"],
        capture_output=True,
        text=True,
        timeout=600,
        env={**os.environ, "SGI_CACHE_DIR": str(env_cache)},
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout)
    assert result["shipped_model"] is True
    assert "the shipped spot.sgi" in proc.stderr
    server_log = (out / "logs" / "server.log").read_text()
    assert "encoding" not in server_log and "eigen" not in server_log
    assert not (env_cache / "harmonics").exists()  # no eigenpair was solved
    turntable = result["turntable"]
    assert turntable["animation"] == "turntable.png"
    assert turntable["frames"] == [f"turntable-0{k}.png" for k in range(4)]
    records = [json.loads(line) for line in (out / "progress.jsonl").read_text().splitlines()]
    final = out / records[-1]["ply"]
    vertices, faces = read_mesh_arrays(final)
    first, _ = decode_png((out / "turntable-00.png").read_bytes())
    expected = render_turntable(vertices, faces, 4, first.shape[1::-1], -40.0, 25.0)[0]
    assert np.array_equal(first, expected)
