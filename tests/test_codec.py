"""Mesh -> .sgi -> mesh (issue 4): budgets, the split search, decoding, damaged files."""

from __future__ import annotations

import zlib

import numpy as np
import pytest
from conftest import shared_mesh_path

from sgi.codec import model as codec
from sgi.codec.container import Container
from sgi.codec.layers import layer_vertex_signals
from sgi.codec.metrics import compare, rms_error
from sgi.codec.param import parameterize
from sgi.codec.spectrum import manifold_harmonics
from sgi.errors import CodecError, ContainerError, SGIError

EPS = (0.04, 0.01)
SGI_RES = [(64, 64), (64, 64), (128, 128)]
TILE = 64


@pytest.fixture(scope="module")
def spot(load_shared, tmp_path_factory):
    mesh = load_shared("spot")
    cache = tmp_path_factory.getbasetemp() / "issue4-harmonics"
    basis = manifold_harmonics(mesh, mesh.n_vertices, cache_dir=cache)
    # The paper's map, whose split search keeps all three layers at 1 bpp (on the
    # stretch map it gives every byte to layer 1, issue 13); the default map is
    # what the command-line tests below encode with.
    param = parameterize(mesh.unit_vertices, mesh.faces, map="conformal", axis="pca")
    return mesh, param, basis


@pytest.fixture(scope="module")
def prepared(spot):
    mesh, param, basis = spot
    return {
        "sgi": codec.prepare_model(mesh, param, SGI_RES, basis, EPS),
        "gi": codec.prepare_model(mesh, param, [(128, 128)]),
    }


@pytest.fixture(scope="module")
def encoded(prepared):
    p = prepared["sgi"]
    return codec.encode_model(p, codec.budget_bytes(p, bpp=1.0), TILE, split_steps=4)


def test_bpp_is_over_the_top_layer_and_bytes_override(prepared):
    p = prepared["sgi"]
    assert p.top_pixels == 128 * 128 == prepared["gi"].top_pixels
    assert codec.budget_bytes(p, bpp=0.4) == round(0.4 * 128 * 128 / 8)
    assert codec.budget_bytes(p, nbytes=777) == 777
    for bad in ({"bpp": 0.0}, {"bpp": float("inf")}, {"nbytes": 0}, {}, {"bpp": 1, "nbytes": 5}):
        with pytest.raises(SGIError):
            codec.budget_bytes(p, **bad)


def test_splits_cover_the_budget_with_a_nonempty_first_layer():
    splits = codec._splits(3, 4)
    assert len(splits) == len(set(splits)) == 10  # first >= 1: 4 + 3 + 2 + 1
    assert all(sum(s) == 4 and s[0] >= 1 for s in splits)
    assert codec._splits(1, 4) == [(4,)]


@pytest.mark.slow
def test_round_trip_decodes_what_the_encoder_measured(spot, encoded):
    mesh, _, _ = spot
    data = bytes(codec.to_container(encoded))
    decoded = codec.decode_container(Container.parse(data))
    np.testing.assert_array_equal(decoded.vertices, encoded.vertices)
    assert decoded.kind == "sgi" and decoded.layers_used == 3
    assert decoded.layer_bytes == encoded.layer_bytes
    figures = codec.evaluate(mesh, decoded)
    objective = encoded.search.objective  # the default objective's least split
    best = min(encoded.search.tried, key=lambda t: (t[objective], t["d_r"]))
    assert figures["d_H"] == pytest.approx(best["d_H"], rel=1e-12)
    assert best["split"] == encoded.split
    # The budget: every layer within 5 % of its share, so the total too.
    assert abs(encoded.layer_bytes / encoded.target_bytes - 1) <= 0.05
    assert encoded.bpp == pytest.approx(8 * encoded.layer_bytes / (128 * 128))
    header = Container.parse(data).header
    assert header["spectrum"]["counts"] == [72, 1109]
    assert header["budget"]["target_bytes"] == encoded.target_bytes
    # Every tried split stayed within the budget's tolerance.
    assert all(abs(t["bytes"] / encoded.target_bytes - 1) <= 0.05 for t in encoded.search.tried)


