"""The progressive split (issue 13): every layer refines what a client sees."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from sgi.codec import model as codec
from sgi.codec.mesh import mesh_from_arrays
from sgi.codec.param import parameterize
from sgi.codec.spectrum import manifold_harmonics


@pytest.fixture(scope="module")
def prepared(tmp_path_factory):
    # The bumpy ellipsoid of stream_helpers.synthetic_container: content in every layer.
    sphere = trimesh.creation.icosphere(subdivisions=4)
    x, y, z = sphere.vertices.T
    bumps = 1 + 0.08 * np.sin(3 * np.arctan2(y, x)) * (1 - z**2) + 0.03 * np.cos(7 * z)
    mesh = mesh_from_arrays(sphere.vertices * bumps[:, None] * [1.0, 0.8, 0.6], sphere.faces)
    basis = manifold_harmonics(mesh, 300, cache_dir=tmp_path_factory.mktemp("progressive"))
    param = parameterize(mesh.unit_vertices, mesh.faces)
    return codec.prepare_model(mesh, param, [(64, 64), (64, 64), (128, 128)], basis, [0.04, 0.01])


def test_each_layer_of_a_progressive_split_decodes_better(prepared):
    objective = "d_r"
    budget = codec.budget_bytes(prepared, bpp=3.0)
    encoded = codec.encode_model(
        prepared, budget, 64, split_steps=4, objective=objective, progressive=True
    )
    assert encoded.search.progressive and encoded.search.progressive_met
    assert all(share > 0 for share in encoded.split)
    # Measured on the decoder's side: the file decoded up to layer 1, 2, 3.
    container = codec.to_container(encoded)
    mesh = prepared.mesh
    values = []
    for k in (1, 2, 3):
        decoded = codec.decode_container(container, upto_layer=k)
        values.append(
            codec.split_objective(objective, mesh.unit_vertices, decoded.vertices, mesh.faces)
        )
    assert values[0] > values[1] > values[2]
    # And it is the best such split the search tried: no qualifying split is better.
    best = min(t[objective] for t in encoded.search.tried)
    assert values[2] >= best - 1e-12


def test_a_budget_with_no_refining_split_keeps_the_plain_best_and_says_so(prepared):
    # At one step the only splits give one layer everything.
    budget = codec.budget_bytes(prepared, bpp=3.0)
    plain = codec.encode_model(prepared, budget, 64, split_steps=1)
    encoded = codec.encode_model(prepared, budget, 64, split_steps=1, progressive=True)
    assert encoded.search.progressive_met is False
    assert encoded.split == plain.split


def test_cap_base_share_clips_layer_one_and_moves_the_rest_in_proportion():
    # target 8000 B, cap 2100 B: layer 1 may have 2100 / 1.05 / 8000 = 0.25.
    capped = codec.cap_base_share(
        [(0.5, 0.25, 0.25), (0.25, 0.5, 0.25), (1.0, 0.0, 0.0)], 2100, 8000
    )
    cap = 2100 / (1 + codec.JP2K_RATE_TOLERANCE) / 8000
    assert capped[0] == pytest.approx((cap, 0.375, 0.375))
    # A split already under the cap is kept as it is, and clipped copies of it go.
    assert capped[1] == pytest.approx((0.25, 0.5, 0.25))
    assert capped[2] == pytest.approx((cap, 1 - cap, 0.0))
    assert len(capped) == 3
    assert all(sum(s) == pytest.approx(1.0) for s in capped)
    # No cap binds on a budget below it.
    assert codec.cap_base_share([(1.0, 0.0, 0.0)], 9000, 8000) == [(1.0, 0.0, 0.0)]
    with pytest.raises(codec.CodecError, match="cap"):
        codec.cap_base_share([(1.0, 0.0, 0.0)], 0, 8000)


def test_a_capped_progressive_search_keeps_the_base_layer_under_the_cap(prepared):
    budget = codec.budget_bytes(prepared, bpp=3.0)
    plain = codec.encode_model(
        prepared, budget, 64, split_steps=4, objective="d_r", progressive=True
    )
    base = len(plain.encodings[0].codestream)
    cap = base // 2  # binds: the uncapped search gave layer 1 twice this
    encoded = codec.encode_model(
        prepared, budget, 64, split_steps=4, objective="d_r", progressive=True, base_bytes=cap
    )
    assert len(encoded.encodings[0].codestream) <= cap
    assert encoded.split[0] == pytest.approx(cap / (1 + codec.JP2K_RATE_TOLERANCE) / budget)
    assert sum(encoded.split) == pytest.approx(1.0)
    # Every split the search tried respected the cap.
    assert all(t["split"][0] * budget <= cap for t in encoded.search.tried)
