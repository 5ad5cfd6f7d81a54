"""The layers' low-pass reconstructions M_i without an eigenbasis: a Chebyshev filter.

Layer i of the paper (section 3.3) is the reconstruction from the first m_i
manifold harmonics, ``M_i = sum_{k < m_i} h_k h_k^T M x``: an ideal low-pass
filter of the coordinates with its cutoff between lambda_{m_i - 1} and
lambda_{m_i}.  Written as a function of the operator ``A = M^{-1} K`` (similar
to the symmetric ``M^{-1/2} K M^{-1/2}``, so its eigenvalues are the lambda_k
and its eigenvectors the h_k), that is ``g(A) x`` with g the step
``1[lambda < lambda_c]``; any polynomial p(A) x is a short sequence of sparse
products, and no eigenvector is ever formed.  How it is done:

* lambda_max.  A few Lanczos steps on the symmetric form give the top Ritz
  value theta and the last off-diagonal beta; ``theta + beta`` bounds the
  spectrum from above in practice (Zhou & Li 2011), and Gershgorin's row sums
  bound it for certain, so the smaller of the two maps [0, lambda_max] onto
  [-1, 1].  (A Chebyshev polynomial outside [-1, 1] grows like
  ``cosh(d acosh t)``: an eigenvalue above the bound would be amplified, not
  filtered.)
* The filter.  The step's Chebyshev series on [-1, 1], damped by the Jackson
  kernel (Weisse, Wellein, Alvermann & Fehske, Rev. Mod. Phys. 2006; Hammond,
  Vandergheynst & Gribonval 2011 for filters on graphs) so its response stays
  within [0, 1] and rises monotonically through the cutoff with no Gibbs
  ringing.  Its transition is about pi / (d + 1) wide in
  ``theta = arccos(2 lambda / lambda_max - 1)``, which near lambda = 0 is
  ``sharpness * lambda_c`` wide in lambda for a degree
  ``d ~ pi sqrt(lambda_max / lambda_c) / sharpness``
  (:func:`filter_degree`).
* The cutoff.  The tolerance rule asks for the least cutoff whose
  reconstruction is within eps of every vertex (the max over vertices of
  ``|x_v - M_i x_v|``, section 3.3).  That error falls with the cutoff, so
  the cutoff is bracketed by multisection: every candidate of a round shares
  one Chebyshev recurrence (only the coefficients depend on the cutoff), a
  round narrows each bracket by the number of its candidates, and the
  rounds sharpen the filter as the bracket closes (:data:`ROUNDS`).
* The count.  The header records m_i: the number of eigenvalues below the
  cutoff is the number of negative pivots of ``K - lambda_c M`` (Sylvester's
  law of inertia, :func:`sgi.codec.eigen.count_below`), one sparse LDL^T.

The filter is not an ideal projection: the components in its transition band
are partly kept.  Each M_i meets its eps by construction (the search
measures the very reconstruction it returns); how close it is to the exact
layer (d_r between the two, and the counts) is measured on the shared meshes
by ``tests/test_lowpass.py`` and ``python -m bench.lowpass``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from sgi.codec import eigen
from sgi.codec.laplacian import MASS_KINDS, stiffness_matrix, vertex_areas
from sgi.codec.mesh import Mesh
from sgi.errors import SpectrumError

#: Lanczos steps for the top of the spectrum (the bound only needs a few %).
LANCZOS_STEPS = 40
#: Relative width of the final filter's transition band around its cutoff.
#: Measured against the exact basis (d_r between the filtered and the exact
#: M_i over eps; counts against the exact rule's): spot at eps 0.04 / 0.01 /
#: 0.0075, sharpness 0.05: 0.044 / 0.027 / 0.011, m 74 / 1189 / 1934 against
#: 72 / 1109 / 1920; 0.1: 0.053 / 0.049 / 0.018; 0.2: 0.079 / 0.031 / 0.031.
#: nefertiti-35k at 0.04 / 0.01, 0.05: 0.046 / 0.014, m 29 / 1408 against
#: 27 / 1372.  The degree, and the time, grow as 1 / sharpness.
DEFAULT_SHARPNESS = 0.05
#: The search's rounds: (candidates per bracket, sharpness relative to the
#: final one).  The first round spans the whole spectrum with a blunt, cheap
#: filter; each later one narrows the bracket about tenfold and sharpens.
ROUNDS = ((24, 8.0), (10, 2.5), (6, 1.0))
#: The transition band spans at least this many eigenvalues (by Weyl's law,
#: ``area lambda / (4 pi)`` below lambda): a cutoff low in the spectrum, where
#: a relative width would hold less than one eigenvalue, gains nothing from a
#: sharper and far costlier filter (nefertiti-35k at eps 0.04, m = 27: degree
#: 7274 at a width of 5 %, about 2500 at 4 eigenvalues).
MIN_TRANSITION_EIGENVALUES = 4.0
#: The least degree of any filter, and the most (a cap on the work a cutoff
#: very low in a very fine mesh's spectrum may ask for).
MIN_DEGREE, MAX_DEGREE = 16, 40000
#: Chebyshev vectors combined per matrix product when accumulating.
BLOCK = 32


@dataclass(frozen=True)
class LowPassReconstruction:
    """Filtered reconstructions of a signal, one per tolerance.

    Attributes
    ----------
    tolerances : the eps_i, strictly decreasing (unit-cube units).
    cutoffs : (l-1,) float64, the cutoff eigenvalue lambda_c of each layer.
    counts : m_i, the eigenvalues of ``K v = lambda M v`` below each cutoff.
    reconstructions : (l-1, n, 3) float64, the M_i.
    max_residuals : (l-1,) float64, ``max_v |x_v - M_i x_v|`` (each <= eps_i).
    degrees : the polynomial degree of each final filter.
    lambda_max : the bound on the spectrum the polynomials are mapped to.
    seconds : wall time of the search and the counts.
    """

    tolerances: list[float]
    cutoffs: np.ndarray
    counts: list[int]
    reconstructions: np.ndarray
    max_residuals: np.ndarray
    degrees: list[int]
    lambda_max: float
    seconds: float = 0.0


# --------------------------------------------------------------------------- #
# The spectrum's top


def _scaled_operator(K: sp.spmatrix, mass: np.ndarray) -> sp.csr_matrix:
    """``M^{-1/2} K M^{-1/2}``, symmetric, with the eigenvalues of ``M^{-1} K``."""
    scale = sp.diags(1.0 / np.sqrt(mass))
    return sp.csr_matrix(scale @ K @ scale)


def spectrum_bound(
    K: sp.spmatrix, mass: np.ndarray, *, steps: int = LANCZOS_STEPS, seed: int = 0
) -> float:
    """An upper bound on the largest eigenvalue of ``K v = lambda M v``.

    ``min(theta + |beta|, Gershgorin)`` where theta is the top Ritz value of
    ``steps`` Lanczos steps (full reorthogonalization, a random start) on the
    symmetric form and beta the last off-diagonal; Gershgorin's bound on
    ``M^{-1} K`` (rows ``sum_j |K_ij| / m_i``) holds for certain.
    """
    S = _scaled_operator(K, mass)
    n = S.shape[0]
    gershgorin = float((abs(sp.csr_matrix(K)).sum(axis=1).A1 / mass).max())
    steps = max(2, min(steps, n - 1))
    rng = np.random.default_rng(seed)
    Q = np.empty((steps + 1, n))
    q = rng.standard_normal(n)
    Q[0] = q / np.linalg.norm(q)
    alpha, beta = np.empty(steps), np.empty(steps)
    for j in range(steps):
        w = S @ Q[j]
        alpha[j] = Q[j] @ w
        w -= Q[: j + 1].T @ (Q[: j + 1] @ w)  # full reorthogonalization, twice
        w -= Q[: j + 1].T @ (Q[: j + 1] @ w)
        beta[j] = np.linalg.norm(w)
        if beta[j] <= 1e-12 * abs(alpha[j]):  # an invariant subspace: theta is exact
            steps = j + 1
            break
        Q[j + 1] = w / beta[j]
    T = np.diag(alpha[:steps]) + np.diag(beta[: steps - 1], 1) + np.diag(beta[: steps - 1], -1)
    theta = float(np.linalg.eigvalsh(T)[-1])
    return min(theta + abs(float(beta[steps - 1])), gershgorin)


# --------------------------------------------------------------------------- #
# The polynomial


def filter_degree(cutoff: float, lambda_max: float, sharpness: float) -> int:
    """The degree whose transition is about ``sharpness * cutoff`` wide at ``cutoff``.

    From ``theta ~ pi - 2 sqrt(lambda / lambda_max)`` near the bottom of the
    spectrum and the Jackson kernel's width ``pi / (d + 1)`` in theta.
    """
    ratio = max(lambda_max / max(cutoff, 1e-300), 1.0)
    d = math.ceil(math.pi * math.sqrt(ratio) / sharpness)
    return int(min(max(d, MIN_DEGREE), MAX_DEGREE))


def jackson_damping(degree: int) -> np.ndarray:
    """``(degree + 1,)``: the Jackson kernel's factors g_0 = 1 .. g_d."""
    N = degree + 1
    k = np.arange(N)
    a = math.pi / N
    return ((N - k) * np.cos(k * a) + np.sin(k * a) / math.tan(a)) / N


