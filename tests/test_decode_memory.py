"""The decode's memory (issue 15): a pixel cap checked before any allocation, and a lean decode.

No input of <= 64 KB may make a process exceed 256 MB.  A layer may have
at most ``MAX_LAYER_PIXELS`` (1024 x 1024), what ``sgi encode --res``
accepts; within it the decode composes layer by layer in row chunks, builds
the grid mesh's faces in place and writes PLY without trimesh, bit for bit
what the whole-image path computed.
"""

from __future__ import annotations

import struct

import numpy as np
import pytest
from stream_helpers import synthetic_container

from sgi.codec import jp2k
from sgi.codec import model as codec
from sgi.codec.container import Container
from sgi.codec.geometry_image import grid_faces, grid_mesh
from sgi.codec.layers import compose
from sgi.codec.quantize import dequantize
from sgi.errors import CodecError, ContainerError, SGIError

pytestmark = pytest.mark.timeout(300)


def _reference_grid_faces(w: int, h: int) -> np.ndarray:
    """The faces as first written: whole index planes stacked (the formula, not the memory)."""
    i, j = np.meshgrid(np.arange(h - 1), np.arange(w), indexing="ij")
    p00, p01 = i * w + j, i * w + (j + 1) % w
    p10, p11 = (i + 1) * w + j, (i + 1) * w + (j + 1) % w
    quads = np.concatenate(
        [np.stack([p00, p01, p11], -1).reshape(-1, 3), np.stack([p00, p11, p10], -1).reshape(-1, 3)]
    )
    jj = np.arange(w)
    bottom = np.stack([np.full(w, h * w), (jj + 1) % w, jj], axis=1)
    top = np.stack([np.full(w, h * w + 1), (h - 1) * w + jj, (h - 1) * w + (jj + 1) % w], axis=1)
    return np.concatenate([quads, bottom, top]).astype(np.int64)


@pytest.mark.parametrize(("w", "h"), [(1, 2), (2, 2), (3, 2), (5, 7), (64, 48)])
def test_grid_faces_in_place_are_the_formula(w, h):
    faces = grid_faces(w, h)
    assert faces.dtype == np.int64
    np.testing.assert_array_equal(faces, _reference_grid_faces(w, h))
    image = np.random.default_rng(w * h).random((h, w, 3))
    vertices, _ = grid_mesh(image)
    np.testing.assert_array_equal(vertices[: h * w], image.reshape(-1, 3))
    np.testing.assert_array_equal(vertices[h * w :], [image[0].mean(0), image[-1].mean(0)])


def test_the_pixel_cap_is_the_encoder_s_and_the_jp2k_decoder_s():
    from sgi.tools.encode import parse_resolutions

    assert codec.MAX_LAYER_PIXELS == jp2k.openjpeg.MAX_DECODE_PIXELS == 1024 * 1024
    assert parse_resolutions(["1024", "1024x1024"], 2, False) == [(1024, 1024)] * 2
    assert parse_resolutions(["8192x128"], 1, False) == [(8192, 128)]
    with pytest.raises(SGIError, match="1024 x 1024 pixels"):
        parse_resolutions(["2048"], 1, False)
    with pytest.raises(SGIError, match="1024 x 1024 pixels"):
        parse_resolutions(["1025x1024"], 1, False)
    codec.check_layer_resolution(8192, 128, "layers[0]")
    codec.check_layer_resolution(1024, 1024, "layers[0]")
    with pytest.raises(ContainerError, match="1049600 pixels, more than the 1048576"):
        codec.check_layer_resolution(1025, 1024, "layers[0]")


def test_check_layer_resolution_messages():
    with pytest.raises(ContainerError, match=r"layers\[2\]: 2048 x 2048 is 4194304 pixels"):
        codec.check_layer_resolution(2048, 2048, "layers[2]")
    with pytest.raises(ContainerError, match="out of range"):
        codec.check_layer_resolution(9000, 2, "layers[0]")


def test_a_siz_above_the_cap_is_refused_before_openjpeg_allocates():
    image = np.random.default_rng(1).integers(0, 65535, (64, 64, 3), dtype=np.uint16)
    codestream = bytearray(jp2k.encode_lossless(image, 32))
    at = codestream.index(b"\xff\x51")
    struct.pack_into(">II", codestream, at + 6, 2048, 2048)
    with pytest.raises(CodecError, match="more than the 1048576 pixels"):
        jp2k.decode(bytes(codestream))


