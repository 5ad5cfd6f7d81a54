"""The Draco baseline of the rate-distortion study (issue 4): it fits the budget and is measured."""

from __future__ import annotations

import numpy as np
import pytest

from sgi.codec.metrics import surface_distance
from sgi.errors import CodecError
from sgi.tools.studies.draco import draco_bytes, draco_decode, encode_to_budget


@pytest.fixture(scope="module")
def spot(load_shared):
    mesh = load_shared("spot")
    return mesh.unit_vertices, mesh.faces


def test_draco_round_trip_is_within_its_quantization_step(spot):
    V, F = spot
    for bits in (10, 14):
        dV, dF = draco_decode(draco_bytes(V, F, bits))
        assert dF.shape == F.shape
        # Draco quantizes each coordinate to 2**bits steps over the largest extent.
        step = np.ptp(V, axis=0).max() / (2**bits - 1)
        d = surface_distance(V, F, dV, dF, np.random.default_rng(0), 2000)
        assert d["hausdorff"] <= np.sqrt(3) * step


def test_budget_is_met_and_smaller_budgets_cost_accuracy(spot):
    V, F = spot
    results = [
        encode_to_budget(V, F, budget, quantization_bits=(8, 11, 14), samples=3000)
        for budget in (600, 1500, 4000)
    ]
    for budget, r in zip((600, 1500, 4000), results, strict=True):
        assert len(r.data) <= budget
        assert r.faces_kept == len(r.faces) and r.quantization_bits in (8, 11, 14)
        # The figures are those of the decoded file.
        dV, dF = draco_decode(r.data)
        np.testing.assert_array_equal(dF, r.faces)
        again = surface_distance(V, F, dV, dF, np.random.default_rng(0), 3000)
        assert again == r.distance
        assert {t["bits"] for t in r.tried} == {8, 11, 14}
    # Decimation to fit: fewer faces for less bytes; accuracy falls with the budget.
    faces = [r.faces_kept for r in results]
    assert faces == sorted(faces) and faces[0] < len(F)
    p2s = [r.distance["p2s_rms"] for r in results]
    assert p2s == sorted(p2s, reverse=True)


def test_a_budget_above_the_full_mesh_keeps_every_face(spot):
    V, F = spot
    r = encode_to_budget(V, F, 10**6, quantization_bits=(16,), samples=2000)
    assert r.faces_kept == len(F) and r.quantization_bits == 16
    assert r.distance["hausdorff"] < 1e-4


def test_a_budget_below_any_file_is_a_codec_error(spot):
    V, F = spot
    with pytest.raises(CodecError, match="no Draco file"):
        encode_to_budget(V, F, 40, quantization_bits=(8,), samples=500)