def low_pass_coefficients(cutoff: float, lambda_max: float, degree: int) -> np.ndarray:
    """``(degree + 1,)``: Jackson-damped Chebyshev coefficients of ``1[lambda < cutoff]``.

    On ``t = 2 lambda / lambda_max - 1``, with ``theta_c = arccos t_c``, the
    step's series is ``c_0 = 1 - theta_c / pi`` and ``c_k = -2 sin(k theta_c)
    / (k pi)``; the filter is ``sum_k g_k c_k T_k(t)``.
    """
    t = float(np.clip(2.0 * cutoff / lambda_max - 1.0, -1.0, 1.0))
    theta = math.acos(t)
    k = np.arange(1, degree + 1)
    c = np.empty(degree + 1)
    c[0] = 1.0 - theta / math.pi
    c[1:] = -2.0 * np.sin(k * theta) / (k * math.pi)
    return c * jackson_damping(degree)


def filter_response(coefficients: np.ndarray, lambdas: np.ndarray, lambda_max: float) -> np.ndarray:
    """The filter's value at each eigenvalue: ``sum_k c_k T_k(2 lambda / lambda_max - 1)``."""
    t = np.clip(2.0 * np.asarray(lambdas, float) / lambda_max - 1.0, -1.0, 1.0)
    return np.polynomial.chebyshev.chebval(t, coefficients)


