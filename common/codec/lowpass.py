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
* Large meshes (:func:`low_pass_layers`, above :data:`COARSE_ABOVE`
  vertices).  The search runs on a coarse space of smooth functions
  (:func:`coarse_space`), each eps on the smallest space whose projection
  of the coordinates leaves room for it (a larger eps: a smaller space, a
  lower lambda_max, so a lower degree and cheaper products), and each M_i,
  prolonged, is measured against eps on every vertex of the mesh.  Its
  count is then Weyl's estimate.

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
#: Above this many vertices :func:`low_pass_layers` filters on a coarse space
#: of about :data:`COARSE_VERTICES` smooth functions (:func:`coarse_space`)
#: and measures each M_i, prolonged to the mesh, against eps on every vertex.
#: The filter's degree grows as sqrt(lambda_max / lambda_c), and lambda_max as
#: the inverse square of the edge length, so its work on the mesh itself
#: grows as n^1.5: nefertiti subdivided once (140k vertices, lambda_max
#: 3.4e7) at eps 0.04 / 0.01 needed degrees 8533 / 3414.  The layers' cutoffs
#: lie far below what the coarse space resolves (m = 29 / 1384 of its 40k).
#: :data:`COARSE_VERTICES` is the smallest eps's first space (40k against 20k
#: there at eps 0.01, after pruning: d_r to the exact layer 0.065 against
#: 0.099 eps, filter 4.7 against 2.1 s CPU).
COARSE_ABOVE = 80_000
COARSE_VERTICES = 40_000
#: The coarse functions' support radius over the sampling grid's side, and the
#: most samples one vertex sees.  Measured on nefertiti subdivided once with
#: 40k samples: radius 2.0: the coordinates' projection within 4.5e-3 of
#: every vertex (RMS 1.1e-3), spectrum bound 2.1e5; 1.8: 4.1e-3 (1.1e-3),
#: 3.8e5; 60k samples at 1.8: 3.3e-3 (7.7e-4), 6.2e5.  That distance is the
#: floor below which no eps is met on the coarse space.
COARSE_RADIUS = 1.8
COARSE_NEIGHBOURS = 24
#: A coarse function whose ``K_c,ii / m_c,i`` exceeds this many times the
#: median is dropped (once; kept if a vertex would be left uncovered).
#: Nefertiti subdivided once, 40k functions: two above (13.1x, 4.4x), and
#: without them the spectrum bound fell from 3.77e5 to 2.04e5, the eps 0.01
#: filter's degree from 397 to 286, its d_r to the exact layer from 0.068 to
#: 0.065 eps (the floor the same, 3.69e-3).  At 2.5 the pruned space had new
#: outliers (bound 8.9e5).
COARSE_STIFFNESS = 4.0
#: The coarse space is used when the coordinates' projection on it lies
#: within this share of the smallest eps of every vertex; else one twice as
#: large is tried, up to :data:`COARSE_SHARE` of the vertices, and then the
#: mesh itself.
COARSE_FLOOR = 0.6
COARSE_SHARE = 0.5
#: Each larger eps takes the smallest space, the next smaller eps's halved
#: down to :data:`COARSE_MIN` functions, whose projection is within this
#: share of that eps of every vertex: its filter's degree falls as
#: sqrt(lambda_max) and each product with the space.  Nefertiti subdivided
#: once at eps 0.04, d_r to the exact layer (m = 27) over eps, by the space
#: (floor over eps): 40k 0.054 (0.09), 20k 0.069 (0.11), 10k 0.065 (0.16),
#: 5k 0.102 (0.21), 2.5k 0.108 (0.31), 1.25k 0.159 (0.45); the filter took
#: 14.6 s on 40k, 1.2 s on 10k.
COARSE_FLOOR_SHRINK = 0.2
COARSE_MIN = 1000
#: The coarse projection's relative residual (its distance to the vertices,
#: the floor, is what matters: ~1e-3 against a solve's 1e-8).
PROJECTION_RTOL = 1e-8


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
    lambda_max : the bound on the spectrum the polynomials are mapped to
        (the two-level form: the largest of ``lambda_maxes``).
    seconds : wall time of the search and the counts.
    coarse_vertices : per layer, the functions of the coarse space its filter
        ran on (the two-level form; cutoffs are its operator's, counts Weyl's
        estimate ``area lambda_c / (4 pi)``, never fewer than the layer
        above's), or None when the filter ran on the mesh itself.
    lambda_maxes : per layer, the bound of its coarse space (None: one level).
    """

    tolerances: list[float]
    cutoffs: np.ndarray
    counts: list[int]
    reconstructions: np.ndarray
    max_residuals: np.ndarray
    degrees: list[int]
    lambda_max: float
    seconds: float = 0.0
    coarse_vertices: list[int] | None = None
    lambda_maxes: list[float] | None = None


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
    The recurrence runs on each column apart (contiguous vectors): SciPy's
    product with several columns at once took 7.6 ms a product on a 40k
    coarse operator (60 nonzeros a row) against 4.4 ms for three single ones.
    """
    signal = np.asarray(signal, dtype=np.float64)
    n, c = signal.shape
    J = len(coefficients)
    degree = max(len(a) for a in coefficients) - 1
    C = np.zeros((J, degree + 1))
    for j, a in enumerate(coefficients):
        C[j, : len(a)] = a
    B = sp.csr_matrix(sp.diags(2.0 / (lambda_max * mass)) @ K - sp.identity(n, format="csr"))
    out = np.zeros((J, c, n))
    block = np.empty((BLOCK, n))
    for col in range(c):
        x = np.ascontiguousarray(signal[:, col])
        previous, current = None, x
        filled, start = 0, 0
        for k in range(degree + 1):
            if k == 0:
                vector = x
            elif k == 1:
                vector = B @ x
            else:
                vector = B @ current
                vector *= 2.0
                vector -= previous
            if k >= 1:
                previous, current = current, vector
            block[filled] = vector
            filled += 1
            if filled == BLOCK or k == degree:
                out[:, col] += C[:, start : start + filled] @ block[:filled]
                start += filled
                filled = 0
    return out.transpose(0, 2, 1).copy()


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
    prolongation: sp.spmatrix | None = None,
    target: np.ndarray | None = None,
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
    prolongation, target : the two-level form (:func:`low_pass_layers` above
        :data:`COARSE_ABOVE` vertices): K, mass and signal are a coarse
        mesh's, ``prolongation`` (N, n) interpolates its vertex values at
        the N vertices of the fine mesh ``target`` (N, 3), and every residual
        and every returned M_i is ``target - prolongation @ filtered``, on
        the fine vertices.

    For each eps the least cutoff, to the final round's resolution, whose
    filtered reconstruction is within eps of every (fine) vertex.  Raises
    :class:`SpectrumError` if the tolerances are malformed.
    """
    start_time = time.perf_counter()
    eps = check_tolerances(tolerances)
    signal = np.asarray(signal, dtype=np.float64)
    if prolongation is None:
        target, lift = signal, None
    else:
        P = sp.csr_matrix(prolongation)
        target = np.asarray(target, dtype=np.float64)
        if P.shape != (len(target), len(signal)):
            raise SpectrumError(
                f"prolongation {P.shape} does not map {len(signal)} to {len(target)} vertices"
            )

        def lift(filtered: np.ndarray) -> np.ndarray:
            return np.stack([P @ y for y in filtered])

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
        if lift is not None:
            filtered = lift(filtered)
        errors = _max_residuals(target, filtered)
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


# --------------------------------------------------------------------------- #
# Two levels: the search on a coarse space, the residuals on the mesh


def _first_in_each_cell(V: np.ndarray, h: float) -> np.ndarray:
    """The index of the first vertex in each occupied cell of the grid of side h (any order)."""
    cell = np.floor(V / h).astype(np.int64)
    cell -= cell.min(axis=0)
    extent = cell.max(axis=0) + 1
    key = (cell[:, 0] * extent[1] + cell[:, 1]) * extent[2] + cell[:, 2]
    return np.unique(key, return_index=True)[1]


def coarse_space(
    vertices: np.ndarray, K: sp.spmatrix, mass: np.ndarray, target: int
) -> tuple[sp.csr_matrix, sp.csr_matrix, np.ndarray]:
    """A smooth coarse space of about ``target`` functions and the Laplacian on it.

    The construction of Nasikun & Hildebrandt's hierarchical subspace method:
    sample points, one fine vertex per cell of a cubic grid whose side h is
    set (a few passes) so that about ``target`` cells are occupied; to each a
    compactly supported radial function, Wendland's ``(1 - d/r)^4 (4 d/r + 1)``
    of radius ``r = COARSE_RADIUS * h`` (every vertex lies within ``sqrt(3) h``
    of its own cell's sample, so each row has a weight), normalized over the
    samples to a partition of unity at every vertex: the prolongation P.  The
    operator is Galerkin's, ``K_c = P^T K P``, with the lumped mass
    ``m_c = P^T m``.  Unlike a decimated mesh (quadric collapses leave
    slivers: nefertiti subdivided once and decimated to 40k vertices had a
    spectrum bound of 1.8e14 against 6.4e7 on the mesh), the functions are
    as smooth as r allows, so the bound is about ``1 / r^2`` (2.0e5 there,
    once the functions over :data:`COARSE_STIFFNESS` are dropped: 3.8e5
    with them).

    Parameters: vertices (N, 3) unit cube; K (N, N) stiffness; mass (N,).
    Returns ``(P (N, n) csr, K_c (n, n) csr, m_c (n,))``.
    """
    V = np.asarray(vertices, dtype=np.float64)
    area = float(mass.sum())
    h = math.sqrt(area / target)
    for _ in range(4):
        h *= math.sqrt(len(_first_in_each_cell(V, h)) / target)
    samples = V[np.sort(_first_in_each_cell(V, h))]
    r = COARSE_RADIUS * h
    K = sp.csr_matrix(K)
    P = _partition_of_unity(V, samples, r)
    Kc = sp.csr_matrix(P.T @ K @ P)
    mc = np.asarray(P.T @ mass, dtype=np.float64)
    # A function far stiffer than the rest (over a sliver of the mesh, say)
    # sets lambda_max alone: without it the rest cover its vertices.
    stiffness = Kc.diagonal() / mc
    stiff = stiffness > COARSE_STIFFNESS * np.median(stiffness)
    if stiff.any():
        pruned = _partition_of_unity(V, samples[~stiff], r)
        if pruned is not None:
            P = pruned
            Kc = sp.csr_matrix(P.T @ K @ P)
            mc = np.asarray(P.T @ mass, dtype=np.float64)
    return P, Kc, mc


def _partition_of_unity(V: np.ndarray, samples: np.ndarray, r: float) -> sp.csr_matrix | None:
    """``(N, n)``: Wendland's functions of radius r at the samples, normalized at every
    vertex (None if some vertex has no sample within r)."""
    from scipy.spatial import cKDTree

    distance, nearest = cKDTree(samples).query(V, k=COARSE_NEIGHBOURS, distance_upper_bound=r)
    inside = np.isfinite(distance)
    q = np.where(inside, distance / r, 1.0)
    weight = np.where(inside, (1.0 - q) ** 4 * (4.0 * q + 1.0), 0.0)
    total = weight.sum(axis=1, keepdims=True)
    if not np.all(total > 0):
        return None
    weight /= total
    rows = np.broadcast_to(np.arange(len(V))[:, None], inside.shape)
    return sp.csr_matrix(
        (weight[inside], (rows[inside], nearest[inside])), shape=(len(V), len(samples))
    )


def coarse_projection(
    P: sp.csr_matrix, mass: np.ndarray, signal: np.ndarray, coarse_mass: np.ndarray
) -> np.ndarray:
    """``(n, c)``: the L2 (mass) projection of a fine signal ``(N, c)`` on the coarse space.

    ``(P^T M P) y = P^T M x`` by conjugate gradients (Jacobi-preconditioned,
    to a relative residual of :data:`PROJECTION_RTOL`) from the lumped answer
    ``P^T M x / m_c``.  Measured on the bumpy sphere (10,242 vertices) on
    2,500 functions: within 0.0115 of every vertex (RMS 0.0027) against
    0.0150 (0.0049) for the lumped one.  (Unpreconditioned, a 40k space of
    nefertiti subdivided once took its 1,000 iterations a column without
    reaching 1e-10; with Jacobi's 381 reach 1e-8.)
    """
    import scipy.sparse.linalg as spla

    G = sp.csr_matrix(P.T @ sp.diags(mass) @ P)
    rhs = P.T @ (mass[:, None] * signal)
    start = rhs / coarse_mass[:, None]
    jacobi = sp.diags(1.0 / G.diagonal())
    return np.stack(
        [
            spla.cg(G, rhs[:, k], x0=start[:, k], rtol=PROJECTION_RTOL, maxiter=2000, M=jacobi)[0]
            for k in range(rhs.shape[1])
        ],
        axis=1,
    )


def low_pass_layers(
    mesh: Mesh,
    tolerances: Sequence[float],
    *,
    mass: str = "barycentric",
    sharpness: float = DEFAULT_SHARPNESS,
    coarse: int | None = None,
    progress=None,
) -> LowPassReconstruction:
    """:func:`low_pass_to_tolerances` of ``mesh``'s unit-cube vertices.

    ``coarse``: functions of the coarse space the filter runs on (the
    two-level form; see :data:`COARSE_ABOVE`); None: :data:`COARSE_VERTICES`
    above :data:`COARSE_ABOVE` vertices, else the mesh itself; 0: always the
    mesh itself.  Either way each M_i is measured against eps on every vertex
    of ``mesh``.  A coarse space too coarse for the smallest eps (see
    :data:`COARSE_FLOOR`) is refined, and at :data:`COARSE_SHARE` given up.
    """
    if mass not in MASS_KINDS:
        raise SpectrumError(f"mass must be one of {', '.join(MASS_KINDS)}, not {mass!r}")
    V = mesh.unit_vertices
    if coarse is None:
        coarse = COARSE_VERTICES if mesh.n_vertices > COARSE_ABOVE else 0
    K = stiffness_matrix(V, mesh.faces)
    areas = vertex_areas(V, mesh.faces, mass)
    eps = check_tolerances(tolerances)
    start = time.perf_counter()
    built: dict[int, tuple] = {}

    def space(size: int) -> tuple:
        """``(P, K_c, m_c, X_c, floor)`` of a coarse space of about ``size`` functions."""
        if size not in built:
            P, Kc, mc = coarse_space(V, K, areas, size)
            Xc = coarse_projection(P, areas, V, mc)
            # How far the projection is from the vertices: no M_i on the space is nearer.
            floor = float(np.linalg.norm(V - P @ Xc, axis=1).max())
            built[size] = (P, Kc, mc, Xc, floor)
        return built[size]

    while coarse and coarse <= COARSE_SHARE * mesh.n_vertices:
        if space(coarse)[4] <= COARSE_FLOOR * eps[-1]:
            break
        if progress is not None:
            _, _, mc, _, floor = space(coarse)
            progress(0, len(ROUNDS), f"a coarse space of {len(mc)} is {floor:.3g} away: finer")
        coarse *= 2
    else:
        coarse = 0
    if not coarse:
        return low_pass_to_tolerances(
            K, areas, V, tolerances, sharpness=sharpness, progress=progress
        )
    # A larger eps takes a smaller space: its floor may be higher, and the
    # filter's degree (sqrt(lambda_max / lambda_c)) and every product fall.
    sizes = [coarse] * len(eps)
    for i in range(len(eps) - 2, -1, -1):
        size, floor = sizes[i + 1], space(sizes[i + 1])[4]
        halvings = 0  # predicted: the floor grows about sqrt(2) a halving
        while (
            size >> (halvings + 1) >= COARSE_MIN
            and floor * 2.0 ** ((halvings + 1) / 2) <= COARSE_FLOOR_SHRINK * eps[i]
        ):
            halvings += 1
        while halvings and space(size >> halvings)[4] > COARSE_FLOOR_SHRINK * eps[i]:
            halvings -= 1
        sizes[i] = size >> halvings
    for size in [s for s in built if s not in sizes]:
        del built[size]  # tried and not taken
    parts = []
    for size in sorted(set(sizes), reverse=True):
        P, Kc, mc, Xc, _ = built.pop(size)
        mine = [e for e, s in zip(eps, sizes, strict=True) if s == size]
        if progress is not None:
            progress(0, len(ROUNDS), f"eps {mine}: coarse space of {len(mc)} functions")
        found = low_pass_to_tolerances(
            Kc,
            mc,
            Xc,
            mine,
            sharpness=sharpness,
            # Sylvester's count on the coarse operator counts spurious modes too
            # (nearly equal neighbouring functions, a lumped mass: 11,493 below
            # the eps 0.01 cutoff of nefertiti subdivided once, where Weyl's law
            # says 1,336 and the mesh's own filter counted 1,384).
            count=False,
            progress=progress,
            prolongation=P,
            target=V,
        )
        parts.append((found, len(mc)))
    layers = [(p, k, n) for p, n in parts for k in range(len(p.tolerances))]
    layers.sort(key=lambda layer: -layer[0].tolerances[layer[1]])
    # Weyl's counts of cutoffs on different spaces: never fewer than the layer above's.
    counts = np.maximum.accumulate([p.counts[k] for p, k, _ in layers]).tolist()
    return LowPassReconstruction(
        tolerances=eps,
        cutoffs=np.array([p.cutoffs[k] for p, k, _ in layers]),
        counts=[int(c) for c in counts],
        reconstructions=np.stack([p.reconstructions[k] for p, k, _ in layers]),
        max_residuals=np.array([p.max_residuals[k] for p, k, _ in layers]),
        degrees=[p.degrees[k] for p, k, _ in layers],
        lambda_max=max(p.lambda_max for p, _ in parts),
        seconds=time.perf_counter() - start,
        coarse_vertices=[n for _, _, n in layers],
        lambda_maxes=[p.lambda_max for p, _, _ in layers],
    )
