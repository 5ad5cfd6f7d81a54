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
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sgi import files
from sgi.codec import eigen
from sgi.codec.laplacian import MASS_KINDS, stiffness_matrix, vertex_areas
from sgi.codec.mesh import Mesh
from sgi.errors import SpectrumError

#: Bump when the basis computed for the same inputs would change.
CACHE_FORMAT = 1
#: Up to this many vertices a dense solve of all n pairs is cheaper than
#: shift-invert bands (spot, 2930 vertices, m = 1200: 16 s dense, 79 s banded).
DENSE_LIMIT = 4000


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


def _load_cached(path: Path, m: int, n: int):
    try:
        with np.load(path) as data:
            values, vectors, mass = data["values"], data["vectors"], data["mass"]
    except (OSError, ValueError, KeyError):
        return None  # a missing or damaged entry is just a miss
    if vectors.shape[0] != n or len(values) < m:
        return None
    return values[:m].copy(), np.ascontiguousarray(vectors[:, :m]), mass


def _store(path: Path, values, vectors, mass) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    buffer = io.BytesIO()
    np.savez(buffer, values=values, vectors=vectors, mass=mass)
    files.write_atomic(path, buffer.getvalue())


def solve_harmonics(
    vertices: np.ndarray,
    faces: np.ndarray,
    m: int,
    *,
    mass: str = "barycentric",
    band: int = eigen.DEFAULT_BAND,
    progress=None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Solve for the first m harmonics of ``(vertices, faces)``, no cache.

    Returns ``values (m,)``, ``vectors (n, m)`` and ``mass (n,)``.  Meshes
    below :data:`DENSE_LIMIT` vertices are solved densely, the rest band by
    band (:func:`common.eigen.banded_eigenpairs`).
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
            progress(0, m, f"dense solve of all {n} eigenpairs")

        # The paper's symmetric form D^{-1/2} K D^{-1/2}; its eigenvectors y
        # give H = D^{-1/2} y, M-orthonormal.
        scale = 1.0 / np.sqrt(areas)
        S = (K.toarray() * scale[:, None]) * scale[None, :]
        values, y = scipy.linalg.eigh(S, driver="evd", overwrite_a=True)
        values, vectors = values[:m], y[:, :m] * scale[:, None]
        if progress is not None:
            progress(m, m, f"{m}/{m} eigenpairs (dense)")
    else:
        values, vectors, _ = eigen.banded_eigenpairs(K, areas, m, band=band, progress=progress)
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
    entry with at least m functions serves any smaller m.
    """
    path = Path(cache_dir or default_cache_dir()) / f"{_cache_key(mesh, mass)}.npz"
    if use_cache:
        hit = _load_cached(path, m, mesh.n_vertices)
        if hit is not None:
            if progress is not None:
                progress(m, m, f"{m} eigenpairs from cache")
            return HarmonicBasis(*hit, cached=True)
    start = time.perf_counter()
    values, vectors, areas = solve_harmonics(
        mesh.unit_vertices, mesh.faces, m, mass=mass, progress=progress
    )
    seconds = time.perf_counter() - start
    if use_cache:
        try:
            _store(path, values, vectors, areas)
        except OSError:
            pass  # a read-only cache costs a re-solve next time, nothing more
    return HarmonicBasis(values, vectors, areas, solve_seconds=seconds)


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
