"""The first m eigenpairs of ``K x = lambda M x``, band by band.

Asking ARPACK for all m eigenpairs at once (``eigsh(K, k=m, M=M, sigma=s)``)
costs O(n m^2) in orthogonalization against a Krylov basis of 2m vectors and
holds n * 2m doubles besides the result.  Vallet & Levy (2008) instead slice
the spectrum into bands and compute each band by shift-invert around its own
shift, so each Krylov basis stays small.  We do the same, and check every
band's count with Sylvester's law of inertia:

* One sparse LU factorization of ``K - sigma M`` per band (SuperLU, symmetric
  mode, diagonal pivots, so ``P A P^T = L D L^T`` and diag(U) = D).
* ARPACK in shift-invert mode finds the ``k`` eigenvalues nearest sigma.  They
  should fill the interval (sigma - d, sigma + d), d the distance to the
  farthest one found; only a cluster exactly at distance d can be cut.
* Each band ends at a gap point g inside its interval, in the widest gap of
  its upper half.  The number of eigenvalues below g is the number of
  negative pivots of ``K - g M`` (Sylvester), so one more factorization
  proves that no eigenvalue below g was missed or counted twice.  Lanczos
  can miss copies of a multiple eigenvalue when it stops early; a band whose
  count is wrong is solved again at full precision with a wider band.
* The next band starts at g: its interval must reach below g, and it supplies
  the eigenvalues from g on.  Its shift is extrapolated from the eigenvalue
  density so far (on a surface lambda grows about linearly with the index:
  Weyl's law).

Eigenvectors are M-orthonormal: within a band ARPACK orthonormalizes in the M
inner product; across bands they belong to eigenvalues on both sides of a
gap, and symmetric-definite eigenvectors of distinct eigenvalues are
M-orthogonal.  Memory is the n x m result, one factorization and one band's
Krylov basis of n x 2k.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from sgi.errors import SpectrumError

#: Eigenpairs per band.  Measured on nefertiti (35k vertices), m = 500 with
#: tol 1e-10: 60 -> 9.9 s, 100 -> 9.8 s, 160 -> 12.0 s (bench/mht.py --band).
DEFAULT_BAND = 100

#: ARPACK's relative tolerance on the shift-inverted eigenvalues.  0 (machine
#: precision, scipy's default) took 4x longer on nefertiti (40 s against 9.8 s
#: at m = 500) for residuals |K x - lambda M x| of 1.6e-10 against 1.9e-10.
#: A band whose inertia count fails is redone at 0.
DEFAULT_TOL = 1e-10

#: Tries per band before giving up: the first at ``tol``, then at full
#: precision with a band half again as wide and a new start vector.
BAND_TRIES = 3


@dataclass
class BandStats:
    shift: float
    found: int
    kept: int
    low: float
    high: float
    tries: int = 1
    seconds: float = 0.0


def _factorize(K, M, sigma):
    A = (K - sigma * M).tocsc()
    return spla.splu(
        A, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True}
    )


def count_below(K, M, x: float) -> int:
    """The number of eigenvalues of ``K v = lambda M v`` below ``x`` (Sylvester).

    Raises :class:`SpectrumError` if SuperLU had to pivot off the diagonal, in
    which case diag(U) does not carry the inertia (then x sits on, or
    numerically at, an eigenvalue: callers pick x inside a gap).
    """
    lu = _factorize(K, M, x)
    if not np.array_equal(lu.perm_r, lu.perm_c):
        raise SpectrumError(f"inertia count at {x:g} needed off-diagonal pivots")
    return int(np.count_nonzero(lu.U.diagonal() < 0))


def _band(K, M, sigma, k, tol, rng):
    lu = _factorize(K, M, sigma)
    n = K.shape[0]
    op = spla.LinearOperator((n, n), matvec=lu.solve, dtype=np.float64)
    vals, vecs = spla.eigsh(
        K,
        k=k,
        M=M,
        sigma=sigma,
        which="LM",
        OPinv=op,
        tol=tol,
        v0=rng.standard_normal(n),
        ncv=min(n, 2 * k + 1),
    )
    order = np.argsort(vals)
    return vals[order], vecs[:, order]


def _gap_point(vals, low, high):
    """A point between consecutive ``vals`` in (low, high), and the gap's width.

    The highest gap at least a quarter of the mean spacing wide (so each band
    reaches as far as it safely can), else the widest one.
    """
    inside = vals[(vals > low) & (vals < high)]
    points = np.concatenate([[low], inside, [high]])
    gaps = np.diff(points)
    wide = np.flatnonzero(gaps >= 0.25 * (high - low) / max(len(vals), 1))
    j = int(wide[-1]) if len(wide) else int(np.argmax(gaps))
    return float(points[j] + gaps[j] / 2), float(gaps[j])


def _resume(K, M, initial, m, values, vectors) -> tuple[int, float]:
    """Copy the proved part of earlier eigenpairs; ``(count, start)`` to go on from.

    The first ``min(c, m)`` pairs are taken outright when they are all that is
    wanted.  Otherwise the pairs below a gap point g in their top quarter
    are kept when ``count_below(g)`` equals their number (Sylvester), so no
    eigenvalue below g is missing; else none are kept.
    """
    old_values, old_vectors = initial
    c = len(old_values)
    if c >= m:
        values[:] = old_values[:m]
        vectors[:] = old_vectors[:, :m]
        return m, float("inf")
    if c < 8:
        return 0, -np.inf
    top = old_values[c - max(c // 4, 4) :]
    end, _ = _gap_point(top, float(top[0]), float(top[-1]))
    keep = int(np.count_nonzero(old_values < end))
    try:
        if count_below(K, M, end) != keep:
            return 0, -np.inf
    except SpectrumError:
        return 0, -np.inf
    values[:keep] = old_values[:keep]
    vectors[:, :keep] = old_vectors[:, :keep]
    return keep, end


def banded_eigenpairs(
    K: sp.spmatrix,
    mass: np.ndarray,
    m: int,
    *,
    band: int = DEFAULT_BAND,
    tol: float = DEFAULT_TOL,
    progress=None,
    seed: int = 0,
    initial: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray, list[BandStats]]:
    """The m smallest eigenpairs of ``K x = lambda diag(mass) x``.

    Parameters
    ----------
    K : (n, n) sparse symmetric positive semidefinite (cotangent stiffness).
    mass : (n,) float64, positive lumped masses.
    m : number of eigenpairs, 1 <= m < n.
    band : eigenpairs requested per shift.
    tol : ARPACK's relative tolerance for a band's first try.
    progress : optional callable ``progress(done, total, detail)``.
    initial : ``(values (c,), vectors (n, c))``, the first c eigenpairs from
        an earlier solve (a cache).  They are kept up to a gap point among
        their top quarter whose inertia count agrees, and the bands go on
        from there; a count that disagrees discards them.

    Returns
    -------
    values : (m,) float64, ascending.
    vectors : (n, m) float64, ``vectors.T @ diag(mass) @ vectors = I``.
    bands : what each shift did.

    Raises :class:`SpectrumError` when a band's eigenvalue count cannot be
    made to agree with the inertia count.
    """
    n = K.shape[0]
    if not 1 <= m < n:
        raise SpectrumError(f"asked for {m} eigenpairs of a {n}-vertex mesh; need 1 <= m < {n}")
    M = sp.diags(mass).tocsc()
    K = sp.csc_matrix(K)
    rng = np.random.default_rng(seed)
    band = max(8, min(band, n - 1))

    def band_size(wanted: int) -> int:
        # Finish in one band when what is left is at most a quarter more than a band.
        return min(wanted if wanted <= 1.25 * band else band, n - 1)

    values = np.empty(m)
    vectors = np.empty((n, m))
    count = 0  # eigenpairs accepted, all of them below `start`
    start = -np.inf  # every eigenvalue below this is accepted (proved by inertia)
    stats: list[BandStats] = []
    # The first shift sits just below 0, so K - sigma M is definite and the
    # constant (lambda = 0) is nearest; -1e-3 is small for unit-cube meshes,
    # whose first non-zero eigenvalue is of order 10.
    sigma = -1e-3
    k = band_size(m + 8)
    if initial is not None:
        count, start = _resume(K, M, initial, m, values, vectors)
        if count >= m:
            return values, vectors, stats
        if count:
            k = band_size(int(1.3 * (m - count)) + 8)
            density = max(count - 1, 1) / max(values[count - 1] - values[0], 1e-300)
            sigma = start + 0.4 * k / density
    tries = 0
    band_start = time.perf_counter()
    while count < m:
        try_tol = tol if tries == 0 else 0.0
        vals, vecs = _band(K, M, sigma, k, try_tol, rng)
        d = float(np.max(np.abs(vals - sigma)))
        lo, hi = sigma - d, sigma + d
        if count and lo >= start:
            # The band does not reach down to where the last one ended: step back.
            sigma = 0.5 * (sigma + start)
            continue
        new = vals >= start
        # End this band at a gap in its upper half, or past the m-th value
        # when the band reaches that far.
        upper_from = max(sigma, start) if count else sigma
        if np.count_nonzero(new) > m - count:
            upper_from = max(upper_from, float(vals[new][m - count - 1]))
        end, gap = _gap_point(vals, upper_from, hi)
        if gap <= 1e-9 * max(1.0, abs(end)) or end <= start:
            # No usable gap: a cluster wider than the band. Widen it.
            if k >= n - 1:
                raise SpectrumError(f"eigensolver made no progress past {count} eigenpairs")
            k = min(2 * k, n - 1)
            continue
        take = np.flatnonzero(new & (vals < end))
        expected = count_below(K, M, end)
        if count + len(take) != expected:
            tries += 1
            if tries >= BAND_TRIES:
                raise SpectrumError(
                    f"band at shift {sigma:g}: found {count + len(take)} eigenvalues below "
                    f"{end:g}, inertia says {expected}, after {BAND_TRIES} tries"
                )
            k = min(int(1.5 * k) + 1, n - 1)
            continue
        take = take[: m - count]
        values[count : count + len(take)] = vals[take]
        vectors[:, count : count + len(take)] = vecs[:, take]
        count += len(take)
        start = end
        stats.append(
            BandStats(
                float(sigma),
                len(vals),
                len(take),
                float(vals[0]),
                float(vals[-1]),
                tries + 1,
                time.perf_counter() - band_start,
            )
        )
        if progress is not None:
            progress(count, m, f"{count}/{m} eigenpairs, band {len(stats)}")
        if count >= m:
            break
        tries = 0
        band_start = time.perf_counter()
        # The next band spans about k eigenvalues, its lowest part reaching
        # below `start`; the last band asks only for what is left, plus a margin.
        remaining = m - count
        k = band_size(int(1.3 * remaining) + 8)
        density = max(count - 1, 1) / max(values[count - 1] - values[0], 1e-300)
        sigma = start + 0.4 * k / density
    return values, vectors, stats