@pytest.fixture(scope="module")
def containers(tmp_path_factory):
    raw = synthetic_container(tmp_path_factory.mktemp("decode-memory"))
    return {"raw": raw, "grid_only": synthetic_container(tmp_path_factory.mktemp("dm"), True)}


def _whole_image_decode(container: Container, upto: int):
    """The decode as it was: every layer dequantized whole, layers.compose, then the mesh."""
    entries = container.header["layers"]
    layers = [codec._layer_entry(container, k, e) for k, e in enumerate(entries)]
    images = [
        dequantize(jp2k.decode(cs, shape=(h, w)), r) if k < upto and cs else None
        for k, (w, h, r, cs) in enumerate(layers)
    ]
    if codec.is_grid_only(container):
        image = compose(images)
        return (*grid_mesh(image), image)
    layout, _ = codec.read_layout(container)
    shape = (len(entries), len(layout.removed), 3)
    rq = codec.unpack_array(container.section("removed_values"), "<u2", shape, "removed_values")
    removed = [dequantize(rq[k][None], layers[k][2])[0] for k in range(len(entries))]
    vertices, image = codec.reconstruct_vertices(layout, images, removed)
    return vertices, layout.faces, image


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["raw", "grid_only"])
@pytest.mark.parametrize("chunk", [100, codec.COMPOSE_CHUNK_PIXELS])
def test_lean_decode_is_the_whole_image_decode_bit_for_bit(containers, kind, chunk, monkeypatch):
    """Layers 64/64/128: layer 3 upsamples the two below, chunked by single rows at 100."""
    monkeypatch.setattr(codec, "COMPOSE_CHUNK_PIXELS", chunk)
    container = containers[kind]
    for upto in (1, 2, 3):
        decoded = codec.decode_container(container, upto)
        vertices, faces, image = _whole_image_decode(container, upto)
        assert decoded.vertices.dtype == vertices.dtype and decoded.faces.dtype == faces.dtype
        np.testing.assert_array_equal(decoded.vertices, vertices)
        np.testing.assert_array_equal(decoded.faces, faces)
        np.testing.assert_array_equal(decoded.image, image)


def test_ply_is_trimesh_s_layout_and_reads_back(tmp_path):
    import trimesh

    from sgi.codec.mesh import ply_bytes, read_mesh_arrays, save_mesh

    vertices, faces = grid_mesh(np.random.default_rng(0).random((20, 30, 3)))
    ours = bytes(ply_bytes(vertices, faces, chunk=7))
    theirs = trimesh.Trimesh(vertices, faces, process=False).export(file_type="ply")
    assert ours.replace(b"comment sgi\n", b"") == theirs.replace(
        b"comment https://github.com/mikedh/trimesh\n", b""
    )
    save_mesh(tmp_path / "grid.ply", vertices, faces)
    v, f = read_mesh_arrays(tmp_path / "grid.ply")
    np.testing.assert_array_equal(v, vertices.astype(np.float32))
    np.testing.assert_array_equal(f, faces)


@pytest.mark.slow
def test_declared_sizes_decode_under_256_mb_or_are_refused_in_one_line(containers, tmp_path):
    from peak_rss import run_measured, sgi_command

    from bench.reliability import declared_size_file

    data = bytes(containers["grid_only"])
    for side, refused in ((1024, False), (2048, True)):
        path = tmp_path / f"declared-{side}.sgi"
        path.write_bytes(declared_size_file(data, side, layer=2))
        assert path.stat().st_size < 64 << 10
        out = tmp_path / f"out-{side}.ply"
        rc, report, err, peak_mb = run_measured(sgi_command("decode", path, "-o", out))
        if refused:
            assert rc == 2 and not out.exists(), err
            assert err.strip().count("\n") == 0 and "4194304 pixels" in err, err
        else:
            assert rc == 0, err
            assert f"{side * side + 2} vertices" in report  # the report is on stdout
        assert peak_mb < 256, (side, peak_mb)
