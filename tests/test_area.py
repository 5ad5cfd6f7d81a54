"""The area-equalizing map of the periodic rectangle (sgi.codec.area)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.fft as sfft
from conftest import icosphere, star_body

from sgi.codec.area import (
    _DiffusionFlow,
    _grid,
    area_distortion,
    deposit,
    equalize_area,
    log_area_ratio,
)
from sgi.codec.param import parameterize, signed_areas_2d
from sgi.errors import ParameterizationError


@pytest.fixture(scope="module")
def sphere():
    V, F = icosphere(3)
    param = parameterize(V, F, map="conformal", axis="pca")
    return V, F, param, equalize_area(param, V)


def test_flow_velocity_is_minus_the_log_gradient_of_an_analytic_density():
    # rho = 2 + cos(2 pi x) cos(pi y / H) has these modes only; at t = 0 the
    # velocity is -grad(rho) / rho exactly.
    g = _grid(64, 1.5)
    x = (np.arange(g.nx) + 0.5) * g.hx
    y = (np.arange(g.ny) + 0.5) * g.hy
    X, Y = np.meshgrid(x, y)
    rho = 2 + np.cos(2 * np.pi * X) * np.cos(np.pi * Y / g.height)
    vel, residual = _DiffusionFlow(rho, g).fields(0.0)
    vx = 2 * np.pi * np.sin(2 * np.pi * X) * np.cos(np.pi * Y / g.height) / rho
    vy = np.pi / g.height * np.cos(2 * np.pi * X) * np.sin(np.pi * Y / g.height) / rho
    np.testing.assert_allclose(vel[1:-1, :, 0], vx, atol=1e-9)
    np.testing.assert_allclose(vel[1:-1, :, 1], vy, atol=1e-9)
    assert residual == pytest.approx(0.5, abs=1e-3)
    # The heat equation damps that mode by exp(-|k|^2 t).
    t = 0.01
    _, later = _DiffusionFlow(rho, g).fields(t)
    k2 = (2 * np.pi) ** 2 + (np.pi / g.height) ** 2
    peak = np.abs(np.cos(2 * np.pi * x)).max() * np.abs(np.cos(np.pi * y / g.height)).max()
    assert later == pytest.approx(0.5 * peak * np.exp(-k2 * t), rel=1e-6)
    assert g.ny == sfft.next_fast_len(g.ny, real=True)


def test_deposit_conserves_mass_and_reflects_at_the_cuts():
    rng = np.random.default_rng(0)
    g = _grid(32, 1.0)
    pts = np.column_stack([rng.uniform(-1, 2, 500), rng.uniform(0, 1, 500)])
    mass = rng.uniform(0, 1, 500)
    density = deposit(pts, mass, g)
    assert density.sum() * g.hx * g.hy == pytest.approx(mass.sum())
    # A point on v = 0 puts all its mass in row 0.
    one = deposit(np.array([[0.5, 0.0]]), np.array([1.0]), g)
    assert one[0].sum() * g.hx * g.hy == pytest.approx(1.0)


def test_sphere_goes_to_archimedes_equal_area_projection(sphere):
    # On the sphere the area-preserving map of the cylinder is Lambert's:
    # v is linear in the height along the axis (Archimedes' hat-box
    # theorem), u the angle around it, which the conformal map already is.
    V, F, param, equal = sphere
    before = area_distortion(param, V)
    after = area_distortion(equal, V)
    assert after["flipped_triangles"] == 0
    assert after["p5"] >= -0.3 and after["p95"] <= 0.3
    assert after["p95"] - after["p5"] < 0.5 * (before["p95"] - before["p5"])
    a, b = param.cut.ends
    axis = (V[b] - V[a]) / np.linalg.norm(V[b] - V[a])
    z = V[param.cut.kept] @ axis
    z0 = z[param.cut.loops[0]].mean()
    z1 = z[param.cut.loops[1]].mean()
    lambert = (z - z0) / (z1 - z0)
    conformal_error = np.abs(param.vertex_uv[:, 1] - lambert).max()
    assert np.abs(equal.vertex_uv[:, 1] - lambert).max() < 0.03 < conformal_error
    du = equal.vertex_uv[:, 0] - param.vertex_uv[:, 0]
    assert np.abs(du - np.round(du)).max() < 0.03


def test_the_map_keeps_the_rectangle_its_cuts_and_the_faces(sphere):
    V, F, param, equal = sphere
    uv = equal.vertex_uv
    assert (uv[:, 0] >= 0).all() and (uv[:, 0] < 1).all()
    assert (uv[:, 1] >= 0).all() and (uv[:, 1] <= 1).all()
    loop0, loop1 = param.cut.loops
    assert (uv[loop0, 1] == 0).all() and (uv[loop1, 1] == 1).all()
    # Corners are the vertices' (u, v) up to whole periods, corner 0 in [0, 1).
    corners = equal.face_uv
    wrapped = corners[..., 0] - uv[param.cut.faces, 0]
    np.testing.assert_allclose(wrapped, np.round(wrapped), atol=1e-12)
    np.testing.assert_allclose(corners[..., 1], uv[param.cut.faces, 1])
    assert (corners[:, 0, 0] >= 0).all() and (corners[:, 0, 0] < 1).all()
    # The faces still tile the rectangle once: total area 1, none flipped.
    signed = signed_areas_2d(corners)
    assert (signed > 0).all()
    assert signed.sum() == pytest.approx(1.0, abs=1e-9)
    assert equal.cut is param.cut and equal.modulus == param.modulus


def test_log_area_ratio_is_zero_for_an_area_preserving_layout():
    corners = np.array([[[0, 0], [1, 0], [0, 1]], [[0, 0], [2, 0], [0, 1]]], float)
    np.testing.assert_allclose(log_area_ratio(corners, np.array([3.0, 6.0])), 0.0)
    assert log_area_ratio(corners, np.array([1.0, 1.0]))[0] == pytest.approx(np.log(2 / 3))


def test_bad_arguments_are_one_line_errors(sphere):
    V, F, param, _ = sphere
    with pytest.raises(ParameterizationError, match="alpha"):
        equalize_area(param, V, alpha=0.0)
    with pytest.raises(ParameterizationError, match="grid"):
        equalize_area(param, V, grid=2)


@pytest.mark.slow
def test_star_arms_get_their_share_of_the_rectangle():
    V, F = star_body()
    from sgi.codec.mesh import validate

    assert validate(V, F, "star").ok
    param = parameterize(V, F, map="conformal", axis="pca")
    before = area_distortion(param, V)
    assert before["min"] < -10
    equal = equalize_area(param, V)
    after = area_distortion(equal, V)
    assert after["flipped_triangles"] == 0
    assert after["area_within_1.5"] >= 0.9