def chebyshev_filter(
    K: sp.spmatrix,
    mass: np.ndarray,
    signal: np.ndarray,
    coefficients: Sequence[np.ndarray],
    lambda_max: float,
) -> np.ndarray:
    """Several polynomial filters of ``A = M^{-1} K`` applied to one signal.

    Parameters
    ----------
    K : (n, n) sparse stiffness; mass : (n,) lumped masses.
    signal : (n, c) float64.
    coefficients : J Chebyshev coefficient vectors (any lengths), on
        ``[0, lambda_max]``.
    lambda_max : an upper bound on the spectrum.

    Returns ``(J, n, c) float64``: ``sum_k coefficients[j][k] T_k(A~) signal``
    with ``A~ = 2 A / lambda_max - I``.  One three-term recurrence serves all
    J (they differ only in their coefficients): ``max degree`` sparse
    products, the vectors combined ``BLOCK`` at a time by one matrix product.
    """
    signal = np.asarray(signal, dtype=np.float64)
    n, c = signal.shape
    J = len(coefficients)
    degree = max(len(a) for a in coefficients) - 1
    C = np.zeros((J, degree + 1))
    for j, a in enumerate(coefficients):
        C[j, : len(a)] = a
    B = sp.csr_matrix(sp.diags(2.0 / (lambda_max * mass)) @ K - sp.identity(n, format="csr"))
    out = np.zeros((J, n * c))
    block = np.empty((BLOCK, n * c))
    previous, current = None, signal
    filled, start = 0, 0
    for k in range(degree + 1):
        if k == 0:
            vector = signal
        elif k == 1:
            vector = B @ signal
        else:
            vector = 2.0 * (B @ current) - previous
        if k >= 1:
            previous, current = current, vector
        block[filled] = vector.ravel()
        filled += 1
        if filled == BLOCK or k == degree:
            out += C[:, start : start + filled] @ block[:filled]
            start += filled
            filled = 0
    return out.reshape(J, n, c)