@pytest.mark.slow
def test_decoding_up_to_a_layer_approaches_that_layers_reconstruction(spot, prepared):
    mesh, _, basis = spot
    p = prepared["sgi"]
    enc = codec.encode_model(p, codec.budget_bytes(p, bpp=3.0), TILE, split=(0.25, 0.25, 0.5))
    container = Container.parse(bytes(codec.to_container(enc)))
    V = mesh.unit_vertices
    layers = layer_vertex_signals(V, basis, p.counts)
    M = np.cumsum(layers, axis=0)  # M_1, M_2, M (= V)
    # The same layers at 16 bits without JPEG 2000 loss, decoded up to each layer.
    images = [q.image() for q in p.quantized]
    removed = [q.removed_values() for q in p.quantized]
    lossless = [
        codec.reconstruct_vertices(p.layout, images[:i] + [None] * (3 - i), removed)[0]
        for i in (1, 2, 3)
    ]
    to_m, to_lossless = [], []
    for i in (1, 2, 3):
        decoded = codec.decode_container(container, upto_layer=i)
        to_m.append([rms_error(M[j], decoded.vertices) for j in range(3)])
        to_lossless.append([rms_error(x, decoded.vertices) for x in lossless])
        assert decoded.image.shape == (SGI_RES[i - 1][1], SGI_RES[i - 1][0], 3)
    # Decoding up to layer i is nearest to its own lossless decode, and for
    # the first two layers to M_i (the 128-pixel top layer cannot resolve
    # M - M_2, whose largest values are 0.01: spot is resampled with a
    # d_r of 0.0105 at 128 x 128, more than the layer it would add).
    assert list(np.argmin(to_lossless, axis=1)) == [0, 1, 2]
    assert list(np.argmin(to_m, axis=1)[:2]) == [0, 1]
    with pytest.raises(ContainerError, match="upto-layer"):
        codec.decode_container(container, upto_layer=4)


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["gi", "sgi"])
def test_budget_met_and_quality_rises_with_budget(prepared, kind):
    p = prepared[kind]
    d_h, d_r = [], []
    for bpp in (0.3, 0.8, 2.0):
        target = codec.budget_bytes(p, bpp=bpp)
        enc = codec.encode_model(p, target, TILE, split_steps=4)
        assert abs(enc.layer_bytes / target - 1) <= 0.05
        figures = compare(p.mesh.unit_vertices, enc.vertices, p.mesh.faces)
        d_h.append(figures["d_H"])
        d_r.append(figures["d_r"])
    assert np.all(np.diff(d_h) < 0), d_h
    if kind == "gi":
        assert np.all(np.diff(d_r) < 0), d_r
    # And never better than the lossless 16-bit layers.
    lossless = compare(p.mesh.unit_vertices, p.lossless_reconstruction(), p.mesh.faces)
    assert lossless["d_H"] < d_h[-1]


def test_gi_needs_no_basis_and_sgi_checks_its_resolutions(spot):
    mesh, param, basis = spot
    gi = codec.prepare_model(mesh, param, [(32, 32)])
    assert gi.kind == "gi" and gi.counts == [] and len(gi.quantized) == 1
    with pytest.raises(SGIError, match="resolutions"):
        codec.prepare_model(mesh, param, [(32, 32)], basis, EPS)
    with pytest.raises(SGIError, match="tolerances need"):
        codec.prepare_model(mesh, param, [(32, 32)], None, EPS)


