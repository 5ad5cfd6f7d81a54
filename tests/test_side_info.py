"""Every byte counted (issue 14): total budgets, Draco side information, compact files."""

from __future__ import annotations

import numpy as np
import pytest

from sgi.codec import connectivity, jp2k
from sgi.codec import model as codec
from sgi.codec.constants import DEFAULT_BPP
from sgi.codec.container import COMPACT_VERSION, Container
from sgi.codec.metrics import rms_error
from sgi.codec.param import parameterize
from sgi.errors import CodecError, ContainerError


@pytest.fixture(scope="module")
def spot_gi(load_shared):
    mesh = load_shared("spot")
    param = parameterize(mesh.unit_vertices, mesh.faces)
    return mesh, codec.prepare_model(mesh, param, [(128, 128)])


def test_draco_order_is_the_traversal_of_the_connectivity_alone(load_shared):
    mesh = load_shared("spot")
    order, faces = connectivity.draco_order(mesh.unit_vertices, mesh.faces)
    assert np.array_equal(np.sort(order), np.arange(mesh.n_vertices))
    # The same faces, relabelled.
    assert {tuple(sorted(f)) for f in order[faces].tolist()} == {
        tuple(sorted(f)) for f in mesh.faces.tolist()
    }
    # Other positions on the same faces: the same order.
    moved = np.random.default_rng(0).random(mesh.unit_vertices.shape)
    points, moved_faces = connectivity._decode(connectivity._encode(moved, mesh.faces, 14))
    assert np.array_equal(moved_faces, faces)


def test_compact_side_decodes_what_the_encoder_measured(spot_gi):
    mesh, prepared = spot_gi
    compact = codec.compact_side(prepared)
    assert compact.side.bits in codec.UV_BITS
    reference = rms_error(mesh.unit_vertices, prepared.lossless_reconstruction())
    assert rms_error(mesh.unit_vertices, compact.lossless_reconstruction()) <= reference * 1.01
    encoded = codec.encode_model(compact, 2000, None)
    container = Container.parse(bytes(codec.to_container(encoded)))
    assert container.version == COMPACT_VERSION and codec.side_coding(container) == "draco"
    assert "faces" not in container.sections and "vertex_uv" not in container.sections
    decoded = codec.decode_container(container)
    assert decoded.vertex_order == "draco"
    figures = codec.evaluate(mesh, decoded)
    assert figures["d_r"] == pytest.approx(rms_error(mesh.unit_vertices, encoded.vertices), 1e-12)
    # The decode is the encoder's reconstruction, reordered.
    order, _ = connectivity.draco_order(mesh.unit_vertices, mesh.faces)
    assert np.allclose(decoded.vertices, encoded.vertices[order], atol=1e-12)
    # Far below the raw sections (spot: 47.5 kB of zlib'd int32 faces and 32-bit uv).
    raw = Container.parse(bytes(codec.to_container(codec.encode_model(prepared, 2000, None))))
    raw_side = sum(len(raw.sections[s]) for s in ("faces", "removed", "vertex_uv"))
    assert len(container.sections["mesh_draco"]) < raw_side / 4


def test_compact_file_decodes_to_the_same_pixels_without_com(spot_gi):
    _, prepared = spot_gi
    encoded = codec.encode_model(prepared, 2500, 64)
    whole = Container.parse(bytes(codec.to_container(encoded)))
    compact = Container.parse(bytes(codec.to_container(encoded, compact=True)))
    assert compact.version == COMPACT_VERSION and whole.version == 1
    a, b = codec.decode_container(whole), codec.decode_container(compact)
    assert np.array_equal(a.image, b.image) and np.array_equal(a.vertices, b.vertices)
    (stream,) = codec.layer_codestreams(compact)
    assert jp2k.COM.to_bytes(2, "big") not in stream[: stream.index(b"\xff\x90")]
    assert np.array_equal(jp2k.decode(stream), jp2k.decode(whole.sections["layer1"]))
    assert len(bytes(compact)) < len(bytes(whole))
    # A compact header in a version-1 file is refused.
    with pytest.raises(ContainerError, match="compact files are format version 3"):
        codec.decode_container(Container(compact.header, compact.sections, 1))


@pytest.mark.parametrize("grid_only", [True, False])
def test_total_budget_counts_every_byte_of_the_file(spot_gi, grid_only):
    _, prepared = spot_gi
    compact = prepared if grid_only else codec.compact_side(prepared)
    total = 4000 if grid_only else 12000
    encoded = codec.encode_total(compact, total, grid_only, tile_size=None)
    data = bytes(codec.to_container(encoded, grid_only))
    assert abs(len(data) / total - 1) <= 0.05
    # The layers get what the side information (spot: about 5 kB) and the header leave.
    assert encoded.layer_bytes < total - (0 if grid_only else len(compact.side.data))
    header = Container.parse(data).header
    assert header["budget"]["scope"] == "total" and header["budget"]["total_bytes"] == total