# --------------------------------------------------------------------------- #
# The tolerance rule on the cutoff


def _max_residuals(signal: np.ndarray, filtered: np.ndarray) -> np.ndarray:
    """``(J,)``: max over vertices of ``|x_v - y_v|`` for each of J filtered signals."""
    diff = filtered - signal[None]
    return np.sqrt(np.einsum("jic,jic->ji", diff, diff).max(axis=1))


def _candidates(low: float, high: float, count: int) -> np.ndarray:
    """``count`` cutoffs spaced geometrically strictly inside (low, high)."""
    return np.geomspace(low, high, count + 2)[1:-1]


def _count_below(K, M, cutoff: float) -> int:
    """Sylvester's count at ``cutoff``, nudged off an eigenvalue if SuperLU pivots."""
    for nudge in (0.0, 1e-9, -1e-9, 1e-7):
        try:
            return eigen.count_below(K, M, cutoff * (1.0 + nudge))
        except SpectrumError:
            continue
    raise SpectrumError(f"cannot count the eigenvalues below the cutoff {cutoff:g}")


def check_tolerances(tolerances: Sequence[float]) -> list[float]:
    """The tolerances as floats; :class:`SpectrumError` unless positive and decreasing."""
    eps = [float(e) for e in tolerances]
    if any(not (np.isfinite(e) and e > 0) for e in eps):
        raise SpectrumError(f"tolerances must be positive and finite, got {eps}")
    if any(b >= a for a, b in zip(eps, eps[1:], strict=False)):
        raise SpectrumError(f"tolerances must decrease from layer to layer, got {eps}")
    return eps


