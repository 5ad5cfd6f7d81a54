"""Every byte counted (issue 14): total budgets, Draco side information, compact files."""

from __future__ import annotations

import numpy as np
import pytest

from sgi.codec import connectivity, jp2k
from sgi.codec import model as codec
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
    assert encoded.layer_bytes < total - (0 if grid_only else 7000)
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
    budget = round(0.4 * 128 * 128 / 8)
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