def test_uv_quantization_is_periodic_and_within_half_a_step():
    rng = np.random.default_rng(11)
    uv = np.column_stack([rng.random(1000), rng.random(1000)])
    uv[:3] = [[0.0, 0.0], [1 - 1e-11, 1.0], [0.5, 0.5]]
    back = codec.dequantize_uv(codec.quantize_uv(uv))
    du = np.mod(back[:, 0] - uv[:, 0] + 0.5, 1.0) - 0.5
    assert np.abs(du).max() <= 0.5 / 2**32 + 1e-16
    assert np.abs(back[:, 1] - uv[:, 1]).max() <= 0.5 / (2**32 - 1) + 1e-16
    assert back[1, 0] == 0.0 and back[1, 1] == 1.0  # u wraps, v = 1 stays on the cut


@pytest.mark.slow
def test_our_layer_codestreams_decode_with_imagecodecs(encoded):
    imagecodecs = pytest.importorskip("imagecodecs")
    from sgi.codec import jp2k

    for e in encoded.encodings:
        if e is not None:
            theirs = imagecodecs.jpeg2k_decode(e.codestream)
            np.testing.assert_array_equal(theirs, jp2k.decode(e.codestream))


def _mutations(header: dict, rng):
    """Headers with one field damaged but a valid CRC (what a buggy writer might produce)."""
    import copy

    h = copy.deepcopy(header)
    choice = rng.integers(12)
    if choice == 0:
        h["mesh"]["vertices"] += int(rng.integers(1, 5))
    elif choice == 1:
        h["mesh"]["faces"] = int(rng.integers(-5, 10))
    elif choice == 2:
        sent = [x for x in h["layers"] if x["bytes"]]  # an absent layer's size is unused
        sent[int(rng.integers(len(sent)))]["width"] += int(rng.integers(1, 300))
    elif choice == 3:
        h["layers"][0]["min"] = [float("nan"), 0.0, 0.0]
    elif choice == 4:
        h["layers"][1]["max"] = [-1e9, -1e9, -1e9]
    elif choice == 5:
        h["layers"][0]["bytes"] += 1
    elif choice == 6:
        h["layers"] = h["layers"][: int(rng.integers(0, 3))]
    elif choice == 7:
        h["kind"] = "mesh"
    elif choice == 8:
        h["param"]["removed_vertices"] += 1
    elif choice == 9:
        h["mesh"]["scale"] = True
    elif choice == 10:
        del h["layers"][0]["height"]
    else:
        h["mesh"] = "x"
    return h


@pytest.mark.slow
def test_damaged_files_raise_sgi_errors_never_crash(encoded):
    container = codec.to_container(encoded)
    data = bytes(container)
    rng = np.random.default_rng(4)
    for _ in range(60):  # byte damage: the CRCs catch it before any decoding
        case = bytearray(data)
        for pos in rng.integers(0, len(case), 3):
            case[pos] ^= 1 << int(rng.integers(8))
        with pytest.raises(ContainerError):
            codec.decode_container(Container.parse(bytes(case)))
    for _ in range(60):  # valid framing around a damaged header
        header = _mutations(container.header, rng)
        try:
            codec.decode_container(Container.parse(bytes(Container(header, container.sections))))
        except SGIError:
            continue
        raise AssertionError(f"damaged header decoded: {header}")
    # Swapping two layers' codestreams: each is valid JPEG 2000, the shapes are not.
    sections = dict(container.sections)
    sections["layer1"], sections["layer3"] = sections["layer3"], sections["layer1"]
    header = dict(container.header)
    header["layers"] = [dict(x) for x in header["layers"]]
    for a in (0, 2):
        header["layers"][a]["bytes"] = len(sections[f"layer{a + 1}"])
    with pytest.raises(ContainerError, match="codestream is"):
        codec.decode_container(Container.parse(bytes(Container(header, sections))))


# --------------------------------------------------------------------------- #
# The commands


