"""The client's per-refinement output (issue 6): renders, meshes, progress.jsonl, summary.json."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest
import trimesh
from PIL import Image

from sgi.client.refine import RefinementWriter
from sgi.codec import model as codec
from sgi.codec.param import parameterize
from sgi.codec.spectrum import manifold_harmonics


@pytest.fixture(scope="module")
def decodes(load_shared, tmp_path_factory):
    """Spot as a 2-layer SGI, decoded from layer 1 and from both layers."""
    mesh = load_shared("spot")
    basis = manifold_harmonics(
        mesh, 400, cache_dir=tmp_path_factory.getbasetemp() / "refine-harmonics"
    )
    param = parameterize(mesh.unit_vertices, mesh.faces)
    prepared = codec.prepare_model(mesh, param, [(32, 32), (64, 64)], basis, [0.04])
    budget = codec.budget_bytes(prepared, bpp=2.0)
    encoded = codec.encode_model(prepared, budget, 32, split=[0.25, 0.75])
    container = codec.to_container(encoded)
    return [codec.decode_container(container, upto) for upto in (1, 2)]


def test_each_refinement_leaves_render_meshes_and_a_progress_line(decodes, tmp_path):
    writer = RefinementWriter(tmp_path / "out", started=0.0, render_size=(160, 120))
    pngs = []
    for k, decoded in enumerate(decodes, start=1):
        counters = {"packets_received": 10 * k, "packets_lost": k, "slices_concealed": 2 - k}
        record, png = writer.write(decoded, layers_complete=k, counters=counters, final=k == 2)
        pngs.append(png)
        assert record.index == k and record.layers_used == k and record.layers_total == 2
        assert png == (tmp_path / "out" / record.png).read_bytes()
        # The mesh on disk is the decode, in the input's units, with its connectivity.
        loaded = trimesh.load(tmp_path / "out" / record.ply, process=False)
        expected = decoded.normalization.from_unit(decoded.vertices)
        np.testing.assert_allclose(loaded.vertices, expected, rtol=0, atol=1e-5)
        np.testing.assert_array_equal(loaded.faces, decoded.faces)
        glb = trimesh.load(tmp_path / "out" / record.glb, force="mesh", process=False)
        assert len(glb.faces) == len(decoded.faces)

    lines = [json.loads(x) for x in (tmp_path / "out" / "progress.jsonl").read_text().splitlines()]
    assert [x["layers_complete"] for x in lines] == [1, 2]
    assert [x["packets_received"] for x in lines] == [10, 20]
    assert [x["slices_concealed"] for x in lines] == [1, 0]
    assert lines[0]["seconds"] <= lines[1]["seconds"]
    assert [x["final"] for x in lines] == [False, True]

    # The render is of the model (not a blank frame) and the refinement changes it.
    frames = [np.asarray(Image.open(io.BytesIO(p)).convert("RGB"), float) for p in pngs]
    assert frames[0].shape == (120, 160, 3)
    assert (frames[0] < 250).any(axis=2).mean() > 0.05
    assert np.abs(frames[0] - frames[1]).mean() > 0.01

    summary = writer.finish({"packets_received": 20, "deadline_reached": False})
    on_disk = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert on_disk == summary
    assert summary["refinements"] == 2 and summary["final_layers_used"] == 2
    assert summary["time_to_first_preview"] == lines[0]["preview_seconds"]
    assert all(x["preview_seconds"] <= x["seconds"] for x in lines)
    # The preview's stages are timed apart: the render, then its PNG on disk.
    assert all(x["render_seconds"] > 0 and x["png_seconds"] > 0 for x in lines)
    assert summary["time_to_final_quality"] == lines[1]["seconds"]
    assert not list((tmp_path / "out").glob(".*tmp*"))


def test_unknown_counter_is_refused_and_nothing_written(decodes, tmp_path):
    writer = RefinementWriter(tmp_path, render_size=None)
    with pytest.raises(ValueError, match="unknown counters"):
        writer.write(decodes[0], 1, {"packets_dropped": 3})
    assert (tmp_path / "progress.jsonl").read_text() == ""
    assert writer.finish({})["time_to_first_preview"] is None


@pytest.mark.slow  # the synthetic model's eigen-solve
def test_one_layer_more_per_refinement(tmp_path_factory):
    # Issue 16: layers that arrive while a refinement renders are shown one at a time.
    from stream_helpers import synthetic_container

    from sgi.client.refine import one_layer_more
    from sgi.transport.streaming import Manifest, StreamableModel

    container = synthetic_container(tmp_path_factory.mktemp("one-layer"), grid_only=True)
    model = StreamableModel.from_container("m", container)
    manifest = Manifest.parse(model.manifest)
    units = {i: u.data for i, u in enumerate(model.units)}
    layer_of = manifest.unit_layers
    steps = [(0, {0}, True), (1, {0, 1}, True), (2, {0, 1, 2}, False)]
    for refined, expected_layers, more in steps:
        kept, again = one_layer_more(manifest, units, refined)
        assert again is more
        assert {int(layer_of[u]) for u in kept} == expected_layers
        assert all(kept[u] == units[u] for u in kept)
    # Only what is complete counts: the third layer half there leaves two layers whole.
    partial = {u: d for u, d in units.items() if layer_of[u] < 2 or u % 2}
    kept, again = one_layer_more(manifest, partial, 1)
    assert not again and kept == partial
