"""Offscreen renders: the camera frames the model, the view turns it, and ``--view`` is checked."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from sgi.render import DEFAULT_VIEW, FILL, fit_camera, parse_view, render_mesh, view_direction


def silhouette(pixels: np.ndarray) -> tuple[int, int, int, int]:
    """Rows and columns (top, bottom, left, right) of the pixels that are not background white."""
    drawn = (pixels < 250).any(axis=2)
    rows, cols = np.flatnonzero(drawn.any(axis=1)), np.flatnonzero(drawn.any(axis=0))
    return rows[0], rows[-1], cols[0], cols[-1]


def slab(extents) -> tuple[np.ndarray, np.ndarray]:
    box = trimesh.creation.box(extents=extents)
    return np.asarray(box.vertices, float) + [3.0, -2.0, 5.0], np.asarray(box.faces, np.int64)


def test_view_direction_is_a_unit_vector_at_the_named_angles():
    assert np.allclose(view_direction(0, 0), [0, 0, -1])
    assert np.allclose(view_direction(90, 0), [1, 0, 0])
    assert np.allclose(view_direction(0, 90), [0, 1, 0])
    rng = np.random.default_rng(0)
    for az, el in zip(rng.uniform(-360, 360, 20), rng.uniform(-90, 90, 20), strict=True):
        d = view_direction(az, el)
        assert np.isclose(np.linalg.norm(d), 1) and np.isclose(np.degrees(np.arcsin(d[1])), el)


def test_parse_view_takes_azimuth_comma_elevation_and_refuses_the_rest():
    assert parse_view("30,20") == (30.0, 20.0) == DEFAULT_VIEW
    assert parse_view("-45.5,0") == (-45.5, 0.0)
    for bad in ("30", "30 20", "a,b", "1,2,3", "0,91", "nan,0", ""):
        with pytest.raises(ValueError):
            parse_view(bad)


def test_fit_camera_puts_every_vertex_in_the_frustum_and_the_farthest_on_the_margin():
    rng = np.random.default_rng(1)
    V = rng.normal(size=(500, 3)) * [3.0, 1.0, 0.5] + [10.0, -4.0, 2.0]
    aspect, yfov = 640 / 480, np.pi / 6
    for direction in (view_direction(30, 20), view_direction(200, -50), np.array([0, 0, 1.0])):
        pose = fit_camera(V, direction, np.array([0, 1.0, 0]), aspect, yfov)
        # In camera coordinates the camera looks down -z.
        local = (V - pose[:3, 3]) @ pose[:3, :3]
        depth = -local[:, 2]
        assert depth.min() > 0
        x = np.abs(local[:, 0] / depth) / (np.tan(yfov / 2) * aspect)
        y = np.abs(local[:, 1] / depth) / np.tan(yfov / 2)
        assert max(x.max(), y.max()) <= FILL + 1e-9
        assert np.isclose(max(x.max(), y.max()), FILL)
        assert np.allclose(pose[:3, 2], direction / np.linalg.norm(direction))


def test_a_render_fills_the_frame_and_turns_with_the_view():
    # A slab 2 wide (x), 1 high (y), 0.1 deep (z), far from the origin.
    V, F = slab((2.0, 1.0, 0.1))
    width, height = 320, 240
    front = render_mesh(V, F, size=(width, height), view_direction=view_direction(0, 0))
    top, bottom, left, right = silhouette(front)
    # 2:1 and fitted to the width (the narrower side for a 2:1 picture in 4:3).
    assert (right - left + 1) / width == pytest.approx(FILL, abs=0.03)
    assert (right - left) / (bottom - top) == pytest.approx(2.0, rel=0.08)
    assert (left + right) / 2 == pytest.approx(width / 2, abs=3)
    assert (top + bottom) / 2 == pytest.approx(height / 2, abs=3)
    side = render_mesh(V, F, size=(width, height), view_direction=view_direction(90, 0))
    top, bottom, left, right = silhouette(side)
    # From +x the slab is 0.1 wide and 1 high, fitted to the height.
    assert (bottom - top + 1) / height == pytest.approx(FILL, abs=0.03)
    assert (right - left) / (bottom - top) < 0.2


def test_sgi_render_takes_a_view_and_refuses_a_bad_one(tmp_path):
    from sgi.tools.cli import main

    out = tmp_path / "spot.png"
    assert main(["render", "--size", "64", "48", "--view", "90,10", "-o", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(SystemExit) as exit_:
        main(["render", "--view", "0,100", "-o", str(tmp_path / "no.png")])
    assert exit_.value.code == 2 and not (tmp_path / "no.png").exists()