def _sgi(*args, cache=None):
    import json
    import os
    import subprocess
    import sys

    env = dict(os.environ)
    if cache is not None:
        env["SGI_CACHE_DIR"] = str(cache)
    proc = subprocess.run(
        [sys.executable, "-m", "sgi.tools.cli", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=600,
        env=env,
    )
    result = json.loads(proc.stdout) if proc.returncode == 0 and "--json" in args else None
    return proc, result


@pytest.fixture(scope="module")
def cli_model(spot, tmp_path_factory):
    """One SGI and one GI encoded by the command line (the basis from the shared cache)."""
    out = tmp_path_factory.mktemp("cli")
    cache = tmp_path_factory.getbasetemp() / "issue4-harmonics"
    common = ("--tile-size", 64, "--split-steps", 4, "--json", "--quiet")
    # The input's connectivity and order, the layers' budget (issue 14 changed the defaults).
    common += ("--connectivity", "raw", "--budget-scope", "layers")
    sgi, sgi_json = _sgi(
        "encode", "-o", out / "m.sgi", "--res", 64, 64, 128, "--bpp", 0.8, *common, cache=cache
    )
    assert sgi.returncode == 0, sgi.stderr
    assert sgi.stderr == ""  # --quiet: no progress, no report
    gi, gi_json = _sgi(
        "encode", "--gi", "-o", out / "g.sgi", "--res", 128, 128, "--bpp", 0.8, *common
    )
    assert gi.returncode == 0, gi.stderr
    return out, sgi_json, gi_json


@pytest.mark.slow
def test_encode_eval_decode_commands_agree(cli_model, load_shared):
    out, sgi_json, gi_json = cli_model
    for name, enc in (("m.sgi", sgi_json), ("g.sgi", gi_json)):
        assert abs(enc["layer_bytes"] / enc["target_bytes"] - 1) <= 0.05
        assert enc["target_bytes"] == round(0.8 * 128 * 128 / 8)
        assert enc["file_bytes"] == (out / name).stat().st_size
        proc, ev = _sgi("eval", shared_spot(), out / name, "--json")
        assert proc.returncode == 0, proc.stderr
        for key in ("d_r", "d_H", "psnr_db", "curvature_db", "bpp"):
            assert ev[key] == pytest.approx(enc[key], rel=1e-9)
        assert ev["bytes"] == enc["layer_bytes"]
        assert ev["psnr_db"] == pytest.approx(20 * np.log10(1 / ev["d_r"]))
        assert ev["curvature_db"] == pytest.approx(10 * np.log10(1 / ev["d_H"]))
    assert sgi_json["kind"] == "sgi" and sgi_json["eigenfunctions"] == [72, 1109]
    assert gi_json["kind"] == "gi" and len(gi_json["layers"]) == 1
    # decode: the input's connectivity (and units), or the grid of the image.
    proc, dec = _sgi("decode", out / "m.sgi", "-o", out / "m.ply", "--json")
    assert proc.returncode == 0, proc.stderr
    from sgi.codec.mesh import load_mesh

    spot = load_shared("spot")
    back = load_mesh(out / "m.ply")
    np.testing.assert_array_equal(back.faces, spot.faces)
    d_r = rms_error(spot.unit_vertices, spot.normalization.to_unit(back.vertices))
    assert d_r == pytest.approx(sgi_json["d_r"], rel=1e-5)  # PLY stores float32
    proc, dec = _sgi(
        "decode", out / "m.sgi", "-o", out / "grid.ply", "--grid", "--upto-layer", 2, "--json"
    )
    assert proc.returncode == 0, proc.stderr
    assert dec["image"] == [64, 64] and dec["vertices"] == 64 * 64 + 2


def shared_spot():
    return shared_mesh_path("spot")


@pytest.mark.slow
def test_corrupt_and_truncated_files_exit_2_with_one_line_and_no_output(cli_model):
    out, _, _ = cli_model
    data = (out / "m.sgi").read_bytes()
    bad = {
        "truncated.sgi": (data[: len(data) // 2], "file truncated"),
        "flipped.sgi": (data[:-100] + bytes([data[-100] ^ 4]) + data[-99:], "CRC mismatch"),
        "empty.sgi": (b"", "shorter than"),
        "notsgi.sgi": (b"ply\nformat ascii 1.0\n" * 3, "bad magic"),
    }
    for name, (body, message) in bad.items():
        (out / name).write_bytes(body)
        for command in (
            ("decode", out / name, "-o", out / f"{name}.ply"),
            ("eval", shared_spot(), out / name),
            ("render", out / name, "-o", out / f"{name}.png"),
        ):
            proc, _ = _sgi(*command)
            assert proc.returncode == 2, (command, proc.stderr)
            lines = proc.stderr.strip().splitlines()
            assert len(lines) == 1 and message in lines[0], proc.stderr
        assert not (out / f"{name}.ply").exists() and not (out / f"{name}.png").exists()


def test_bad_encode_arguments_exit_2_before_any_work(tmp_path):
    target = tmp_path / "x.sgi"
    for args, message in (
        (("--layers", 3, "--res", 64, 64), "needs 3 resolutions"),
        (("--eps", 0.01, "--res", 64, 64, 128), "needs 2 resolutions"),
        (("--res", "64", "6x"), "not N or WxH"),
        (("--layers", 4), "give --eps"),
        (("--eps", 0.01, 0.04), "decrease"),
        (("--bpp", -1), "positive"),
        (("--gi", "--eps", 0.01), "no spectral layers"),
        (("--split-steps", 0), "split-steps"),
    ):
        proc, _ = _sgi("encode", "-o", target, *args)
        assert proc.returncode == 2, (args, proc.stderr)
        assert message in proc.stderr, (args, proc.stderr)
        assert not target.exists()
    proc, _ = _sgi("encode", "-o", tmp_path / "no" / "x.sgi")
    assert proc.returncode == 2 and "does not exist" in proc.stderr


@pytest.mark.slow
def test_render_writes_a_png_of_a_mesh_and_of_a_model(cli_model):
    out, _, _ = cli_model
    from PIL import Image

    for source in (shared_spot(), out / "m.sgi"):
        png = out / f"{source.stem}-render.png"
        proc, result = _sgi("render", source, "-o", png, "--size", 96, 64, "--json")
        assert proc.returncode == 0, proc.stderr
        image = np.asarray(Image.open(png))
        assert image.shape == (64, 96, 3)
        # Something was drawn: not all background.
        assert (image < 250).any(axis=2).mean() > 0.05


@pytest.mark.slow
def test_image_coordinates_are_precise_enough_for_armadillos_limbs(load_shared):
    # 16-bit (u, v) folded triangles in armadillo's limbs, which the
    # parameterization squeezes into a few pixels: lossless GI d_H 3.7e7
    # instead of 3.2e-3.  The carried coordinates must give the d_H of the
    # exact ones (common.geometry_image.geometry_image samples at float64 uv).
    from sgi.codec.geometry_image import geometry_image

    mesh = load_shared("armadillo")
    param = parameterize(mesh.unit_vertices, mesh.faces)
    prepared = codec.prepare_model(mesh, param, [(256, 256)])
    ours = compare(mesh.unit_vertices, prepared.lossless_reconstruction(), mesh.faces)
    exact = geometry_image(param, mesh.unit_vertices, 256, 256).reconstruction
    truth = compare(mesh.unit_vertices, exact, mesh.faces)
    assert ours["d_H"] == pytest.approx(truth["d_H"], rel=1e-3)
    assert ours["d_r"] == pytest.approx(truth["d_r"], rel=1e-4)


# --------------------------------------------------------------------------- #
# Grid-only files


@pytest.mark.slow
def test_grid_only_file_holds_the_layers_and_decodes_to_the_grid_mesh(encoded):
    from sgi.codec.container import GRID_ONLY_VERSION
    from sgi.codec.geometry_image import grid_faces

    full = Container.parse(bytes(codec.to_container(encoded)))
    data = bytes(codec.to_container(encoded, grid_only=True))
    assert data[8] == GRID_ONLY_VERSION
    grid = Container.parse(data)
    assert sorted(grid.sections) == ["layer1", "layer2", "layer3"]
    assert all(grid.sections[k] == full.sections[k] for k in grid.sections)
    # The layers are all that is left: the header is a few hundred bytes.
    assert len(data) - encoded.layer_bytes < 2000 < len(bytes(full)) - encoded.layer_bytes
    decoded = codec.decode_container(grid)
    reference = codec.decode_container(full)
    assert decoded.grid_only and not reference.grid_only
    np.testing.assert_array_equal(decoded.image, reference.image)
    h, w = SGI_RES[-1][1], SGI_RES[-1][0]
    assert decoded.vertices.shape == (h * w + 2, 3)
    np.testing.assert_array_equal(decoded.faces, grid_faces(w, h))
    # Pixel (i, j) is vertex i * w + j; the caps are the means of the end rows.
    np.testing.assert_array_equal(decoded.vertices[: h * w], reference.image.reshape(-1, 3))
    np.testing.assert_allclose(decoded.vertices[-1], reference.image[-1].mean(axis=0))
    # Closed: every edge in exactly two faces, seam welded, Euler characteristic 2.
    F = decoded.faces
    edges = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    assert np.all(counts == 2)
    assert len(decoded.vertices) - len(counts) + len(F) == 2
    # Up to a layer works as for a full file.
    assert codec.decode_container(grid, upto_layer=1).image.shape == (64, 64, 3)


@pytest.mark.slow
def test_grid_only_flag_needs_version_2_and_truncations_are_refused(encoded):
    grid = codec.to_container(encoded, grid_only=True)
    as_v1 = Container(grid.header, grid.sections, version=1)
    with pytest.raises(ContainerError, match="grid-only files are format version 2"):
        codec.decode_container(Container.parse(bytes(as_v1)))
    bad_flag = Container({**grid.header, "grid_only": 1}, grid.sections, version=2)
    with pytest.raises(ContainerError, match="must be a bool"):
        codec.decode_container(Container.parse(bytes(bad_flag)))
    # A version-2 file without the flag is read as a full file: it lacks the faces.
    no_flag = Container(
        {k: v for k, v in grid.header.items() if k != "grid_only"}, grid.sections, version=2
    )
    with pytest.raises(ContainerError, match="no 'faces' section"):
        codec.decode_container(Container.parse(bytes(no_flag)))
    data = bytes(grid)
    for cut in range(0, len(data), max(1, len(data) // 97)):
        with pytest.raises(ContainerError):
            codec.decode_container(Container.parse(data[:cut]))
    # The normalization is all the header must still hold.
    header = {**grid.header, "mesh": {**grid.header["mesh"], "scale": -1.0}}
    with pytest.raises(ContainerError, match="scale must be positive"):
        codec.decode_container(Container(header, grid.sections, version=2))


def test_a_layer_smaller_than_the_tile_is_one_tile(prepared):
    # SGI_RES has 64-pixel layers under a 128 top: 128-pixel tiles must still code.
    p = prepared["sgi"]
    enc = codec.encode_model(p, codec.budget_bytes(p, bpp=1.0), 128, split=(0.25, 0.25, 0.5))
    whole = codec.encode_model(p, codec.budget_bytes(p, bpp=1.0), None, split=(0.25, 0.25, 0.5))
    for a, b in zip(enc.encodings, whole.encodings, strict=True):
        assert a.codestream == b.codestream  # every layer fits one 128 tile


@pytest.mark.slow
def test_grid_only_commands_encode_decode_and_eval(tmp_path):
    # A GI needs no eigen-solve, so this stays fast.
    model = tmp_path / "g.sgi"
    proc, enc = _sgi(
        "encode",
        "--gi",
        "-o",
        model,
        "--res",
        64,
        64,
        "--bpp",
        1.0,
        "--grid-only",
        "--budget-scope",
        "layers",
        "--json",
        "--quiet",
    )
    assert proc.returncode == 0, proc.stderr
    assert enc["grid_only"] and enc["file_bytes"] == model.stat().st_size
    assert enc["file_bytes"] - enc["layer_bytes"] < 2000
    assert 0 < enc["p2s_rms"] <= enc["hausdorff"]
    proc, dec = _sgi("decode", model, "-o", tmp_path / "g.ply", "--json")
    assert proc.returncode == 0, proc.stderr
    assert dec["grid"] and dec["grid_only"] and dec["vertices"] == 64 * 64 + 2
    assert dec["faces"] == 2 * 64 * 63 + 2 * 64
    proc, ev = _sgi("eval", shared_spot(), model, "--json")
    assert proc.returncode == 0, proc.stderr
    assert ev["grid_only"] and ev["d_H"] is None and ev["d_r"] is None
    assert ev["p2s_rms"] == pytest.approx(enc["p2s_rms"], rel=1e-12)
    assert ev["bytes"] == enc["layer_bytes"]


# --------------------------------------------------------------------------- #
# Hostile files (issue 15): sizes checked before anything is allocated


def _flip_siz_width(codestream: bytes, bit: int) -> bytes:
    """One bit of the SIZ Xsiz field flipped (bytes 8..11 of the codestream, T.800 A.5.1)."""
    data = bytearray(codestream)
    data[8 + 3 - bit // 8] ^= 1 << (bit % 8)
    return bytes(data)


def _write_bomb(path, container: Container, **changes) -> None:
    """The container rewritten with ``changes`` to its sections (every CRC recomputed)."""
    path.write_bytes(bytes(Container(container.header, {**container.sections, **changes})))


@pytest.mark.slow
def test_a_siz_width_flipped_behind_valid_crcs_is_refused_before_openjpeg_decodes(
    encoded, tmp_path
):
    from peak_rss import run_measured, sgi_command

    container = Container.parse(bytes(codec.to_container(encoded)))
    # Bit 18 of the top layer's width: 128 becomes 262,272 pixels, 33.6 M pixels
    # for OpenJPEG to allocate (874 MB peak before the check came first).
    bomb = _flip_siz_width(container.sections["layer3"], 18)
    from sgi.codec import jp2k

    assert jp2k.Codestream.parse(bomb).grid.width == 128 + (1 << 18)
    _write_bomb(tmp_path / "siz.sgi", container, layer3=bomb)
    with pytest.raises(
        ContainerError, match=r"layers\[2\]: codestream is 262272 x 128, header 128 x 128"
    ):
        codec.decode_container(Container.parse((tmp_path / "siz.sgi").read_bytes()))
    rc, _, err, peak_mb = run_measured(
        sgi_command("decode", tmp_path / "siz.sgi", "-o", tmp_path / "out.ply")
    )
    assert rc == 2 and len(err.strip().splitlines()) == 1 and "262272 x 128" in err, err
    assert peak_mb < 256, peak_mb
    # The decoder on its own refuses a shape other than the one it is told to expect.
    with pytest.raises(CodecError, match="says 262272 x 128, expected 128 x 128"):
        jp2k.decode(bomb, shape=(128, 128))


@pytest.mark.slow
def test_a_zlib_bomb_of_faces_is_refused_by_the_vertex_count(encoded, tmp_path):
    from peak_rss import run_measured, sgi_command

    container = Container.parse(bytes(codec.to_container(encoded)))
    n = container.header["mesh"]["vertices"]
    # A closed genus-0 mesh has exactly 2 n - 4 faces (Euler: n - 3f/2 + f = 2).
    assert container.header["mesh"]["faces"] == 2 * n - 4 == len(encoded.prepared.mesh.faces)
    # The issue's bomb: 22.4 M zero faces (every one degenerate), the most the
    # per-section cap let through, in a section of a few hundred kB.
    faces = (1 << 28) // 12
    header = {**container.header, "mesh": {**container.header["mesh"], "faces": faces}}
    sections = {**container.sections, "faces": zlib.compress(bytes(faces * 12), 9)}
    path = tmp_path / "faces.sgi"
    path.write_bytes(bytes(Container(header, sections)))
    assert path.stat().st_size < 400_000
    rc, _, err, peak_mb = run_measured(sgi_command("decode", path, "-o", tmp_path / "out.ply"))
    assert rc == 2 and f"{faces} faces" in err and not (tmp_path / "out.ply").exists(), err
    assert peak_mb < 256, peak_mb
    # Vertex counts themselves are capped, so 2 n - 4 cannot be made large instead.
    big = {
        **container.header,
        "mesh": {**container.header["mesh"], "vertices": 1 << 26, "faces": (1 << 27) - 4},
        "param": {**container.header["param"], "cylinder_vertices": (1 << 26) - 10},
    }
    big["param"]["removed_vertices"] = 10
    with pytest.raises(ContainerError, match="more than the"):
        codec.decode_container(Container(big, container.sections))


def test_a_section_that_inflates_past_its_declared_size_stops_at_that_size():
    from sgi.codec.container import unpack_array

    # 64 MB of zeros where 12 bytes are declared: the inflater stops after 13.
    bomb = zlib.compress(bytes(1 << 26), 9)
    with pytest.raises(ContainerError, match="holds more than 12 bytes"):
        unpack_array(bomb, "<i4", (1, 3), "faces")


@pytest.mark.slow
def test_trailing_junk_is_refused_from_the_prefix_without_reading_the_file(encoded, tmp_path):
    from peak_rss import run_measured, sgi_command

    path = tmp_path / "junk.sgi"
    data = bytes(codec.to_container(encoded))
    path.write_bytes(data)
    with open(path, "r+b") as f:
        f.truncate(len(data) + (200 << 20))  # 200 MB of (sparse) zeros after the file
    rc, _, err, peak_mb = run_measured(sgi_command("decode", path, "-o", tmp_path / "out.ply"))
    assert rc == 2 and "has trailing bytes" in err, err
    assert peak_mb < 150, peak_mb  # the file was 276 MB of RSS before the check came first


def test_a_sampled_split_search_measures_exactly_its_sample(prepared, monkeypatch):
    # Above SPLIT_SAMPLE_ABOVE vertices the candidates are measured on a seeded
    # sample: its d_r and d_H must be those of the whole decode at the sampled
    # vertices (their stars make the Laplacian rows exact), and the model keeps
    # the whole decode of the chosen split.
    p = prepared["sgi"]
    monkeypatch.setattr(codec, "SPLIT_SAMPLE_ABOVE", 0)
    monkeypatch.setattr(codec, "SPLIT_SAMPLE_VERTICES", 800)
    patch, faces, rows = codec._split_sample(p.mesh.faces, p.mesh.n_vertices)
    sampled = patch[rows]
    assert len(sampled) == 800 and np.isin(p.mesh.faces, patch).any(axis=1).sum() >= len(faces)
    enc = codec.encode_model(p, codec.budget_bytes(p, bpp=1.0), TILE, split_steps=2)
    V = p.mesh.unit_vertices
    from sgi.codec.metrics import laplacian_coordinates

    reference = laplacian_coordinates(V, p.mesh.faces)
    for tried in enc.search.tried:
        shares = tried["split"]
        encs = [
            None if s == 0 else codec.jp2k.encode_lossy(q.pixels, int(round(s * enc.target_bytes)))
            for q, s in zip(p.quantized, shares, strict=True)
        ]
        if shares == enc.split:
            encs = enc.encodings
        whole = codec._decoded_vertices(p, encs)
        part = codec._decoded_vertices(p, encs, patch)
        np.testing.assert_array_equal(part, whole[patch])
        if shares != enc.split:
            continue
        assert tried["d_r"] == pytest.approx(rms_error(V[sampled], whole[sampled]), rel=1e-12)
        lap = laplacian_coordinates(whole, p.mesh.faces)
        assert tried["d_H"] == pytest.approx(rms_error(reference[sampled], lap[sampled]), rel=1e-9)
        np.testing.assert_array_equal(enc.vertices, whole)
