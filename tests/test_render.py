"""Offscreen renders: the camera frames the model, the view turns it, and ``--view`` is checked."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from sgi.render import (
    DEFAULT_VIEW,
    FILL,
    fit_camera,
    parse_view,
    render_mesh,
    render_turntable,
    turntable_azimuths,
    turntable_frame,
    view_direction,
)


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


def drawn(pixels: np.ndarray) -> np.ndarray:
    """``(h, w) bool``: the pixels that are not background white."""
    return (pixels < 250).any(axis=2)


def turned_about_y(V: np.ndarray, degrees: float, centre: np.ndarray) -> np.ndarray:
    """``V`` turned about the y axis through ``centre``, the way a camera's azimuth goes back."""
    a = np.radians(degrees)
    rotation = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    return (V - centre) @ rotation.T + centre


def test_turntable_azimuths_go_once_round_from_the_start():
    assert np.allclose(turntable_azimuths(4, 30.0), [30, 120, 210, 300])
    assert np.allclose(np.diff(turntable_azimuths(36, -10.0)), 10.0)


def test_turntable_frame_k_is_the_view_from_start_plus_360k_over_n_and_the_model_turned_back(
    load_shared,
):
    spot = load_shared("spot")
    V, F = spot.vertices, spot.faces
    n, start, elevation, size = 4, 30.0, 20.0, (96, 72)
    frames = render_turntable(V, F, n, size, start, elevation)
    assert len(frames) == n and all(f.shape == (72, 96, 3) for f in frames)
    frame = turntable_frame(V, n)
    centre = (V.min(axis=0) + V.max(axis=0)) / 2
    for k, picture in enumerate(frames):
        azimuth = start + 360.0 * k / n
        # Exactly the render from that azimuth, on the turntable's framing.
        alone = render_mesh(
            V, F, size=size, view_direction=view_direction(azimuth, elevation), frame=frame
        )
        assert np.array_equal(picture, alone)
        # And, as a camera turned by t sees what the start's camera sees of the model
        # turned by -t: the start's view of the turned model (the framing is the same
        # set of points after a turn of whole steps).
        turned = turned_about_y(V, 360.0 * k / n, centre)
        back = render_mesh(
            turned, F, size=size, view_direction=view_direction(start, elevation), frame=frame
        )
        a, b = drawn(picture), drawn(back)
        assert (a & b).sum() / (a | b).sum() > 0.99
        # The frames differ from each other: they are not one view n times.
        if k:
            other = drawn(frames[0])
            assert (a & other).sum() / (a | other).sum() < 0.95


def test_a_turntable_keeps_its_camera_and_fits_the_model_in_every_view(load_shared):
    spot = load_shared("spot")
    V = spot.unit_vertices
    n, aspect = 12, 4 / 3
    frame = turntable_frame(V, n)
    up = np.array([0.0, 1.0, 0.0])
    poses = [fit_camera(frame, view_direction(a, 20.0), up, aspect) for a in turntable_azimuths(n)]
    centre = (V.min(axis=0) + V.max(axis=0)) / 2
    # The camera goes round the up axis at one height and one distance: no zoom.
    radii = [np.linalg.norm((p[:3, 3] - centre)[[0, 2]]) for p in poses]
    heights = [p[1, 3] for p in poses]
    assert np.ptp(radii) < 1e-9 * max(radii) and np.ptp(heights) < 1e-9
    widest = 0.0
    for pose in poses:
        local = (V - pose[:3, 3]) @ pose[:3, :3]
        depth = -local[:, 2]
        tan_y = np.tan(np.pi / 12)
        reach = max(
            (np.abs(local[:, 0]) / depth).max() / (tan_y * aspect),
            (np.abs(local[:, 1]) / depth).max() / tan_y,
        )
        assert reach <= FILL + 1e-9  # every vertex in the frame, in every view
        widest = max(widest, reach)
    assert widest > 0.8 * FILL  # and the model is not lost in it


def test_sgi_render_turntable_writes_frames_in_order_and_the_animation(tmp_path, capsys):
    from PIL import Image

    from sgi.codec.png import decode_png
    from sgi.tools.cli import main

    out = tmp_path / "spin.png"
    assert main(["render", "--turntable", "3", "--size", "48", "40", "--json", "-o", str(out)]) == 0
    import json

    result = json.loads(capsys.readouterr().out)
    assert result["animation"] == str(out)
    assert result["frames"] == [str(tmp_path / f"spin-0{k}.png") for k in range(3)]
    from sgi.codec.mesh import DEFAULT_MESH, load_mesh

    spot = load_mesh(DEFAULT_MESH)
    expected = render_turntable(spot.vertices, spot.faces, 3, (48, 40), *DEFAULT_VIEW)
    for path, picture in zip(result["frames"], expected, strict=True):
        pixels, _ = decode_png(open(path, "rb").read())
        assert np.array_equal(pixels, picture)
    with Image.open(out) as animation:
        assert animation.n_frames == 3
        for k in range(3):
            animation.seek(k)
            assert np.array_equal(np.asarray(animation.convert("RGB")), expected[k])
    for bad in (["--turntable", "0"], ["--turntable", "361"], ["--turntable", "3", "-o", "-"]):
        argv = ["render", "--size", "32", "32", *bad]
        if "-o" not in bad:
            argv += ["-o", str(tmp_path / "no.png")]
        assert main(argv) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "spin-00.png",
        "spin-01.png",
        "spin-02.png",
        "spin.png",
    ]


