"""sgi demo's figures of each refinement: its quality against the original; the contact sheet."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import SPOT, icosphere
from PIL import Image

from sgi.codec.mesh import load_mesh, mesh_from_arrays, save_mesh
from sgi.tools.studies.demo import (
    _bytes_received,
    _mean_datagram_bytes,
    contact_captions,
    quality_label,
    refinement_quality,
    write_contact_sheet,
)


def test_quality_of_a_refinement_with_the_originals_connectivity_is_d_r_and_d_h(tmp_path):
    spot = load_mesh(SPOT)
    save_mesh(tmp_path / "same.ply", spot.vertices, spot.faces)
    exact = refinement_quality(spot, tmp_path / "same.ply")
    # A rigid shift by 0.003 of the unit cube along x: d_r is exactly that, and the
    # cotangent-Laplacian vectors do not move (they are translation invariant).
    shift = spot.normalization.lengths_from_unit(0.003)
    save_mesh(tmp_path / "shifted.ply", spot.vertices + [shift, 0.0, 0.0], spot.faces)
    shifted = refinement_quality(spot, tmp_path / "shifted.ply")
    # Noise changes the curvature: d_H is no longer 0, and its dB figure is finite.
    rng = np.random.default_rng(0)
    noisy_vertices = spot.vertices + rng.normal(0, shift / 3, spot.vertices.shape)
    save_mesh(tmp_path / "noisy.ply", noisy_vertices, spot.faces)
    noisy = refinement_quality(spot, tmp_path / "noisy.ply")
    assert exact["d_r"] < 1e-6 and exact["d_H"] < 1e-6
    assert shifted["d_r"] == pytest.approx(0.003, rel=1e-4) and shifted["d_H"] < 1e-6
    assert noisy["d_H"] > 1e-4 and np.isfinite(noisy["curvature_db"])
    assert noisy["curvature_db"] == pytest.approx(10 * np.log10(1 / noisy["d_H"]))
    assert quality_label(noisy) == f"d_H {noisy['curvature_db']:.1f} dB"
    assert refinement_quality(spot, tmp_path / "missing.ply") == {}


def test_quality_of_a_grid_refinement_is_the_surface_distance(tmp_path):
    V, F = icosphere(4)
    original = mesh_from_arrays(V, F)
    # Another triangulation of a sphere 1 % larger: about 1 % of the radius away
    # (the unit cube's radius is 0.5, so 0.005), never the same faces.
    V3, F3 = icosphere(3)
    save_mesh(tmp_path / "grid.ply", V3 * 1.01, F3)
    figures = refinement_quality(original, tmp_path / "grid.ply")
    assert set(figures) == {"p2s_rms", "hausdorff"}
    assert 0.003 < figures["p2s_rms"] < 0.007 and figures["hausdorff"] >= figures["p2s_rms"]
    assert quality_label(figures).startswith("p2s ")
    assert quality_label({}) == ""


def test_bytes_are_the_clients_count_or_an_estimate_from_the_servers_log(tmp_path):
    log = tmp_path / "server.log"
    log.write_text(
        'model 1/1: spot.ply\n{"session": "x", "bytes_sent": 10000, "packets_sent": 8}\n'
    )
    datagram = _mean_datagram_bytes(log)
    assert datagram == 1250.0
    assert _bytes_received({"packets_received": 4}, datagram) == {"bytes": 5000, "exact": False}
    exact = {"packets_received": 4, "bytes_received": 4321}
    assert _bytes_received(exact, datagram) == {"bytes": 4321, "exact": True}
    assert _mean_datagram_bytes(tmp_path / "none.log") is None
    assert _bytes_received({"packets_received": 4}, None) == {}


def test_the_contact_sheet_puts_every_refinement_side_by_side_with_its_figures(tmp_path):
    colors = [(200, 40, 40), (40, 160, 60), (40, 60, 210)]
    records = []
    for k, color in enumerate(colors, start=1):
        Image.new("RGB", (160, 120), color).save(tmp_path / f"refine-{k:02d}.png")
        records.append(
            {
                "index": k,
                "png": f"refine-{k:02d}.png",
                "layers_complete": k,
                "layers_total": 3,
                "seconds": 1.5 * k,
                "packets_received": 10 * k,
                "slices_concealed": 3 if k == 1 else 0,
                "bytes": {"bytes": 12000 * k, "exact": False},
                "quality": {"curvature_db": 20.0 + k},
            }
        )
    records.append({**records[-1], "index": 4, "png": "refine-04.png"})  # no file: left out
    assert write_contact_sheet(tmp_path, records) == "contact.png"
    sheet = np.asarray(Image.open(tmp_path / "contact.png").convert("RGB"), int)
    caption = sheet.shape[0] - 120
    assert sheet.shape[1] == 3 * 160 and caption > 40
    for k, color in enumerate(colors):
        panel = sheet[caption:, k * 160 + 2 : (k + 1) * 160]
        assert np.abs(panel - color).max() == 0  # the render itself, unscaled
        text = sheet[:caption, k * 160 + 2 : (k + 1) * 160]
        assert (text.sum(axis=2) < 300).mean() > 0.01  # a caption was written
    first, second = contact_captions(records[0])
    assert first == "refinement 1: 1/3 layers at 1.50 s"
    assert second == "10 packets, ~12.0 kB, d_H 21.0 dB, 3 slices concealed"
    assert write_contact_sheet(tmp_path / "nothing", []) is None


def test_the_demo_checks_its_split_before_anything_starts(tmp_path):
    import subprocess
    import sys

    out = tmp_path / "demo"
    for shares in (["0.5", "0.5", "0.5"], ["0", "0.5", "0.5"], ["0.6", "0.6", "-0.2"]):
        proc = subprocess.run(
            [sys.executable, "-m", "sgi.tools.cli", "demo", "--out", str(out), "--split", *shares],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert proc.returncode == 2, proc.stderr
        assert proc.stderr.strip().splitlines() == [
            "sgi demo: error: --split needs 3 shares >= 0 adding up to 1, the first > 0; "
            f"got {' '.join(f'{float(x):g}' for x in shares)}"
        ]
        assert not out.exists()


def test_the_demo_checks_its_view_and_turntable_before_anything_starts(tmp_path):
    import subprocess
    import sys

    out = tmp_path / "demo"
    for bad, message in (
        (["--view", "0,100"], "argument --view: the elevation of a view is within -90..90"),
        (["--turntable", "0"], "--turntable must be 1..360 frames, not 0"),
    ):
        proc = subprocess.run(
            [sys.executable, "-m", "sgi.tools.cli", "demo", "--out", str(out), *bad],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert proc.returncode == 2, proc.stderr
        assert message in proc.stderr.strip().splitlines()[-1]
        assert not out.exists()


def test_the_demo_looks_at_the_front_of_its_mesh_unless_told(tmp_path):
    # Issue 16: the renders find the model's front; Spot's is the default view.
    import trimesh

    from sgi.codec.mesh import DEFAULT_MESH, save_mesh
    from sgi.render import DEFAULT_VIEW, front_view
    from sgi.tools.studies.demo import demo_view

    assert demo_view(DEFAULT_MESH) == DEFAULT_VIEW
    cone = trimesh.creation.cone(radius=1.0, height=2.0, sections=24)
    V, F = np.asarray(cone.vertices, float), np.asarray(cone.faces, np.int64)
    save_mesh(tmp_path / "cone.ply", V, F)
    assert demo_view(tmp_path / "cone.ply") == pytest.approx(front_view(V, F), abs=1e-6)