def test_a_total_budget_below_the_side_information_is_refused(spot_gi):
    _, prepared = spot_gi
    with pytest.raises(CodecError, match="does not cover"):
        codec.encode_total(codec.compact_side(prepared), 3000, False, tile_size=None)


def _sgi(*args):
    import json
    import subprocess
    import sys

    proc = subprocess.run(
        [sys.executable, "-m", "sgi.tools.cli", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    return proc, (json.loads(proc.stdout) if proc.returncode == 0 and "--json" in args else None)


@pytest.mark.slow
def test_encode_defaults_to_a_grid_only_file_of_the_whole_budget(tmp_path):
    from conftest import shared_mesh_path

    spot = shared_mesh_path("spot")
    grid, draco = tmp_path / "g.sgi", tmp_path / "d.sgi"
    proc, enc = _sgi("encode", spot, "--gi", "--res", 128, "-o", grid, "--json", "--quiet")
    assert proc.returncode == 0, proc.stderr
    assert enc["grid_only"] and enc["budget_scope"] == "total" and enc["format_version"] == 3
    budget = round(DEFAULT_BPP * 128 * 128 / 8)  # the one default budget
    assert enc["budget_bytes"] == budget and abs(enc["total_bytes"] / budget - 1) <= 0.05
    assert enc["total_bytes"] == grid.stat().st_size
    assert enc["bits_per_vertex"] == pytest.approx(8 * enc["total_bytes"] / 2930)
    proc, info = _sgi("info", grid, "--json")
    assert proc.returncode == 0, proc.stderr
    assert info["total_bytes"] == enc["total_bytes"] and info["layer_bytes"] == enc["layer_bytes"]
    parts = info["bytes_by_part"]
    assert sum(parts.values()) == enc["total_bytes"] and parts["side_information"] == 0
    args = ("--gi", "--res", 128, "--bytes", 12000, "--connectivity", "--json", "--quiet")
    proc, enc = _sgi("encode", spot, "-o", draco, *args)
    assert proc.returncode == 0, proc.stderr
    assert enc["connectivity"] == "draco" and enc["side_info_bytes"] < 9000
    proc, ev = _sgi("eval", spot, draco, "--json")
    assert proc.returncode == 0, proc.stderr
    assert ev["vertex_order"] == "draco" and ev["total_bytes"] == enc["total_bytes"]
    for key in ("d_r", "d_H"):
        assert ev[key] == pytest.approx(enc[key], rel=1e-9)
    small = ("--gi", "--connectivity", "--bytes", 900)
    proc, _ = _sgi("encode", spot, "-o", tmp_path / "x.sgi", *small)
    assert proc.returncode == 2 and "does not cover" in proc.stderr
    assert not (tmp_path / "x.sgi").exists()


def _plane_image(h: int, w: int, tilt: float = 0.0) -> np.ndarray:
    """``(h, w, 3)``: the image of ``(u, v) -> (u, v, tilt u)`` on the sampler's grid."""
    u = np.arange(w) / w
    v = np.arange(h) / (h - 1)
    uu, vv = np.meshgrid(u, v)
    return np.stack([uu, vv, tilt * uu], axis=-1)


def test_fit_uv_recovers_the_grid_point_nearest_the_sampled_parameter():
    # A plane: bilinear sampling is exact and isotropic, so the grid point
    # whose sample is nearest image(uv*) + normal offset is round(uv* q) / q,
    # from any start within the trust region (1.5 of its 2 pixels here;
    # vertices 25 pixels apart, so a quarter edge does not bind).
    rng = np.random.default_rng(0)
    image = _plane_image(129, 128)
    bits = 11
    q = (1 << bits) - 1
    ij = np.stack(np.meshgrid(np.arange(4), np.arange(4), indexing="ij"), -1).reshape(-1, 2)
    cells = [(4 * i + j, 4 * i + j + 1, 4 * i + j + 5) for i in range(3) for j in range(3)]
    cells += [(a, c, c - 1) for a, _, c in cells]
    faces = np.array(cells)
    for _ in range(10):
        truth = 0.2 + ij * 0.2 + rng.uniform(-1, 1, size=(16, 2)) / 128
        targets = np.concatenate([truth, rng.normal(0, 0.01, size=(16, 1))], axis=1)
        start = truth + rng.uniform(-1.5, 1.5, size=(16, 2)) / 128
        fitted = connectivity.fit_uv(image, start, targets, bits, faces, np.arange(16))
        assert np.allclose(fitted * q, np.rint(fitted * q), atol=1e-9)
        assert np.array_equal(np.rint(fitted * q), np.rint(truth * q))


def test_fit_uv_never_samples_farther_than_rounding_and_stays_near_the_map(spot_gi):
    from sgi.codec.geometry_image import sample_bilinear

    mesh, prepared = spot_gi
    image = prepared.quantized[0].image()
    uv, targets = prepared.layout.vertex_uv, mesh.unit_vertices[prepared.layout.kept]
    for bits in (9, 12):
        q = (1 << bits) - 1
        layout = prepared.layout
        fitted = connectivity.fit_uv(image, uv, targets, bits, mesh.faces, layout.kept)
        rounded = np.stack([np.rint(np.mod(uv[:, 0], 1) * q), np.rint(uv[:, 1] * q)], 1) / q
        err_fit = np.linalg.norm(sample_bilinear(image, fitted) - targets, axis=1)
        err_round = np.linalg.norm(sample_bilinear(image, rounded) - targets, axis=1)
        assert np.all(err_fit <= err_round + 1e-15)
        # Measured on spot at GI 128: 0.92 of rounding at 9 bits.
        assert np.sqrt(np.mean(err_fit**2)) < 0.95 * np.sqrt(np.mean(err_round**2))
        # Within the trust region (plus a grid step), u measured around the cylinder.
        du = np.abs((fitted[:, 0] - uv[:, 0] + 0.5) % 1.0 - 0.5)
        dv = np.abs(fitted[:, 1] - uv[:, 1])
        assert du.max() <= connectivity.FIT_RADIUS_PIXELS / 128 + (connectivity.FIT_WINDOW + 1) / q
        assert dv.max() <= connectivity.FIT_RADIUS_PIXELS / 127 + (connectivity.FIT_WINDOW + 1) / q
        assert fitted.min() >= 0.0 and fitted.max() <= 1.0
        # No face of the cylinder flips or shrinks below FIT_MIN_AREA of the map's
        # unless all its vertices are rounded (as the old coding had them).
        local = connectivity._cylinder_faces(mesh.faces, layout.kept)
        reference = connectivity._signed_areas(uv, local)
        area = connectivity._signed_areas(fitted, local) * np.sign(reference)
        small = area < connectivity.FIT_MIN_AREA * np.abs(reference)
        moved = np.any(np.abs(fitted - rounded) > 0.5 / q, axis=1)
        assert not moved[local[small]].any()
        assert moved.mean() > 0.2  # measured: a quarter of the vertices at 9 bits


def test_fitted_side_is_smaller_than_rounding_at_no_loss_of_d_r(spot_gi):
    # Measured truth on spot (GI 128): the old coding rounded the map's
    # coordinates; the fitted grid points reach the same d_r with fewer bits.
    mesh, prepared = spot_gi
    V = mesh.unit_vertices
    reference = rms_error(V, prepared.lossless_reconstruction())
    compact = codec.compact_side(prepared)
    d_r = rms_error(V, compact.lossless_reconstruction())
    assert d_r <= reference * (1 + codec.UV_BITS_TOLERANCE)
    layout, n, f = prepared.layout, prepared.layout.n_vertices, len(mesh.faces)
    order, _ = connectivity.draco_order(V, mesh.faces)
    for bits in range(compact.side.bits, compact.side.bits + 2):
        data = connectivity.encode_side(n, mesh.faces, layout.kept, layout.vertex_uv, bits)
        _, removed, uv = connectivity.decode_side(data, n, f)
        vertex_uv = np.empty_like(layout.vertex_uv)
        kept_input = order[np.setdiff1d(np.arange(n), removed)]
        vertex_uv[np.searchsorted(layout.kept, kept_input)] = uv
        rounded = codec.Layout(n, mesh.faces, layout.removed, layout.kept, vertex_uv)
        from dataclasses import replace

        d_rounded = rms_error(V, replace(prepared, layout=rounded).lossless_reconstruction())
        # Rounding at the chosen bits, and one more, stays above what the fit reached.
        assert d_rounded > d_r
        if bits == compact.side.bits:
            assert abs(len(data) / len(compact.side.data) - 1) < 0.02
    # Issue 14's target, against Draco's whole mesh at the same bits (spot: 0.85).
    draco_mesh = connectivity._encode(V, mesh.faces, compact.side.bits)
    assert len(compact.side.data) <= 1.0 * len(draco_mesh)


def test_equal_points_are_made_distinct_for_draco():
    points = np.array([[0.25, 0.5, 0.0], [0.25, 0.5, 0.0], [0.25, 0.5, 0.0], [0.75, 1.0, 1.0]])
    out = connectivity._distinct_float32(points)
    assert len(np.unique(out.astype(np.float32), axis=0)) == 4
    assert np.allclose(out, points, atol=1e-6) and out.min() >= 0 and out.max() <= 1
