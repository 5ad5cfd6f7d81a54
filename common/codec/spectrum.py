"""Manifold harmonics: the basis, the transform of x, y, z, and the tolerance rule.

Section 3.1 of the paper (Vallet & Levy 2008): the eigenfunctions H^k of the
cotangent Laplace-Beltrami operator are a Fourier-like basis on the surface.
With ``K H = lambda M H`` and ``H^T M H = I`` (see :mod:`common.laplacian`),
the transform of a signal ``X : (n, 3)`` is ``X~ = H^T M X`` and the
reconstruction from the first m functions is ``H[:, :m] X~[:m]``.  The paper's
``x~_k = sum_i x_i H_i^k`` is the same thing written for the symmetrically
normalized operator, whose eigenvectors are ``M^{1/2} H``.

Everything here works in unit-cube units (the mesh's own
:class:`~common.mesh.Normalization`), since the tolerances of section 3.3 are
given for a model normalized to the unit cube.
"""

from __future__ import annotations

import hashlib
import io
import math
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sgi import files
from sgi.codec import eigen
from sgi.codec.laplacian import MASS_KINDS, stiffness_matrix, vertex_areas
from sgi.codec.mesh import Mesh
from sgi.errors import SpectrumError
from sgi.progress import expect

#: Bump when the basis computed for the same inputs would change.
CACHE_FORMAT = 1
#: Up to this many vertices a dense solve of all n pairs is cheaper than
#: shift-invert bands (spot, 2930 vertices, m = 1200: 16 s dense, 79 s banded).
DENSE_LIMIT = 4000
#: ``m_max="auto"``: the solve asks for the predicted count times this, plus
#: :data:`AUTO_MARGIN`, and grows by :data:`AUTO_GROWTH` while a tolerance is
#: not met.  (Spot at eps 0.04 / 0.01 / 0.0075: the filter's cutoffs count
#: 73 / 1200 / 1952 eigenvalues below them against the exact 72 / 1109 / 1920.)
AUTO_FACTOR, AUTO_MARGIN, AUTO_GROWTH = 1.1, 16, 1.3


@dataclass(frozen=True)
class HarmonicBasis:
    """The first m manifold harmonics of a mesh in unit-cube units.

    Attributes
    ----------
    values : (m,) float64, ascending eigenvalues, ``values[0]`` ~ 0.
    vectors : (n, m) float64, ``vectors.T @ diag(mass) @ vectors = I``.
    mass : (n,) float64, lumped vertex areas.
    solve_seconds : wall time of the solve (0 when it came from the cache).
    cached : whether it came from the on-disk cache.
    """

    values: np.ndarray
    vectors: np.ndarray
    mass: np.ndarray
    solve_seconds: float = 0.0
    cached: bool = False

    @property
    def size(self) -> int:
        return len(self.values)

    def transform(self, signal: np.ndarray) -> np.ndarray:
        """MHT: ``(n, c)`` per-vertex signal -> ``(m, c)`` coefficients ``H^T M x``."""
        return self.vectors.T @ (self.mass[:, None] * np.asarray(signal, float))

    def reconstruct(self, coefficients: np.ndarray, m: int | None = None) -> np.ndarray:
        """``(n, c)`` signal from the first m coefficients (all when m is None)."""
        m = self.size if m is None else m
        if not 0 <= m <= self.size:
            raise SpectrumError(f"cannot reconstruct from {m} of {self.size} eigenfunctions")
        return self.vectors[:, :m] @ coefficients[:m]