def low_pass_to_tolerances(
    K: sp.spmatrix,
    mass: np.ndarray,
    signal: np.ndarray,
    tolerances: Sequence[float],
    *,
    sharpness: float = DEFAULT_SHARPNESS,
    count: bool = True,
    progress=None,
) -> LowPassReconstruction:
    """The filtered M_i of ``signal`` at the tolerance rule, one per eps.

    Parameters
    ----------
    K : (n, n) sparse stiffness; mass : (n,) lumped masses (unit-cube units).
    signal : (n, 3) float64, the unit-cube vertices.
    tolerances : strictly decreasing positive eps_i.
    sharpness : the final filter's transition width relative to its cutoff.
    count : whether to count the eigenvalues below each cutoff (Sylvester);
        otherwise ``counts`` holds Weyl's estimate ``area lambda_c / (4 pi)``.
    progress : optional ``progress(done, total, detail)``.

    For each eps the least cutoff, to the final round's resolution, whose
    filtered reconstruction is within eps of every vertex.  Raises
    :class:`SpectrumError` if the tolerances are malformed.
    """
    start_time = time.perf_counter()
    eps = check_tolerances(tolerances)
    signal = np.asarray(signal, dtype=np.float64)
    K = sp.csr_matrix(K)
    lam_max = spectrum_bound(K, mass)
    area = float(mass.sum())
    # The bracket of every eps: from Weyl's lambda_2 (below it only the mean
    # and the first few harmonics pass) to lambda_max (the identity, error 0).
    low0 = 4.0 * math.pi * 2.0 / area

    def weyl(cutoff: float) -> float:
        return max(area * cutoff / (4.0 * math.pi), 1.0)

    brackets: list[tuple[float | None, float | None]] = [(low0, lam_max) for _ in eps]
    best: list[tuple[float, np.ndarray, float, int] | None] = [None] * len(eps)
    schedule = list(ROUNDS)
    r = 0
    while r < len(schedule):
        per_bracket, relative = schedule[r]
        width = sharpness * relative
        owners: dict[float, set[int]] = {}  # equal brackets (round 1) share candidates
        for i, (lo, hi) in enumerate(brackets):
            if lo is None:
                continue  # settled
            # The upper end too, so a bracket normally holds a cutoff that passes.
            for c in [*_candidates(lo, hi, per_bracket), hi]:
                owners.setdefault(float(c), set()).add(i)
        cutoffs = sorted(owners)
        degrees = [
            filter_degree(c, lam_max, max(width, MIN_TRANSITION_EIGENVALUES / weyl(c)))
            for c in cutoffs
        ]
        coefficients = [
            low_pass_coefficients(c, lam_max, d) for c, d in zip(cutoffs, degrees, strict=True)
        ]
        filtered = chebyshev_filter(K, mass, signal, coefficients, lam_max)
        errors = _max_residuals(signal, filtered)
        final_round = r == len(schedule) - 1
        unsettled = False
        for i, e in enumerate(eps):
            mine = [j for j, c in enumerate(cutoffs) if i in owners[c]]
            if not mine:
                continue
            passing = [j for j in mine if errors[j] <= e]
            if not passing:
                # The sharper filter crosses above the bracket: look higher.
                top = cutoffs[mine[-1]]
                brackets[i] = (top, min(4.0 * top, lam_max))
                unsettled = True
                continue
            first = passing[0]
            failing = [j for j in mine if j < first]
            lo = cutoffs[failing[-1]] if failing else brackets[i][0] / (1.0 + width) ** 4
            hi = cutoffs[first]
            best[i] = (hi, filtered[first].copy(), float(errors[first]), degrees[first])
            if final_round:
                if failing:
                    brackets[i] = (None, None)
                else:  # the crossing lies below the bracket: look lower
                    brackets[i] = (lo, hi)
                    unsettled = True
            else:
                # The next, sharper filter's crossing may sit a transition width away.
                brackets[i] = (lo / (1.0 + width), min(hi * (1.0 + width), lam_max))
        del filtered
        if progress is not None:
            progress(r + 1, len(schedule), f"round {r + 1}, {len(cutoffs)} cutoffs")
        if final_round and unsettled and len(schedule) < len(ROUNDS) + 4:
            schedule.append(schedule[-1])
        r += 1
    if any(b is None for b in best):
        raise SpectrumError(f"the filter search found no cutoff for every eps in {eps}")
    final = [b for b in best if b is not None]
    cut = np.array([b[0] for b in final])
    if count:
        M = sp.diags(mass).tocsc()
        counts = [_count_below(K, M, c) for c in cut]
    else:
        counts = [round(weyl(c)) for c in cut]
    return LowPassReconstruction(
        tolerances=eps,
        cutoffs=cut,
        counts=counts,
        reconstructions=np.stack([b[1] for b in final]),
        max_residuals=np.array([b[2] for b in final]),
        degrees=[b[3] for b in final],
        lambda_max=lam_max,
        seconds=time.perf_counter() - start_time,
    )


def low_pass_layers(
    mesh: Mesh,
    tolerances: Sequence[float],
    *,
    mass: str = "barycentric",
    sharpness: float = DEFAULT_SHARPNESS,
    progress=None,
) -> LowPassReconstruction:
    """:func:`low_pass_to_tolerances` of ``mesh``'s unit-cube vertices."""
    if mass not in MASS_KINDS:
        raise SpectrumError(f"mass must be one of {', '.join(MASS_KINDS)}, not {mass!r}")
    V = mesh.unit_vertices
    K = stiffness_matrix(V, mesh.faces)
    areas = vertex_areas(V, mesh.faces, mass)
    return low_pass_to_tolerances(K, areas, V, tolerances, sharpness=sharpness, progress=progress)
