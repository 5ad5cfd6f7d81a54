"""The isometric phase (issue 12): its algebra against brute force, and its effect on limbs."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from conftest import star_body

from sgi.codec.param import (
    parameterize,
    quasi_conformal_ratios,
    signed_areas_2d,
    unwrap_faces,
)
from sgi.codec.param.isometric import (
    isometric_energy,
    jacobians,
    max_steps,
    minimize_isometric,
    slim_weights,
    surface_frames,
    svd_2x2,
    symmetric_dirichlet,
)
from sgi.errors import ParameterizationError


def _twice_area(corners):
    e1, e2 = corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]
    return e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]


def test_max_step_is_the_first_collapse_found_by_brute_force():
    rng = np.random.default_rng(7)
    corners = rng.standard_normal((400, 3, 2))
    corners[_twice_area(corners) < 0] = corners[_twice_area(corners) < 0][:, ::-1]
    direction = 2.0 * rng.standard_normal((400, 3, 2))
    t = max_steps(corners, direction)
    finite = np.isfinite(t)
    assert 0.3 < finite.mean() < 1.0  # both kinds occur
    assert np.all(t[finite] > 0)
    # At the bound the face has collapsed (relative to its size there) ...
    at = corners[finite] + t[finite, None, None] * direction[finite]
    size = np.linalg.norm(at - at.mean(axis=1, keepdims=True), axis=(1, 2)) ** 2
    np.testing.assert_array_less(np.abs(_twice_area(at)) / size, 1e-9)
    # ... and on a fine grid of steps before it (or up to 100 when there is none)
    # every face is still positively oriented.
    for fraction in np.linspace(0.0, 0.999, 400):
        step = fraction * np.where(finite, t, 100.0)
        assert np.all(_twice_area(corners + step[:, None, None] * direction) > 0)
    # Just past the bound the face is flipped.
    past = corners[finite] + (t[finite] * (1 + 1e-6))[:, None, None] * direction[finite]
    assert np.all(_twice_area(past) < 0)


def test_max_step_of_a_pure_translation_or_scaling_is_inf():
    corners = np.array([[[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]])
    assert max_steps(corners, np.ones_like(corners))[0] == np.inf
    assert max_steps(corners, corners)[0] == np.inf  # growing
    assert max_steps(corners, -corners)[0] == pytest.approx(1.0)  # shrinking to a point


def test_svd_and_slim_weights_match_numpy_and_the_energy():
    rng = np.random.default_rng(3)
    J = rng.standard_normal((500, 2, 2))
    J[np.linalg.det(J) < 0, 0] *= -1
    phi, s1, s2, theta = svd_2x2(J)
    np.testing.assert_allclose(np.c_[s1, s2], np.linalg.svd(J)[1], rtol=1e-10)

    def rot(a):
        return np.stack(
            [np.stack([np.cos(a), -np.sin(a)], -1), np.stack([np.sin(a), np.cos(a)], -1)], -2
        )

    S = np.zeros_like(J)
    S[:, 0, 0], S[:, 1, 1] = s1, s2
    np.testing.assert_allclose(rot(phi) @ S @ rot(theta), J, atol=1e-12)
    # Symmetric Dirichlet from the singular values; 4 at a rotation, where W = 2 I.
    np.testing.assert_allclose(symmetric_dirichlet(J), s1**2 + s2**2 + s1**-2 + s2**-2, rtol=1e-10)
    R = rot(np.array([0.4]))
    assert symmetric_dirichlet(R)[0] == pytest.approx(4.0)
    W, target = slim_weights(R)
    np.testing.assert_allclose(W[0], 2 * np.eye(2), atol=1e-12)
    np.testing.assert_allclose(target[0], 2 * R[0], atol=1e-12)
    flipped = R.copy()
    flipped[:, 0] *= -1
    assert symmetric_dirichlet(flipped)[0] == np.inf


def test_jacobian_of_a_scaled_copy_of_the_surface():
    rng = np.random.default_rng(5)
    V = rng.standard_normal((3, 3))
    F = np.array([[0, 1, 2]])
    dx, dy, area = surface_frames(V, F, scale=2.0)
    assert area[0] == pytest.approx(2.0 * np.linalg.norm(np.cross(V[1] - V[0], V[2] - V[0])))
    # The scaled face in its own frame, scaled by 3 more and rotated: J is 3 R.
    p = 2.0 * (V - V[0])
    x = p[1] / np.linalg.norm(p[1])
    y = np.cross(np.cross(p[1], p[2]), p[1])
    y /= np.linalg.norm(y)
    flat = np.c_[p @ x, p @ y]
    c, s = np.cos(1.1), np.sin(1.1)
    corners = (3.0 * flat @ np.array([[c, -s], [s, c]]).T)[None]
    J = jacobians(corners, dx, dy)[0]
    np.testing.assert_allclose(J, 3.0 * np.array([[c, -s], [s, c]]), atol=1e-12)


def _small_star():
    """A 2,562-vertex version of conftest's star_body: five thin arms of length 2.5."""
    sphere = trimesh.creation.icosphere(subdivisions=4)
    V, F = np.asarray(sphere.vertices, float), np.asarray(sphere.faces, np.int64)
    dirs = trimesh.creation.icosphere(subdivisions=0).vertices[:5]
    dirs = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    cos = (V @ dirs.T).max(axis=1)
    t = np.clip((cos - np.cos(0.3)) / (1 - np.cos(0.3)), 0, 1)
    return V * (1 + 2.5 * t**0.5)[:, None], F