def test_sgi_render_o_dash_writes_the_png_to_stdout(tmp_path, capsysbinary):
    from sgi.tools.cli import main

    assert main(["render", "--size", "40", "32", "-o", str(tmp_path / "a.png")]) == 0
    capsysbinary.readouterr()
    assert main(["render", "--size", "40", "32", "-o", "-"]) == 0
    assert capsysbinary.readouterr().out == (tmp_path / "a.png").read_bytes()
    assert list(tmp_path.iterdir()) == [tmp_path / "a.png"]


# Issue 16: renders that find the model's front.  What each shared mesh's front
# is was read off renders of it from azimuths 0, 90, 180 and 270 (y up): Spot
# looks towards -z (azimuth 0), the koala, the scorpion (claws), the armadillo
# and Nefertiti towards +z (180).  The hand's palm and back are both fronts.
FRONTS = {"spot": 0.0, "koala-4k": 180.0, "scorpion-6k": 180.0, "armadillo-15k": 180.0}


def angle_between(a: float, b: float) -> float:
    return abs((a - b + 180.0) % 360.0 - 180.0)


@pytest.mark.parametrize(
    "name", [n if n == "spot" else pytest.param(n, marks=pytest.mark.slow) for n in sorted(FRONTS)]
)
def test_the_front_is_found_on_the_shared_meshes_and_turns_with_the_model(name, load_shared):
    from sgi.render import SYMMETRY_STEP, front_azimuth, front_view

    mesh = load_shared(name)
    V, F = mesh.unit_vertices, mesh.faces
    assert angle_between(front_azimuth(V, F), FRONTS[name]) <= 2 * SYMMETRY_STEP
    azimuth, elevation = front_view(V, F)
    assert angle_between(azimuth, FRONTS[name] + 30.0) <= 2 * SYMMETRY_STEP
    assert elevation == DEFAULT_VIEW[1]
    # Turned by 70 degrees about y (a direction at azimuth a goes to a + 70), the
    # model's front is found 70 degrees further round: the rule reads the shape,
    # not the axes.
    turned = turned_about_y(V, -70.0, (V.min(axis=0) + V.max(axis=0)) / 2)
    assert angle_between(front_azimuth(turned, F), FRONTS[name] + 70.0) <= 2 * SYMMETRY_STEP


def test_sgi_render_without_a_view_looks_at_the_front_and_a_view_overrides_it(tmp_path, capsys):
    from sgi.codec.mesh import DEFAULT_MESH
    from sgi.tools.cli import main

    out = tmp_path / "a.png"
    assert main(["render", str(DEFAULT_MESH), "--size", "64", "48", "-o", str(out), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["view"] == list(DEFAULT_VIEW)
    argv = ["render", str(DEFAULT_MESH), "--size", "64", "48", "-o", str(out), "--view=-5,10"]
    assert main([*argv, "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["view"] == [-5.0, 10.0]


@pytest.mark.slow
def test_sgi_render_finds_the_koalas_front_on_its_plus_z_side(tmp_path, capsys):
    from conftest import shared_mesh_path

    from sgi.tools.cli import main

    out = tmp_path / "a.png"
    koala = str(shared_mesh_path("koala-4k"))
    assert main(["render", koala, "--size", "64", "48", "-o", str(out), "--json"]) == 0
    assert angle_between(json.loads(capsys.readouterr().out)["view"][0], 210.0) <= 4.0
    argv = ["render", koala, "--size", "64", "48", "-o", str(out), "--view=-5,10", "--json"]
    assert main(argv) == 0
    assert json.loads(capsys.readouterr().out)["view"] == [-5.0, 10.0]


def test_sgi_render_size_takes_the_res_form(tmp_path):
    """``--size`` reads N or WxH as ``--res`` does (and the old ``W H`` pair); bad sizes exit 2."""
    from PIL import Image

    from sgi.tools.cli import main

    for argv, expected in ((["48x40"], (48, 40)), (["40"], (40, 40)), (["48", "40"], (48, 40))):
        out = tmp_path / f"{'-'.join(argv)}.png"
        assert main(["render", "--size", *argv, "-o", str(out)]) == 0
        with Image.open(out) as picture:
            assert picture.size == expected
    for bad in (["8x40"], ["40x5000"], ["40x"], ["1", "2", "3"]):
        assert main(["render", "--size", *bad, "-o", str(tmp_path / "no.png")]) == 2
    assert not (tmp_path / "no.png").exists()
