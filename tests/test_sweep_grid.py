"""GridMeasure.from_grid_mesh: which layer's grid a client's decode is (the sweep's measure)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from sgi.errors import SGIError
from sgi.tools.studies.sweep import GridMeasure


def _measure() -> GridMeasure:
    # Two kept vertices sampled from the image, one cut-disk vertex per layer's decode.
    grid = GridMeasure.__new__(GridMeasure)
    grid.layout = SimpleNamespace(
        n_vertices=3,
        kept=np.array([0, 1]),
        removed=np.array([2]),
        vertex_uv=np.array([[0.0, 0.0], [0.0, 1.0]]),
    )
    grid.removed = [np.full((1, 3), float(k)) for k in (1, 2, 3)]
    return grid


def _grid(side: int) -> np.ndarray:
    image = np.zeros((side, side, 3))
    image[-1] = 1.0  # the last row (v = 1)
    return np.concatenate([image.reshape(-1, 3), np.zeros((2, 3))])


def test_a_grid_of_layer_used_is_that_layer():
    out = _measure().from_grid_mesh(_grid(64), 2, (64, 64, 128))
    assert out[2, 0] == 2.0  # layer 2's cut-disk values
    np.testing.assert_array_equal(out[:2, 0], [0.0, 1.0])


def test_a_skipped_layer_leaves_the_top_layers_grid():
    # Two layers used, but the grid is layer 3's: layer 2's header was lost.
    out = _measure().from_grid_mesh(_grid(128), 2, (64, 64, 128))
    assert out[2, 0] == 3.0
    np.testing.assert_array_equal(out[:2, 0], [0.0, 1.0])


def test_a_grid_of_no_layer_is_refused():
    with pytest.raises(SGIError, match="no layer's grid"):
        _measure().from_grid_mesh(_grid(32), 1, (64, 64, 128))
