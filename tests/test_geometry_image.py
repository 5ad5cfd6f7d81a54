"""Geometry images: rasterization, image -> mesh both ways, the 16-bit GI (issue 3)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from sgi.codec.geometry_image import (
    GeometryImage,
    GeometryImageError,
    geometry_image,
    grid_faces,
    grid_mesh,
    normal_map,
    rasterize,
    resample,
    sample_bilinear,
)
from sgi.codec.mesh import analyze, load_mesh
from sgi.codec.metrics import compare
from sgi.codec.param import parameterize


@pytest.fixture(scope="module")
def spot_param(load_shared):
    mesh = load_shared("spot")
    return mesh, parameterize(mesh.unit_vertices, mesh.faces)


@pytest.mark.parametrize("res", [(64, 64), (37, 61), (366, 600)])
def test_every_pixel_is_covered_with_valid_barycentrics(spot_param, res):
    _, param = spot_param
    w, h = res
    raster = rasterize(param.face_uv, w, h)
    assert raster.shape == (h, w)
    assert (raster.face >= 0).all()
    assert (raster.bary >= 0).all()
    np.testing.assert_allclose(raster.bary.sum(axis=2), 1.0, atol=1e-12)


def test_resampling_reproduces_linear_signals_exactly(spot_param):
    # v is linear on every face of the rectangle, so its image is exact;
    # cos(2 pi u) is not linear but must be continuous across the seam.
    _, param = spot_param
    w, h = 200, 150
    image = resample(param, param.vertex_uv[:, 1], w, h)
    np.testing.assert_allclose(image, np.linspace(0, 1, h)[:, None] * np.ones(w), atol=1e-9)
    # u itself is linear per face modulo the period: unwrap against the column.
    raster = rasterize(param.face_uv, w, h)
    u_face = np.einsum("hwk,hwk->hw", raster.bary, param.face_uv[raster.face][..., 0])
    columns = np.arange(w) / w
    np.testing.assert_allclose(np.mod(u_face - columns + 0.5, 1.0) - 0.5, 0.0, atol=1e-9)


def test_bilinear_sampling_at_pixel_centres_and_across_the_seam():
    rng = np.random.default_rng(3)
    image = rng.normal(size=(5, 8, 2))
    i, j = np.meshgrid(np.arange(5), np.arange(8), indexing="ij")
    uv = np.stack([j.ravel() / 8, i.ravel() / 4], axis=1)
    np.testing.assert_allclose(sample_bilinear(image, uv), image.reshape(-1, 2), atol=1e-12)
    # Halfway between the last column and the first one.
    mid = sample_bilinear(image, np.array([[7.5 / 8, 0.0]]))
    np.testing.assert_allclose(mid[0], (image[0, 7] + image[0, 0]) / 2, atol=1e-12)


def test_grid_mesh_is_closed_genus_zero(spot_param):
    mesh, param = spot_param
    image = resample(param, mesh.unit_vertices[param.cut.kept], 64, 48)
    V, F = grid_mesh(image)
    report = analyze(V, F)
    assert report.boundary_loops == 0
    assert report.components == 1
    assert report.non_manifold_edges == 0 and report.non_manifold_vertices == 0
    assert report.inconsistent_edges == 0
    assert report.genus == 0
    assert len(F) == len(grid_faces(64, 48)) == 2 * 64 * 47 + 2 * 64
    # Outward orientation: positive signed volume.
    a, b, c = (V[F[:, k]] for k in range(3))
    assert np.einsum("ij,ij->i", a, np.cross(b, c)).sum() > 0


def test_lossless_gi_round_trip_on_spot(spot_param):
    mesh, param = spot_param
    V = mesh.unit_vertices
    diag = np.linalg.norm(V.max(axis=0) - V.min(axis=0))
    errors = []
    for res in (256, 512):
        gi = geometry_image(param, V, res, res)
        # The original-connectivity reconstruction keeps every vertex.
        assert gi.reconstruction.shape == V.shape
        errors.append(compare(V, gi.reconstruction, mesh.faces))
    assert errors[1]["d_r"] < 1e-3 * diag
    assert errors[1]["d_r"] < errors[0]["d_r"]
    assert errors[1]["d_H"] < errors[0]["d_H"]


@pytest.mark.slow
def test_gi_error_falls_with_resolution_up_to_1024(spot_param):
    mesh, param = spot_param
    V = mesh.unit_vertices
    d_r = [
        compare(V, geometry_image(param, V, r, r).reconstruction, mesh.faces)["d_r"]
        for r in (256, 512, 1024)
    ]
    assert d_r[0] > d_r[1] > d_r[2]
    # Bilinear resampling of a piecewise-linear surface: about first order.
    assert d_r[2] < 0.7 * d_r[1]


def test_removed_vertices_come_back_through_the_quantizer(spot_param):
    mesh, param = spot_param
    V = mesh.unit_vertices
    gi = geometry_image(param, V, 64, 64)
    step = (gi.gi.hi - gi.gi.lo) / 65535
    err = np.abs(gi.reconstruction[param.cut.removed] - V[param.cut.removed])
    assert (err <= step / 2 + 1e-12).all()


def test_16bit_png_round_trip_and_corruption():
    rng = np.random.default_rng(7)
    image = rng.uniform(-2, 3, size=(9, 13, 3))
    gi = GeometryImage.quantize(image)
    assert np.abs(gi.positions() - image).max() <= (5 / 65535) / 2 + 1e-12
    data = gi.to_png()
    back = GeometryImage.from_png(data)
    np.testing.assert_array_equal(back.pixels, gi.pixels)
    np.testing.assert_array_equal(back.lo, gi.lo)
    np.testing.assert_array_equal(back.hi, gi.hi)
    # Another reader agrees about the format.
    import io

    from PIL import Image

    assert Image.open(io.BytesIO(data)).size == (13, 9)
    corrupt = bytearray(data)
    corrupt[-20] ^= 0xFF
    for bad in (bytes(corrupt), data[:40], b"not a png at all"):
        with pytest.raises(GeometryImageError):
            GeometryImage.from_png(bad)
    with pytest.raises(GeometryImageError):
        GeometryImage.parse_header(b"XXXX" + gi.header()[4:])


def test_normal_map_of_a_cylinder_points_outward():
    w, h = 32, 8
    t = 2 * np.pi * np.arange(w) / w
    z = np.linspace(-1, 1, h)
    image = np.stack(
        [np.cos(t)[None].repeat(h, 0), np.sin(t)[None].repeat(h, 0), z[:, None].repeat(w, 1)], -1
    )
    n = normal_map(image).astype(float) / 127.5 - 1
    inner = n[2:-2]
    np.testing.assert_allclose(inner[..., 0], np.broadcast_to(np.cos(t), (h - 4, w)), atol=0.05)
    np.testing.assert_allclose(inner[..., 2], 0.0, atol=0.05)


def test_sgi_gi_writes_its_files(tmp_path):
    out = tmp_path / "gi"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "sgi.tools.cli",
            "gi",
            "--res",
            "128",
            "96",
            "--out",
            str(out),
            "--json",
        ],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stderr
    result = json.loads(r.stdout)
    assert result["d_r"] > 0 and result["d_H"] > 0
    gi = GeometryImage.from_png((out / "gi.png").read_bytes())
    assert gi.pixels.shape == (96, 128, 3)
    grid = load_mesh(out / "grid.ply")  # validates: closed, genus 0, manifold
    assert len(grid.vertices) == 128 * 96 + 2
    assert (out / "normals.png").stat().st_size > 0
    # The side information and the image alone rebuild every input vertex.
    from sgi.codec.geometry_image import sample_bilinear

    side = np.load(out / "sideinfo.npz")
    n = len(side["kept"]) + len(side["removed"])
    rebuilt = np.empty((n, 3))
    rebuilt[side["kept"]] = sample_bilinear(gi.positions(), side["vertex_uv"])
    rebuilt[side["removed"]] = side["removed_positions_unit"]
    original = load_mesh(sys.modules["sgi.codec.mesh"].DEFAULT_MESH).unit_vertices
    assert np.sqrt(np.mean(np.sum((rebuilt - original) ** 2, axis=1))) == pytest.approx(
        result["d_r"], rel=1e-9
    )


def test_sgi_gi_rejects_bad_resolution(tmp_path):
    out = tmp_path / "gi"
    r = subprocess.run(
        [sys.executable, "-m", "sgi.tools.cli", "gi", "--res", "1", "96", "--out", str(out)],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 2 and "--res" in r.stderr
    assert not out.exists()


def test_a_filtered_geometry_image_png_written_by_another_library_reads_back():
    imagecodecs = pytest.importorskip("imagecodecs")
    rng = np.random.default_rng(11)
    gi = GeometryImage.quantize(rng.normal(size=(24, 31, 3)).cumsum(axis=1))
    theirs = imagecodecs.png_encode(gi.pixels)  # libpng-style adaptive filtering
    ours = gi.to_png()
    # Their pixels with our header chunk, placed right after their IHDR (8 + 25 bytes).
    header_chunk = ours[33 : 33 + 12 + len(gi.header())]
    back = GeometryImage.from_png(theirs[:33] + header_chunk + theirs[33:])
    np.testing.assert_array_equal(back.pixels, gi.pixels)
    np.testing.assert_array_equal(back.lo, gi.lo)
    with pytest.raises(GeometryImageError, match="header chunk"):
        GeometryImage.from_png(theirs)


def test_sgi_gi_takes_the_one_res_form_of_every_command():
    # Issue 16: --res took four forms; N or WxH everywhere (W H still read here).
    def size(*res):
        r = subprocess.run(
            [sys.executable, "-m", "sgi.tools.cli", "gi", "--res", *res, "--json"],
            capture_output=True,
            text=True,
        )
        assert r.returncode == 0, r.stderr
        d = json.loads(r.stdout)
        return d["width"], d["height"]

    assert size("40x24") == size("40", "24") == (40, 24)
    assert size("32") == (32, 32)
