"""The layers' low-pass reconstructions by a Chebyshev filter, against the exact basis."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.integrate
import scipy.sparse as sp

from sgi.codec import lowpass
from sgi.codec.laplacian import stiffness_matrix, vertex_areas
from sgi.codec.layers import eigenfunction_counts, layer_vertex_signals
from sgi.codec.mesh import mesh_from_arrays
from sgi.codec.metrics import rms_error
from sgi.codec.spectrum import (
    HarmonicBasis,
    eigenfunctions_for_tolerances,
    harmonics_for_tolerances,
    residual_norms,
    solve_harmonics,
)
from sgi.errors import SpectrumError
from tests.conftest import icosphere

EPS = [0.04, 0.01, 0.0075]


def bumpy_sphere(subdivisions: int):
    """An icosphere with a few low-degree bumps, so every band has content."""
    V, F = icosphere(subdivisions)
    x, y, z = V.T
    r = 1.0 + 0.15 * x * y + 0.1 * (3 * z**2 - 1) + 0.03 * np.sin(9 * x) * np.cos(7 * y)
    return V * r[:, None], F


@pytest.fixture(scope="module")
def spot_exact(load_shared):
    mesh = load_shared("spot")
    values, vectors, mass = solve_harmonics(mesh.unit_vertices, mesh.faces, mesh.n_vertices)
    return mesh, HarmonicBasis(values, vectors, mass)


def test_jackson_damped_step_is_a_monotone_filter_within_0_and_1():
    lam_max, cutoff = 1000.0, 50.0
    coefficients = lowpass.low_pass_coefficients(cutoff, lam_max, 400)
    lam = np.linspace(0, lam_max, 20001)
    response = lowpass.filter_response(coefficients, lam, lam_max)
    assert response.min() >= -1e-12 and response.max() <= 1 + 1e-12
    # The Jackson kernel is positive: no ringing beyond the wrap-around of its tails.
    assert np.all(np.diff(response) <= 1e-7)
    assert response[lam < 0.7 * cutoff].min() > 0.99
    assert response[lam > 1.4 * cutoff].max() < 0.01
    # The undamped coefficients are the step's Chebyshev series, by quadrature.
    damping = lowpass.jackson_damping(400)
    assert damping[0] == pytest.approx(1.0) and np.all(np.diff(damping) < 0)
    t_c = 2 * cutoff / lam_max - 1
    for k in (0, 1, 2, 7, 50):
        exact = (
            scipy.integrate.quad(
                lambda theta, k=k: np.cos(k * theta) * (np.cos(theta) <= t_c), 0, np.pi, limit=400
            )[0]
            * (1 if k == 0 else 2)
            / np.pi
        )
        assert coefficients[k] / damping[k] == pytest.approx(exact, abs=1e-8)


def test_filter_is_the_polynomial_of_each_eigenvalue():
    """p(A) x = H diag(p(lambda)) H^T M x, brute force on a small mesh."""
    V, F = bumpy_sphere(2)
    K, mass = stiffness_matrix(V, F), vertex_areas(V, F)
    values, H, _ = solve_harmonics(V, F, len(V))
    lam_max = lowpass.spectrum_bound(K, mass)
    coefficients = [
        lowpass.low_pass_coefficients(c, lam_max, d) for c, d in ((5.0, 70), (40.0, 33), (300, 5))
    ]
    filtered = lowpass.chebyshev_filter(K, mass, V, coefficients, lam_max)
    spectral = H.T @ (mass[:, None] * V)
    for a, y in zip(coefficients, filtered, strict=True):
        gain = lowpass.filter_response(a, values, lam_max)
        np.testing.assert_allclose(y, H @ (gain[:, None] * spectral), atol=1e-10)


@pytest.mark.parametrize("shape", ["sphere", pytest.param("spot", marks=pytest.mark.slow)])
def test_spectrum_bound_is_above_the_largest_eigenvalue_and_near_it(shape, request):
    if shape == "spot":
        mesh, basis = request.getfixturevalue("spot_exact")
        V, F, top = mesh.unit_vertices, mesh.faces, basis.values[-1]
    else:
        V, F = bumpy_sphere(3)
        top = solve_harmonics(V, F, len(V))[0][-1]
    bound = lowpass.spectrum_bound(stiffness_matrix(V, F), vertex_areas(V, F))
    assert top <= bound <= 1.25 * top


@pytest.mark.slow
def test_filtered_layers_meet_each_eps_and_stay_near_the_exact_ones(spot_exact):
    mesh, basis = spot_exact
    X = mesh.unit_vertices
    found = lowpass.low_pass_layers(mesh, EPS)
    exact_counts = eigenfunctions_for_tolerances(residual_norms(basis, X)[:, 0], EPS)
    C = basis.transform(X)
    for i, eps in enumerate(EPS):
        M_i = found.reconstructions[i]
        # Section 3.3's tolerance, max over vertices, measured here afresh.
        worst = np.linalg.norm(X - M_i, axis=1).max()
        assert worst <= eps and worst == pytest.approx(found.max_residuals[i], rel=1e-12)
        # Sylvester's count is the number of exact eigenvalues below the cutoff.
        assert found.counts[i] == np.count_nonzero(basis.values < found.cutoffs[i])
        # Near the exact rule: the count within 10 %, the layer within eps / 10.
        m = exact_counts[i]
        assert abs(found.counts[i] - m) <= 0.1 * m
        assert rms_error(M_i, basis.reconstruct(C, m)) <= 0.1 * eps
        # The least cutoff: a filter a fifth lower misses the tolerance.
        lower = lowpass.low_pass_coefficients(
            0.8 * found.cutoffs[i], found.lambda_max, found.degrees[i]
        )
        below = lowpass.chebyshev_filter(
            stiffness_matrix(X, mesh.faces), basis.mass, X, [lower], found.lambda_max
        )[0]
        assert np.linalg.norm(X - below, axis=1).max() > eps
    assert found.counts == sorted(found.counts)


@pytest.mark.slow
def test_layers_take_the_filtered_reconstructions(spot_exact):
    mesh, _ = spot_exact
    X = mesh.unit_vertices
    found = lowpass.low_pass_layers(mesh, EPS[:2])
    counts = eigenfunction_counts(found, X, EPS[:2])
    assert counts == found.counts
    layers = layer_vertex_signals(X, found, counts)
    np.testing.assert_allclose(layers.sum(axis=0), X, atol=1e-12)
    np.testing.assert_allclose(layers[0], found.reconstructions[0], atol=0)
    np.testing.assert_allclose(layers[:2].sum(axis=0), found.reconstructions[1], atol=1e-12)
    with pytest.raises(SpectrumError, match="filtered reconstructions are for"):
        eigenfunction_counts(found, X, [0.05, 0.01])
    with pytest.raises(SpectrumError, match="not the filter's"):
        layer_vertex_signals(X, found, [counts[0], counts[1] + 1])
    with pytest.raises(SpectrumError, match="decrease"):
        lowpass.low_pass_layers(mesh, [0.01, 0.04])


def test_auto_m_grows_an_exact_basis_to_the_tolerances(monkeypatch, cache_dir):
    """Above the dense limit: the filter predicts m, the banded basis meets every eps."""
    import sgi.codec.spectrum as spectrum

    V, F = bumpy_sphere(3)  # 642 vertices, treated as a large mesh
    mesh = mesh_from_arrays(V, F)
    monkeypatch.setattr(spectrum, "DENSE_LIMIT", 100)
    eps = [0.02, 0.004]
    basis = harmonics_for_tolerances(mesh, eps)
    X = mesh.unit_vertices
    dense = solve_harmonics(X, F, len(X))
    exact = HarmonicBasis(*dense)
    needed = eigenfunctions_for_tolerances(residual_norms(exact, X)[:, 0], eps)
    assert eigenfunction_counts(basis, X, eps) == needed
    np.testing.assert_allclose(basis.values, dense[0][: basis.size], rtol=1e-7, atol=1e-8)
    # The prediction was near what was needed: one solve, no growth past it.
    assert needed[-1] <= basis.size <= spectrum.AUTO_FACTOR * 1.2 * needed[-1] + 40
    # Bounded memory: refused before any solve, so nothing is cached.
    with pytest.raises(SpectrumError, match="GiB limit"):
        harmonics_for_tolerances(mesh, [0.001], max_bytes=1 << 20, cache_dir=cache_dir / "x")
    assert not (cache_dir / "x").exists()


def test_sparse_inputs_of_any_format_give_the_same_filter():
    V, F = bumpy_sphere(2)
    K, mass = stiffness_matrix(V, F), vertex_areas(V, F)
    a = lowpass.low_pass_to_tolerances(K, mass, V, [0.05], count=False)
    b = lowpass.low_pass_to_tolerances(sp.coo_matrix(K), mass, V, [0.05], count=False)
    np.testing.assert_array_equal(a.reconstructions, b.reconstructions)


# --------------------------------------------------------------------------- two levels


def test_the_coarse_space_is_a_partition_of_unity_with_galerkins_operator():
    V, F = bumpy_sphere(4)  # 2,562 vertices
    K, mass = stiffness_matrix(V, F), vertex_areas(V, F)
    P, Kc, mc = lowpass.coarse_space(V, K, mass, 400)
    assert P.shape[0] == len(V) and 300 <= P.shape[1] <= 500
    np.testing.assert_allclose(P.sum(axis=1).A1, 1.0, atol=1e-12)  # every row: weights sum to 1
    assert P.min() >= 0
    # Galerkin: the energy of a prolonged coarse function is the coarse energy.
    f = np.random.default_rng(0).standard_normal(P.shape[1])
    assert f @ (Kc @ f) == pytest.approx((P @ f) @ (K @ (P @ f)), rel=1e-10)
    assert mc.sum() == pytest.approx(mass.sum(), rel=1e-12)  # the lumped mass keeps the area
    np.testing.assert_allclose(Kc @ np.ones(P.shape[1]), 0.0, atol=1e-9)  # constants: no energy
    # Smooth functions: the spectrum's bound falls with the square of the sampling.
    assert lowpass.spectrum_bound(Kc, mc) < 0.2 * lowpass.spectrum_bound(K, mass)


def test_the_stiffest_coarse_functions_are_dropped_and_the_rest_cover_every_vertex(monkeypatch):
    V, F = bumpy_sphere(4)
    K, mass = stiffness_matrix(V, F), vertex_areas(V, F)
    monkeypatch.setattr(lowpass, "COARSE_STIFFNESS", np.inf)
    P, Kc, mc = lowpass.coarse_space(V, K, mass, 400)
    ratio = Kc.diagonal() / mc
    monkeypatch.setattr(lowpass, "COARSE_STIFFNESS", 1.1)  # a low bar, so some are over it
    stiff = np.count_nonzero(ratio > 1.1 * np.median(ratio))
    assert 0 < stiff < 0.5 * len(mc)
    P2, Kc2, mc2 = lowpass.coarse_space(V, K, mass, 400)
    assert P2.shape == (len(V), len(mc) - stiff)
    np.testing.assert_allclose(P2.sum(axis=1).A1, 1.0, atol=1e-12)
    assert mc2.sum() == pytest.approx(mass.sum(), rel=1e-12)
    f = np.random.default_rng(0).standard_normal(P2.shape[1])
    assert f @ (Kc2 @ f) == pytest.approx((P2 @ f) @ (K @ (P2 @ f)), rel=1e-10)  # Galerkin's


@pytest.mark.slow
def test_two_level_layers_meet_each_eps_on_every_vertex_and_stay_near_the_one_level_ones():
    V, F = bumpy_sphere(5)  # 10,242 vertices
    mesh = mesh_from_arrays(V, F)
    X = mesh.unit_vertices
    eps = [0.08, 0.02]  # 0.08: the floor of a 2.5k space (0.0113) is within 0.2 of it
    fine = lowpass.low_pass_layers(mesh, eps, coarse=0)
    two = lowpass.low_pass_layers(mesh, eps, coarse=5000)
    assert fine.coarse_vertices is None and 4000 <= two.coarse_vertices[-1] <= 6000
    # The larger eps ran on a smaller space (its floor allows it), of a lower bound.
    assert lowpass.COARSE_MIN <= two.coarse_vertices[0] < two.coarse_vertices[-1]
    assert two.lambda_maxes[0] < two.lambda_maxes[-1] == two.lambda_max < 0.2 * fine.lambda_max
    for i, e in enumerate(eps):
        # The tolerance rule holds on the mesh's own vertices, measured afresh.
        worst = np.linalg.norm(X - two.reconstructions[i], axis=1).max()
        assert worst <= e and worst == pytest.approx(two.max_residuals[i], rel=1e-12)
        # Near the same layer (measured: 0.061 / 0.10 eps), its count (Weyl) within 15 %.
        assert rms_error(two.reconstructions[i], fine.reconstructions[i]) <= 0.15 * e
        assert abs(two.counts[i] - fine.counts[i]) <= 0.15 * fine.counts[i]

    # An eps below what 5,000 functions reach (within 0.008 of the vertices): no
    # finer space within half the vertices, so the mesh itself.
    tight = lowpass.low_pass_layers(mesh, [0.004], coarse=5000)
    assert tight.coarse_vertices is None
    assert np.linalg.norm(X - tight.reconstructions[0], axis=1).max() <= 0.004
