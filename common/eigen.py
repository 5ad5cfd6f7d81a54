"""The first m eigenpairs of ``K x = lambda M x``, band by band.

Asking ARPACK for all m eigenpairs at once (``eigsh(K, k=m, M=M, sigma=s)``)
costs O(n m^2) in orthogonalization against a Krylov basis of 2m vectors and
holds n * 2m doubles besides the result.  Vallet & Levy (2008) instead slice
the spectrum into bands and compute each band by shift-invert around its own
shift, so each Krylov basis stays small.  We do the same:

* One sparse LU factorization of ``K - sigma M`` per band (SuperLU with a
  minimum-degree ordering on the symmetric pattern).
* ARPACK in shift-invert mode finds the ``k`` eigenvalues nearest sigma.  They
  fill an interval (sigma - d, sigma + d) completely, where d is the distance
  to the farthest one found; only a cluster sitting exactly at distance d can
  be incomplete.
* Consecutive bands are placed so that their complete intervals overlap.  In
  the overlap both bands hold the same eigenvalues; we split at the widest gap
  there and keep the lower band's pairs below it and the upper band's above,
  so no eigenvalue is lost or counted twice, even inside multiplicities.
* The next shift is extrapolated from the eigenvalue density measured so far
  (on a surface lambda grows about linearly with the index: Weyl's law).

Eigenvectors are M-orthonormal: within a band ARPACK orthonormalizes in the M
inner product; across bands they belong to eigenvalues separated by the split
gap, and symmetric-definite eigenvectors of distinct eigenvalues are
M-orthogonal.  Memory is the n x m result, one factorization and one band's
Krylov basis of n x 2k.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .errors import SpectrumError

#: Eigenpairs per band.  Measured on nefertiti (35k vertices), m = 500 with
#: tol 1e-10: 60 -> 9.9 s, 100 -> 9.8 s, 160 -> 12.0 s (bench/mht.py --band).
DEFAULT_BAND = 100

#: ARPACK's relative tolerance on the shift-inverted eigenvalues.  0 (machine
#: precision, scipy's default) took 4x longer on nefertiti (40 s against 9.8 s
#: at m = 500) for residuals |K x - lambda M x| of 1.6e-10 against 1.9e-10.
DEFAULT_TOL = 1e-10


@dataclass
class BandStats:
    shift: float
    found: int
    kept: int
    low: float
    high: float


def _shift_invert_operator(K, M, sigma):
    """``x -> (K - sigma M)^{-1} x`` from one sparse LU factorization."""
    A = (K - sigma * M).tocsc()
    lu = spla.splu(
        A, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True}
    )
    n = K.shape[0]
    return spla.LinearOperator((n, n), matvec=lu.solve, dtype=np.float64)


def _band(K, M, sigma, k, tol, rng):
    op = _shift_invert_operator(K, M, sigma)
    v0 = rng.standard_normal(K.shape[0])
    vals, vecs = spla.eigsh(
        K,
        k=k,
        M=M,
        sigma=sigma,
        which="LM",
        OPinv=op,
        tol=tol,
        v0=v0,
        ncv=min(K.shape[0], 2 * k + 1),
    )
    order = np.argsort(vals)
    return vals[order], vecs[:, order]


def _complete_interval(vals, sigma):
    """The open interval the band is guaranteed to cover completely."""
    d = float(np.max(np.abs(vals - sigma)))
    gap_tol = 1e-9 * max(1.0, abs(sigma) + d)
    return sigma - d + gap_tol, sigma + d - gap_tol


def banded_eigenpairs(
    K: sp.spmatrix,
    mass: np.ndarray,
    m: int,
    *,
    band: int = DEFAULT_BAND,
    tol: float = DEFAULT_TOL,
    progress=None,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray, list[BandStats]]:
    """The m smallest eigenpairs of ``K x = lambda diag(mass) x``.

    Parameters
    ----------
    K : (n, n) sparse symmetric positive semidefinite (cotangent stiffness).
    mass : (n,) float64, positive lumped masses.
    m : number of eigenpairs, 1 <= m < n.
    band : eigenpairs requested per shift.
    tol : ARPACK's relative tolerance (0 = machine precision).
    progress : optional callable ``progress(done, total, detail)``.

    Returns
    -------
    values : (m,) float64, ascending.
    vectors : (n, m) float64, ``vectors.T @ diag(mass) @ vectors = I``.
    bands : what each shift did.
    """
    n = K.shape[0]
    if not 1 <= m < n:
        raise SpectrumError(f"asked for {m} eigenpairs of a {n}-vertex mesh; need 1 <= m < {n}")
    M = sp.diags(mass).tocsc()
    K = sp.csc_matrix(K)
    rng = np.random.default_rng(seed)
    band = max(8, min(band, n - 1))

    values = np.empty(m)
    vectors = np.empty((n, m))
    count = 0
    stats: list[BandStats] = []
    # The first shift sits just below 0, so K - sigma M is definite and the
    # constant (lambda = 0) is nearest; -1e-3 is small for unit-cube meshes,
    # whose first non-zero eigenvalue is of order 10.
    sigma = -1e-3
    covered_high = -np.inf  # top of the complete interval already accepted
    prev_vals = None

    def band_size(wanted: int) -> int:
        # Finish in one band when what is left is at most a quarter more than a band.
        return min(wanted if wanted <= 1.25 * band else band, n - 1)

    k = band_size(m + 8)
    while count < m:
        vals, vecs = _band(K, M, sigma, k, tol, rng)
        lo, hi = _complete_interval(vals, sigma)
        if count and lo >= covered_high:
            # No overlap with what we have: the shift went too far.  Step back.
            sigma = 0.5 * (sigma + values[count - 1])
            continue
        if count and hi <= covered_high:
            # No progress: a cluster wider than the band sits at its edge.
            if k >= n - 1:
                raise SpectrumError(f"eigensolver made no progress past {count} eigenpairs")
            k = min(2 * k, n - 1)
            continue
        if prev_vals is None:
            keep = vals < hi
        else:
            # Split inside the overlap (lo, covered_high) at its widest gap.
            inside = prev_vals[(prev_vals > lo) & (prev_vals < covered_high)]
            both = np.sort(np.concatenate([inside, [lo, covered_high]]))
            gaps = np.diff(both)
            split = both[np.argmax(gaps)] + gaps.max() / 2
            # Undo what the previous band contributed above the split.
            count -= np.count_nonzero(values[:count] >= split)
            keep = (vals >= split) & (vals < hi)
        take = min(int(keep.sum()), m - count)
        idx = np.flatnonzero(keep)[:take]
        values[count : count + take] = vals[idx]
        vectors[:, count : count + take] = vecs[:, idx]
        count += take
        stats.append(BandStats(float(sigma), len(vals), take, float(vals[0]), float(vals[-1])))
        if progress is not None:
            progress(count, m, f"{count}/{m} eigenpairs, band {len(stats)}")
        covered_high = hi
        prev_vals = vals
        if count >= m:
            break
        # The next band spans about k eigenvalues, its lowest tenth overlapping
        # this one's top; the last band asks only for what is left, plus the
        # overlap and a margin for the cluster at its far edge.
        remaining = m - count
        k = band_size(int(1.15 * remaining) + 8)
        density = max(count - 1, 1) / max(values[count - 1] - values[0], 1e-300)
        sigma = values[count - 1] + 0.4 * k / density
    return values, vectors, stats