def _phase_against_start(V, F, param, iterations, area_weight=0.0):
    """The phase from ``param``; by default the symmetric Dirichlet alone (no area term)."""
    cut = param.cut
    Vc = V[cut.kept]
    uv, energy = minimize_isometric(
        Vc,
        cut.faces,
        cut.loops,
        param.vertex_uv,
        param.face_uv,
        iterations=iterations,
        area_weight=area_weight,
    )
    after = unwrap_faces(uv, cut.faces)
    assert energy == pytest.approx(isometric_energy(Vc, cut.faces, after, area_weight=area_weight))
    before = isometric_energy(Vc, cut.faces, param.face_uv, area_weight=area_weight)
    return cut, Vc, after, before, energy, uv


@pytest.fixture(scope="module")
def small_star():
    V, F = _small_star()
    return V, F, parameterize(V, F, map="stretch", axis="pca")


def test_phase_lowers_energy_and_anisotropy_without_flips_on_a_star(small_star):
    V, F, start = small_star
    cut, Vc, after, before, energy, uv = _phase_against_start(V, F, start, iterations=8)
    assert energy < 0.8 * before, (before, energy)
    assert np.all(signed_areas_2d(after) > 0)
    assert signed_areas_2d(after).sum() == pytest.approx(1.0, rel=1e-9)  # tiles the strip once
    for loop, row in zip(cut.loops, (0.0, 1.0), strict=True):
        np.testing.assert_array_equal(uv[loop], start.vertex_uv[loop])
        assert np.all(uv[loop, 1] == row)
    assert np.all((uv[:, 0] >= 0) & (uv[:, 0] < 1))
    anisotropy_before = quasi_conformal_ratios(Vc, cut.faces, start.face_uv)
    anisotropy_after = quasi_conformal_ratios(Vc, cut.faces, after)
    # Measured: max 70 -> 32, p99 34 -> 21, median 6.1 -> 3.3 (15 rounds: max 65,
    # p99 22, median 3.2: the energy weights faces by area, a small one may stay thin).
    assert anisotropy_after.max() < anisotropy_before.max()
    for q, factor in ((99, 0.8), (50, 0.7)):
        assert np.percentile(anisotropy_after, q) < factor * np.percentile(anisotropy_before, q)


def test_folded_start_map_is_refused(small_star):
    V, F, start = small_star
    cut = start.cut
    bad = start.face_uv.copy()
    bad[0] = bad[0, ::-1]
    with pytest.raises(ParameterizationError, match="bijective start map"):
        minimize_isometric(V[cut.kept], cut.faces, cut.loops, start.vertex_uv, bad)


@pytest.mark.slow
def test_phase_on_the_star_body_with_capsule_arms():
    V, F = star_body()
    start = parameterize(V, F, map="stretch", axis="pca")
    cut, Vc, after, before, energy, _ = _phase_against_start(V, F, start, iterations=40)
    assert energy < 0.8 * before  # measured 32.5 -> 24.9 (it stops before 10 rounds)
    assert np.all(signed_areas_2d(after) > 0)
    # Measured, anisotropy p50 / p90 / p99 / p99.9: 5.7 / 17.4 / 46 / 73 -> 3.3 / 12.2 /
    # 25 / 49.  The max rises, 90 -> 106: one small face (the energy weights by area).
    a = quasi_conformal_ratios(Vc, cut.faces, after)
    b = quasi_conformal_ratios(Vc, cut.faces, start.face_uv)
    for q, factor in ((50, 0.7), (90, 0.8), (99, 0.7), (99.9, 0.8)):
        assert np.percentile(a, q) < factor * np.percentile(b, q), q


def test_sliding_boundary_stays_on_its_rows_in_order(small_star):
    V, F, start = small_star
    cut = start.cut
    Vc = V[cut.kept]
    fixed_uv, fixed_energy = minimize_isometric(
        Vc, cut.faces, cut.loops, start.vertex_uv, start.face_uv, iterations=3
    )
    uv, energy = minimize_isometric(
        Vc, cut.faces, cut.loops, start.vertex_uv, start.face_uv, iterations=3, slide=True
    )
    assert np.all(signed_areas_2d(unwrap_faces(uv, cut.faces)) > 0)
    assert energy <= fixed_energy * (1 + 1e-9)
    for loop, row in zip(cut.loops, (0.0, 1.0), strict=True):
        assert np.all(uv[loop, 1] == row)
    assert uv[cut.loops[0][0], 0] == start.vertex_uv[cut.loops[0][0], 0]  # the gauge


def test_the_area_term_narrows_the_area_distortion_on_a_star(small_star):
    # Issue 12: the symmetric Dirichlet alone left the scorpion's log area ratio
    # p5 at -1.68; the area term (AREA_WEIGHT) pulls the small faces up.
    import dataclasses

    from sgi.codec.area import area_distortion
    from sgi.codec.param.isometric import AREA_WEIGHT

    V, F, start = small_star
    runs = {}
    for weight in (0.0, AREA_WEIGHT):
        cut, Vc, after, before, energy, uv = _phase_against_start(V, F, start, 8, weight)
        assert energy < before and np.all(signed_areas_2d(after) > 0)
        runs[weight] = area_distortion(dataclasses.replace(start, vertex_uv=uv, face_uv=after), V)
    plain, weighted = runs[0.0], runs[AREA_WEIGHT]
    assert weighted["p5"] > plain["p5"]
    assert weighted["p95"] - weighted["p5"] < plain["p95"] - plain["p5"]
