"""Cotangent Laplacian, manifold harmonics, the tolerance rule, the cache, error measures."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from sgi.codec.eigen import banded_eigenpairs, count_below
from sgi.codec.laplacian import cotangents, stiffness_matrix, vertex_areas
from sgi.codec.mesh import mesh_from_arrays
from sgi.codec.metrics import curvature_db, mean_curvature_error, psnr, rms_error
from sgi.codec.spectrum import (
    HarmonicBasis,
    eigenfunctions_for_tolerances,
    manifold_harmonics,
    residual_norms,
    solve_harmonics,
)
from tests.conftest import icosphere


def gradient_operator(vertices, faces):
    """Per-face gradient of the hat functions, ``G : (3m, n)``, and face areas."""
    p = [vertices[faces[:, i]] for i in range(3)]
    normal = np.cross(p[1] - p[0], p[2] - p[0])
    double_area = np.linalg.norm(normal, axis=1)
    unit = normal / double_area[:, None]
    rows, cols, vals = [], [], []
    for i in range(3):
        edge = p[(i + 2) % 3] - p[(i + 1) % 3]  # opposite corner i, counter-clockwise
        grad = np.cross(unit, edge) / double_area[:, None]
        for d in range(3):
            rows.append(3 * np.arange(len(faces)) + d)
            cols.append(faces[:, i])
            vals.append(grad[:, d])
    n, m = len(vertices), len(faces)
    G = sp.coo_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(3 * m, n)
    )
    return G.tocsr(), double_area / 2


@pytest.mark.parametrize("name", ["spot", "nefertiti"])
def test_stiffness_is_gradient_gram_matrix(load_shared, name):
    """K = G^T A G: the cotangent formula is the Dirichlet energy of P1 functions."""
    mesh = load_shared(name)
    V, F = mesh.unit_vertices, mesh.faces
    K = stiffness_matrix(V, F)
    G, area = gradient_operator(V, F)
    gram = G.T @ sp.diags(np.repeat(area, 3)) @ G
    assert abs(K - K.T).max() == 0
    scale = abs(K).max()
    assert abs(K - gram).max() <= 1e-9 * scale
    np.testing.assert_allclose(K @ np.ones(len(V)), 0, atol=1e-10 * scale)
    assert np.isfinite(cotangents(V, F)).all()


def test_slivers_give_finite_weights():
    # A 0.01-degree sliver and an exactly collapsed corner: large, finite cotangents.
    V = np.array([[0, 0, 0], [1, 0, 0], [0.5, 1e-4, 0], [0.5, 0, 0]], float)
    cot = cotangents(V, np.array([[0, 1, 2], [0, 1, 3]]))
    assert np.isfinite(cot).all()
    assert cot[0].max() > 1e3


@pytest.mark.parametrize("kind", ["barycentric", "voronoi"])
def test_lumped_mass_sums_to_area_and_is_positive(load_shared, kind):
    mesh = load_shared("nefertiti")  # has 1.2-degree, obtuse triangles
    V, F = mesh.unit_vertices, mesh.faces
    areas = vertex_areas(V, F, kind)
    total = 0.5 * np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1)
    assert areas.min() > 0
    assert areas.sum() == pytest.approx(total.sum(), rel=1e-12)


@pytest.fixture(scope="module")
def sphere_dense():
    """``(V, F, values (120,), vectors (2562, 120), mass)`` of the 2,562-vertex icosphere.

    Solved densely (every eigenpair, then the first m kept), so the first 49
    are bit for bit what ``solve_harmonics(V, F, 49)`` gives: one solve for
    the two tests that use it.
    """
    V, F = icosphere(4)
    return (V, F, *solve_harmonics(V, F, 120))


def test_sphere_eigenvalues_approach_l_l_plus_1(sphere_dense):
    V, F, values, vectors, mass = sphere_dense  # 2562 vertices: dense solve
    values, vectors = values[:49], vectors[:, :49]
    np.testing.assert_allclose(vectors.T @ (mass[:, None] * vectors), np.eye(49), atol=1e-8)
    for ell in range(7):
        group = values[ell**2 : (ell + 1) ** 2]  # multiplicity 2l + 1
        exact = ell * (ell + 1)
        assert np.abs(group - exact).max() <= 0.02 * max(exact, 1) + 1e-9, (ell, group)
        if ell:  # the cluster is separated from the one below by far more than its spread
            below = values[ell**2 - 1]
            assert group.min() - below > 10 * (group.max() - group.min())
    # Finer spheres get closer: the l = 6 error falls under refinement.
    V3, F3 = icosphere(3)
    coarse = solve_harmonics(V3, F3, 49)[0][36:49]
    assert np.abs(coarse - 42).max() > np.abs(values[36:49] - 42).max()


def test_banded_solver_splits_clusters_correctly(sphere_dense):
    """Bands far narrower than the sphere's multiplicities still give every eigenpair once."""
    V, F, dense, _, _ = sphere_dense
    K = stiffness_matrix(V, F)
    mass = vertex_areas(V, F)
    values, vectors, bands = banded_eigenpairs(K, mass, 120, band=12)
    assert len(bands) > 8
    np.testing.assert_allclose(values, dense, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(vectors.T @ (mass[:, None] * vectors), np.eye(120), atol=1e-8)
    residual = K @ vectors - (mass[:, None] * vectors) * values
    assert np.abs(residual).max() < 1e-8


def test_inertia_counts_eigenvalues_below_a_shift():
    V, F = icosphere(3)
    K, mass = stiffness_matrix(V, F), vertex_areas(V, F)
    dense = solve_harmonics(V, F, len(V))[0]
    M = sp.diags(mass)
    j = 190 + int(np.argmax(np.diff(dense[190:211])))  # a real gap near index 200
    for x in (-1e-3, 1.0, 3.0, 13.0, 100.5, 0.5 * (dense[j] + dense[j + 1])):
        assert count_below(K, M, x) == np.count_nonzero(dense < x)


@pytest.mark.slow
def test_banded_solver_matches_eigsh_on_armadillo(load_shared):
    mesh = load_shared("armadillo")
    V, F = mesh.unit_vertices, mesh.faces
    K, mass = stiffness_matrix(V, F), vertex_areas(V, F)
    values, vectors, _ = banded_eigenpairs(K, mass, 300, band=100)
    reference = np.sort(
        spla.eigsh(K, k=300, M=sp.diags(mass), sigma=-1e-3, return_eigenvectors=False)
    )
    assert abs(values[0]) < 1e-8 and abs(reference[0]) < 1e-8
    np.testing.assert_allclose(values[1:], reference[1:], rtol=1e-6)
    residual = K @ vectors - (mass[:, None] * vectors) * values
    assert np.abs(residual).max() < 1e-8


@pytest.fixture(scope="module")
def spot_full(load_shared):
    mesh = load_shared("spot")
    values, vectors, mass = solve_harmonics(mesh.unit_vertices, mesh.faces, mesh.n_vertices)
    return mesh, HarmonicBasis(values, vectors, mass)


def test_full_basis_reconstructs_spot_exactly(spot_full):
    mesh, basis = spot_full
    X = mesh.unit_vertices
    np.testing.assert_allclose(basis.reconstruct(basis.transform(X)), X, rtol=0, atol=1e-8)
    assert basis.values[0] == pytest.approx(0, abs=1e-9) and np.all(np.diff(basis.values) >= 0)


def test_reconstruction_error_falls_with_m(spot_full):
    mesh, basis = spot_full
    X = mesh.unit_vertices
    C = basis.transform(X)
    norms = residual_norms(basis, X, C)
    # The residual's M-norm is a projection error: it can only fall.  Check it
    # from the explicit reconstructions, which also checks residual_norms.
    ms = [0, 5, 20, 100, 400, 1500, mesh.n_vertices]
    m_norm = []
    for m in ms:
        r = X - basis.reconstruct(C, m)
        sq = np.sum(r**2, axis=1)
        np.testing.assert_allclose(
            norms[m], [np.sqrt(sq.max()), np.sqrt(sq.mean())], rtol=1e-9, atol=1e-12
        )
        m_norm.append(np.sqrt(np.sum(basis.mass * sq)))
    assert np.all(np.diff(m_norm) < 0)
    assert np.all(np.diff(norms[ms, 1]) < 0)
    assert norms[-1, 0] < 1e-8


def test_tolerance_rule_is_tight(spot_full):
    mesh, basis = spot_full
    X = mesh.unit_vertices
    C = basis.transform(X)
    tolerances = [0.04, 0.02, 0.01, 0.005]
    chosen = eigenfunctions_for_tolerances(residual_norms(basis, X, C)[:, 0], tolerances)
    assert chosen == sorted(chosen)
    for eps, m in zip(tolerances, chosen, strict=True):
        worst = lambda k: np.linalg.norm(X - basis.reconstruct(C, k), axis=1).max()  # noqa: E731
        assert worst(m) <= eps < worst(m - 1)
        # "smallest": no smaller m satisfies it either.
        table = residual_norms(basis, X, C)[:m, 0]
        assert (table > eps).all()
    assert eigenfunctions_for_tolerances(np.array([1.0, 0.5]), [0.1]) == [None]


def test_cache_serves_second_solve_and_smaller_m(load_shared, cache_dir):
    mesh = load_shared("armadillo")
    first = manifold_harmonics(mesh, 40)
    assert not first.cached and first.solve_seconds > 0
    second = manifold_harmonics(mesh, 25)
    assert second.cached
    np.testing.assert_array_equal(second.values, first.values[:25])
    np.testing.assert_array_equal(second.vectors, first.vectors[:, :25])
    # A damaged entry is a miss, not a crash.
    (entry,) = (cache_dir / "harmonics").glob("*.npz")
    entry.write_bytes(b"not an npz")
    third = manifold_harmonics(mesh, 25)
    assert not third.cached
    np.testing.assert_allclose(third.values, first.values[:25], rtol=1e-7, atol=1e-9)
    # Another mass kind is another entry.
    assert not manifold_harmonics(mesh, 10, mass="voronoi").cached


@pytest.mark.slow
def test_a_larger_m_goes_on_from_the_cached_pairs(load_shared, cache_dir):
    """The banded solve keeps the cached pairs (proved by inertia) and solves only the rest."""
    mesh = load_shared("armadillo")
    first = manifold_harmonics(mesh, 40)
    grown = manifold_harmonics(mesh, 90)
    assert not grown.cached and grown.size == 90
    # The kept pairs are the cached ones, bit for bit: at least the lower three quarters.
    np.testing.assert_array_equal(grown.vectors[:, :30], first.vectors[:, :30])
    fresh = manifold_harmonics(mesh, 90, use_cache=False)
    np.testing.assert_allclose(grown.values, fresh.values, rtol=1e-7, atol=1e-9)
    gram = grown.vectors.T @ (grown.mass[:, None] * grown.vectors)
    np.testing.assert_allclose(gram, np.eye(90), atol=1e-7)
    assert manifold_harmonics(mesh, 90).cached  # the entry now holds all 90


def test_error_measures_against_exact_values(load_shared):
    mesh = load_shared("spot")
    V, F = mesh.unit_vertices, mesh.faces
    shift = np.array([0.003, -0.004, 0.0])
    assert rms_error(V, V) == 0
    assert rms_error(V, V + shift) == pytest.approx(0.005, rel=1e-12)
    assert psnr(0.01) == pytest.approx(40.0) and curvature_db(1e-3) == pytest.approx(30.0)
    # K 1 = 0, so a translation leaves every cotangent-Laplacian vector alone;
    # cotangents are scale-free, so scaling by s scales K v by s.
    assert mean_curvature_error(V, V + shift, F) < 1e-12
    KV = stiffness_matrix(V, F) @ V
    expected = 0.02 * np.sqrt(np.mean(np.sum(KV**2, axis=1)))
    assert mean_curvature_error(V, 1.02 * V, F) == pytest.approx(expected, rel=1e-9)
    bumped = V.copy()
    bumped[0] += 0.01
    assert mean_curvature_error(V, bumped, F) > 0


def test_sgi_spectrum_cli(tmp_path, cache_dir):
    out = tmp_path / "spectrum"
    cmd = [
        sys.executable,
        "-m",
        "sgi.tools.cli",
        "spectrum",
        "--m",
        "200",
        "--eps",
        "0.04",
        "0.001",
        "--out",
        str(out),
        "--json",
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout)
    assert report["eigenfunctions"] == 200 and not report["cached"]
    first, second = report["tolerances"]
    assert first["reached"] and first["max_residual"] <= 0.04
    assert not second["reached"] and second["m"] is None
    assert "not reached" in proc.stderr and "raise --m" in proc.stderr
    files = sorted(p.name for p in out.iterdir())
    assert files == sorted(report["files"])
    assert "coefficients.png" in files and (out / "coefficients.png").read_bytes()[:4] == b"\x89PNG"
    recon = {r["m"]: r for r in report["reconstructions"]}
    assert recon[10]["d_r"] > recon[200]["d_r"]
    # The PLYs are in the input's units: the m = 200 one is close to the input.
    from sgi.codec.mesh import load_mesh

    spot = load_mesh()
    approx = load_mesh(out / "reconstruction-m0200.ply")
    scale = spot.normalization.scale
    assert rms_error(spot.vertices, approx.vertices) * scale == pytest.approx(
        recon[200]["d_r"], rel=1e-5
    )
    again = subprocess.run(cmd[:-3] + ["--json"], capture_output=True, text=True, timeout=600)
    assert json.loads(again.stdout)["cached"] is True


@pytest.mark.parametrize(
    "args,message",
    [
        (["--m", "0"], "--m must be at least 1"),
        (["--m", "99999"], "exceeds the mesh's 2930 vertices"),
        (["--eps", "-1"], "--eps must be positive"),
    ],
)
def test_sgi_spectrum_bad_arguments(tmp_path, args, message):
    out = tmp_path / "out"
    proc = subprocess.run(
        [sys.executable, "-m", "sgi.tools.cli", "spectrum", *args, "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2 and message in proc.stderr
    assert not out.exists()


def test_mesh_from_arrays_accepts_sphere():
    V, F = icosphere(2)
    mesh = mesh_from_arrays(V, F)
    assert mesh.n_vertices == len(V)