def residual_norms(
    basis: HarmonicBasis, signal: np.ndarray, coefficients: np.ndarray | None = None
) -> np.ndarray:
    """Max and RMS residual norm after each number of eigenfunctions.

    Returns ``(m + 1, 2) float64``: row j holds ``max_i |x_i - x_i^(j)|`` and
    ``sqrt(mean_i |x_i - x_i^(j)|^2)``, where ``x^(j)`` is the reconstruction
    from the first j eigenfunctions.  Row 0 is the signal itself.  The residual
    is updated one rank-one term at a time, so the whole table costs one pass
    over the basis (O(n m)), not one reconstruction per j.
    """
    signal = np.asarray(signal, float)
    if coefficients is None:
        coefficients = basis.transform(signal)
    residual = signal.copy()
    out = np.empty((basis.size + 1, 2))
    sq = np.einsum("ij,ij->i", residual, residual)
    out[0] = np.sqrt(sq.max()), np.sqrt(sq.mean())
    # Blocks of b terms at once, with the (n, b, c) temporaries kept near 16 MB.
    block = int(np.clip(2**21 // max(len(signal) * signal.shape[1], 1), 1, 64))
    for start in range(0, basis.size, block):
        stop = min(start + block, basis.size)
        H = basis.vectors[:, start:stop]
        C = coefficients[start:stop]
        # Within the block, residual after term j = residual - cumsum of terms.
        terms = H[:, :, None] * C[None, :, :]  # (n, b, c)
        cumulative = residual[:, None, :] - np.cumsum(terms, axis=1)
        sq = np.einsum("ibc,ibc->ib", cumulative, cumulative)
        out[start + 1 : stop + 1, 0] = np.sqrt(sq.max(axis=0))
        out[start + 1 : stop + 1, 1] = np.sqrt(sq.mean(axis=0))
        residual = cumulative[:, -1, :]
    return out


def eigenfunctions_for_tolerances(max_residual: np.ndarray, tolerances) -> list[int | None]:
    """The tolerance rule of section 3.3 for a whole list of tolerances at once.

    ``max_residual : (m + 1,)`` is the first column of :func:`residual_norms`.
    For each eps the smallest j with ``max_residual[j] <= eps``, or None when
    the computed basis is too small to reach it.  (The residual need not fall
    monotonically, so this is the first crossing, not a bisection.)
    """
    result: list[int | None] = []
    for eps in tolerances:
        hits = np.flatnonzero(max_residual <= eps)
        result.append(int(hits[0]) if len(hits) else None)
    return result


# --------------------------------------------------------------------------- #
# Solving, with an on-disk cache


def default_cache_dir() -> Path:
    """Where eigenpairs are cached unless told otherwise: ``sgi.files.cache_dir("harmonics")``."""
    return files.cache_dir("harmonics")


def _cache_key(mesh: Mesh, mass: str) -> str:
    h = hashlib.sha256()
    h.update(f"harmonics v{CACHE_FORMAT} mass={mass}".encode())
    h.update(mesh.content_hash().encode())
    return h.hexdigest()[:32]


def _load_cached(path: Path, m: int, n: int, *, partial: bool = False):
    """``(values, vectors, mass)`` of the first m cached pairs, or None.

    With ``partial``, an entry with fewer than m pairs is returned whole (the
    banded solver goes on from it); without, it is a miss.
    """
    try:
        with np.load(path) as data:
            values, vectors, mass = data["values"], data["vectors"], data["mass"]
    except (OSError, ValueError, KeyError):
        return None  # a missing or damaged entry is just a miss
    if vectors.shape[0] != n or (len(values) < m and not partial):
        return None
    return values[:m].copy(), np.ascontiguousarray(vectors[:, :m]), mass


def _store(path: Path, values, vectors, mass) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    buffer = io.BytesIO()
    np.savez(buffer, values=values, vectors=vectors, mass=mass)
    files.write_atomic(path, buffer.getvalue())


#: Side of the solve :func:`dense_solve_seconds` times to calibrate its n^3 model.
DENSE_CALIBRATION_N = 500


def dense_solve_seconds(n: int, calibration_n: int = DENSE_CALIBRATION_N) -> float:
    """Estimated seconds of the dense ``n x n`` symmetric eigen-solve, from a timed small one.

    LAPACK's divide and conquer (``eigh(driver="evd")``) costs about c n^3;
    c is measured now, on this machine at its current load, by solving a
    seeded random ``calibration_n``-square matrix (after a tiny warm-up solve
    that starts BLAS's threads).  A rough figure for a progress bar, not a
    measurement: on a loaded machine the small solve's overheads weigh more.
    """
    import scipy.linalg

    k = max(2, min(n, calibration_n))
    rng = np.random.default_rng(0)
    warm = rng.standard_normal((16, 16))
    scipy.linalg.eigh(warm + warm.T, driver="evd")
    a = rng.standard_normal((k, k))
    a = a + a.T
    start = time.perf_counter()
    scipy.linalg.eigh(a, driver="evd", overwrite_a=True)
    return (time.perf_counter() - start) * (n / k) ** 3


def solve_harmonics(
    vertices: np.ndarray,
    faces: np.ndarray,
    m: int,
    *,
    mass: str = "barycentric",
    band: int = eigen.DEFAULT_BAND,
    progress=None,
    initial: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Solve for the first m harmonics of ``(vertices, faces)``, no cache.

    Returns ``values (m,)``, ``vectors (n, m)`` and ``mass (n,)``.  Meshes
    below :data:`DENSE_LIMIT` vertices are solved densely, the rest band by
    band (:func:`common.eigen.banded_eigenpairs`), going on from ``initial``
    pairs of an earlier solve when given.
    """
    if mass not in MASS_KINDS:
        raise SpectrumError(f"mass must be one of {', '.join(MASS_KINDS)}, not {mass!r}")
    n = len(vertices)
    if not 1 <= m <= n:
        raise SpectrumError(f"asked for {m} eigenfunctions of a {n}-vertex mesh; need 1..{n}")
    K = stiffness_matrix(vertices, faces)
    areas = vertex_areas(vertices, faces, mass)
    if n <= DENSE_LIMIT or m >= n - 1:
        import scipy.linalg

        if progress is not None:
            expect(progress, dense_solve_seconds(n), m, f"dense solve of all {n} eigenpairs")

        # The paper's symmetric form D^{-1/2} K D^{-1/2}; its eigenvectors y
        # give H = D^{-1/2} y, M-orthonormal.
        scale = 1.0 / np.sqrt(areas)
        S = (K.toarray() * scale[:, None]) * scale[None, :]
        values, y = scipy.linalg.eigh(S, driver="evd", overwrite_a=True)
        values, vectors = values[:m], y[:, :m] * scale[:, None]
        if progress is not None:
            progress(m, m, f"{m}/{m} eigenpairs (dense)")
    else:
        values, vectors, _ = eigen.banded_eigenpairs(
            K, areas, m, band=band, progress=progress, initial=initial
        )
    return values, vectors, areas


def manifold_harmonics(
    mesh: Mesh,
    m: int,
    *,
    mass: str = "barycentric",
    cache_dir: str | os.PathLike | None = None,
    use_cache: bool = True,
    progress=None,
) -> HarmonicBasis:
    """The first m harmonics of ``mesh`` in unit-cube units, cached on disk.

    The cache is keyed by the mesh's vertices and faces and the mass kind; an
    entry with at least m functions serves any smaller m, and a smaller one
    is where the banded solve starts from (its pairs are kept, not solved
    again; the entry is then replaced by the larger basis).
    """
    path = Path(cache_dir or default_cache_dir()) / f"{_cache_key(mesh, mass)}.npz"
    initial = None
    if use_cache:
        hit = _load_cached(path, m, mesh.n_vertices, partial=True)
        if hit is not None and len(hit[0]) >= m:
            if progress is not None:
                progress(m, m, f"{m} eigenpairs from cache")
            return HarmonicBasis(*hit, cached=True)
        if hit is not None and mesh.n_vertices > DENSE_LIMIT:
            initial = hit[:2]
            if progress is not None:
                progress(len(hit[0]), m, f"{len(hit[0])} eigenpairs from cache, solving on")
    start = time.perf_counter()
    values, vectors, areas = solve_harmonics(
        mesh.unit_vertices, mesh.faces, m, mass=mass, progress=progress, initial=initial
    )
    seconds = time.perf_counter() - start
    if use_cache:
        try:
            _store(path, values, vectors, areas)
        except OSError:
            pass  # a read-only cache costs a re-solve next time, nothing more
    return HarmonicBasis(values, vectors, areas, solve_seconds=seconds)


# --------------------------------------------------------------------------- #
# How many: m_max "auto"


def weyl_count(cutoff: float, area: float) -> float:
    """Weyl's law on a closed surface: about ``area * lambda / (4 pi)`` eigenvalues below lambda."""
    return area * cutoff / (4.0 * math.pi)


def memory_limit() -> int:
    """Bytes an eigenbasis may take: half the machine's physical memory."""
    try:
        return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE") // 2
    except (ValueError, OSError, AttributeError):
        return 8 << 30


def basis_bytes(n: int, m: int, band: int = eigen.DEFAULT_BAND) -> int:
    """Peak bytes of solving and caching m pairs of an n-vertex mesh (estimate).

    The n x m result, its copy in the cache file's buffer (half again: the
    measured 2.76 GB peak at n = 140k, m = 2000 is 1.23 n m doubles), and
    one band's Krylov basis of n x 2 band; dense meshes hold n x n thrice.
    """
    if n <= DENSE_LIMIT:
        return 3 * 8 * n * n
    return int(8 * n * (1.5 * m + 2 * band))


def _check_memory(n: int, m: int, limit: int, why: str) -> None:
    need = basis_bytes(n, m)
    if need > limit:
        raise SpectrumError(
            f"{why} needs about {m} eigenfunctions of {n} vertices, {need / 2**30:.1f} GiB, "
            f"over the {limit / 2**30:.1f} GiB limit; the filtered layers need no basis"
        )


def harmonics_for_tolerances(
    mesh: Mesh,
    tolerances: Sequence[float],
    *,
    m_max: int | None = None,
    mass: str = "barycentric",
    cache_dir: str | os.PathLike | None = None,
    use_cache: bool = True,
    max_bytes: int | None = None,
    progress=None,
) -> HarmonicBasis:
    """An exact basis large enough for every tolerance (``m_max`` None: "auto").

    Up to :data:`DENSE_LIMIT` vertices all n harmonics (one dense solve).
    Above it, before any eigen-solve, the polynomial filter
    (:mod:`sgi.codec.lowpass`, seconds) finds the cutoff of the smallest eps;
    the eigenvalues below it (Sylvester) and Weyl's law there predict m, and
    a prediction over ``max_bytes`` (default :func:`memory_limit`) is refused
    at once.  The basis then grows by :data:`AUTO_GROWTH` from the pairs
    already solved or cached until the tolerance rule meets every eps.  An
    integer ``m_max`` solves exactly that many (the rule may then fail).
    """
    from sgi.codec.lowpass import check_tolerances, low_pass_to_tolerances

    eps = check_tolerances(tolerances)
    n = mesh.n_vertices
    limit = memory_limit() if max_bytes is None else int(max_bytes)
    kwargs = dict(mass=mass, cache_dir=cache_dir, use_cache=use_cache, progress=progress)
    if m_max is not None:
        if not 1 <= m_max <= n:
            raise SpectrumError(f"m_max must be 1..{n}, not {m_max}")
        _check_memory(n, m_max, limit, f"m_max {m_max}")
        return manifold_harmonics(mesh, int(m_max), **kwargs)
    if n <= DENSE_LIMIT:
        _check_memory(n, n, limit, "a dense solve")
        return manifold_harmonics(mesh, n, **kwargs)
    if not eps:
        return manifold_harmonics(mesh, 1, **kwargs)
    V = mesh.unit_vertices
    K = stiffness_matrix(V, mesh.faces)
    areas = vertex_areas(V, mesh.faces, mass)
    found = low_pass_to_tolerances(K, areas, V, eps[-1:])
    cutoff = float(found.cutoffs[0])
    weyl = weyl_count(cutoff, float(areas.sum()))
    predicted = max(found.counts[0], math.ceil(weyl))
    m = min(math.ceil(AUTO_FACTOR * predicted) + AUTO_MARGIN, n - 1)
    if progress is not None:
        progress(
            0,
            m,
            f"eps {eps[-1]:g}: cutoff {cutoff:.4g}, {found.counts[0]} eigenvalues below it "
            f"(Weyl's law: {weyl:.0f}); solving for {m}",
        )
    _check_memory(n, m, limit, f"eps {eps[-1]:g}")
    while True:
        basis = manifold_harmonics(mesh, m, **kwargs)
        norms = residual_norms(basis, V)
        if all(c is not None for c in eigenfunctions_for_tolerances(norms[:, 0], eps)):
            return basis
        if m >= n - 1:
            raise SpectrumError(f"eps {eps[-1]:g} is not reached even with {m} eigenfunctions")
        m = min(math.ceil(AUTO_GROWTH * m), n - 1)
        _check_memory(n, m, limit, f"eps {eps[-1]:g} (not met with {basis.size})")


def spectrum_report(mesh: Mesh, basis: HarmonicBasis, tolerances) -> dict:
    """What ``sgi spectrum`` prints: eigenvalue range, m_i, errors, timing."""
    signal = mesh.unit_vertices
    coefficients = basis.transform(signal)
    norms = residual_norms(basis, signal, coefficients)
    chosen = eigenfunctions_for_tolerances(norms[:, 0], tolerances)
    levels = []
    for eps, mi in zip(tolerances, chosen, strict=True):
        entry = {"eps": float(eps), "m": mi}
        if mi is None:
            entry["reached"] = False
            entry["best_max_residual"] = float(norms[:, 0].min())
        else:
            entry.update(
                reached=True, max_residual=float(norms[mi, 0]), rms_residual=float(norms[mi, 1])
            )
        levels.append(entry)
    return {
        "vertices": mesh.n_vertices,
        "eigenfunctions": basis.size,
        "eigenvalues": {
            "min": float(basis.values[0]),
            "max": float(basis.values[-1]),
            "first": basis.values[: min(8, basis.size)].tolist(),
        },
        "tolerances": levels,
        "residual_at_m": {"max": float(norms[-1, 0]), "rms": float(norms[-1, 1])},
        "solve_seconds": basis.solve_seconds,
        "cached": basis.cached,
    }


def coefficient_magnitudes(coefficients: np.ndarray) -> np.ndarray:
    """``|X~_k|`` per frequency (the norm over x, y, z), ``(m,) float64``."""
    return np.linalg.norm(coefficients, axis=1)
