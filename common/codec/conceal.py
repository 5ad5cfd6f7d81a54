"""Concealment of the pixels of lost tiles in a layer image (section 6).

A tile whose first tile-part was lost (the paper's lost GOM slice) decodes as zeros.  Two ways to
fill it:

* ``"harmonic"``: Laplace (membrane) inpainting.  The missing pixels solve the
  discrete Laplace equation, 5-point stencil, with the decoded pixels around
  them as Dirichlet data.  The image lives on the parameterization's cylinder
  (:mod:`sgi.codec.geometry_image`): columns are u, which is periodic (column
  ``w - 1`` neighbours column 0), rows are v from one cut (row 0) to the
  other (row ``h - 1``), where the stencil simply has no neighbour beyond
  (the graph Laplacian of the grid: a natural, zero-flux boundary).  Every
  channel is solved with one sparse LU factorization.  Inside the image it
  reproduces any discrete harmonic data exactly: functions affine in the row,
  ``cos(theta j) cosh(alpha i)`` with ``cosh alpha = 2 - cos theta`` across
  the seam.
* ``"zero"``: for layers above the first, which are displacements, simply drop
  the missing part: zero displacement there.

``"none"`` leaves the decoder's output (each channel's minimum after
dequantization), the "no concealment" baseline.  The defaults,
:data:`DEFAULT_METHODS`, come from ``python -m bench.conceal``.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from sgi.errors import ConcealmentError

#: The concealments :func:`conceal_layer` knows.
METHODS = ("harmonic", "zero", "none")
#: Per layer (the last entry repeats for higher layers): harmonic inpainting.
#: ``python -m bench.conceal`` on spot (64-pixel tiles, 1 bpp, 8 seeded trials):
#: 10 log10(1/d_H) with 1 / 2 lost slices of SGI layer 2 is 22.85 / 22.57 dB
#: harmonic against 22.64 / 22.28 dB dropping the displacement (20.44 / 19.97
#: unconcealed, 23.17 with nothing lost); layer 3 with 1 / 2 / 4 lost: 23.13 /
#: 23.05 / 22.91 against 23.12 / 23.04 / 22.89; GI layer 1 with 1 / 2 / 4 lost:
#: 24.17 / 23.24 / 21.78 harmonic, 12.08 / 10.37 / 9.10 unconcealed (25.25 whole).
#: Harmonic is also the best on every layer and count on armadillo and nefertiti
#: (e.g. nefertiti SGI layer 2, 1 / 2 lost: 26.76 / 26.69 against 26.54 / 26.40).
DEFAULT_METHODS = ("harmonic", "harmonic")


def grid_neighbours(height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Edges ``(a, b)`` of the image's pixel graph, periodic in columns, open in rows.

    Pixel ``(i, j)`` is node ``i * width + j``.  Returns two ``(E,) int64``
    arrays, each undirected edge once (for ``width == 2`` the wrap edge
    doubles the inner one, as the stencil's two neighbours coincide; for
    ``width == 1`` there is no horizontal edge).
    """
    idx = np.arange(height * width, dtype=np.int64).reshape(height, width)
    a, b = [], []
    if width > 1:
        a.append(idx.ravel())
        b.append(np.roll(idx, -1, axis=1).ravel())
    if height > 1:
        a.append(idx[:-1].ravel())
        b.append(idx[1:].ravel())
    if not a:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    return np.concatenate(a), np.concatenate(b)


def harmonic_fill(image: np.ndarray, missing: np.ndarray) -> np.ndarray:
    """Fill the ``missing`` pixels by harmonic interpolation of the others.

    Parameters
    ----------
    image : (h, w) or (h, w, c) float
        Values at missing pixels are ignored.
    missing : (h, w) bool

    Returns
    -------
    Same shape as ``image``, float64: known pixels unchanged, missing ones the
    solution of ``sum_{q ~ p} (x_p - x_q) = 0`` at every missing ``p``.

    Raises
    ------
    ConcealmentError
        If every pixel is missing (nothing to interpolate from).
    """
    values = np.asarray(image, dtype=np.float64)
    missing = np.asarray(missing, dtype=bool)
    h, w = missing.shape
    if values.shape[:2] != (h, w):
        raise ConcealmentError(f"image {values.shape} and mask {missing.shape} differ")
    out = values.copy()
    if not missing.any():
        return out
    if missing.all():
        raise ConcealmentError("every pixel is missing: nothing to conceal from")
    flat = out.reshape(h * w, -1)
    miss = missing.ravel()
    a, b = grid_neighbours(h, w)
    # Unknown numbering; the grid is connected, so every component of the
    # missing set touches a known pixel and the system is nonsingular.
    unknown = np.full(h * w, -1, dtype=np.int64)
    unknown[miss] = np.arange(int(miss.sum()))
    n = int(miss.sum())
    both = miss[a] & miss[b]
    ua, ub = unknown[a[both]], unknown[b[both]]
    degree = np.bincount(a, minlength=h * w) + np.bincount(b, minlength=h * w)
    rows = np.concatenate([ua, ub, np.arange(n)])
    cols = np.concatenate([ub, ua, np.arange(n)])
    data = np.concatenate([-np.ones(2 * ua.size), degree[miss].astype(np.float64)])
    system = sp.csc_matrix((data, (rows, cols)), shape=(n, n))
    # Each channel scaled by a power of two (exact in floats) to |x| <= 1: the
    # stencil sums of huge but finite values (a hostile manifest's layer
    # ranges) would overflow, while the fill, a weighted mean of the known
    # pixels, always lies within their range.
    scale = _power_of_two_scale(flat[~miss])
    known = np.ldexp(flat, -scale)
    # Right-hand side: the known neighbours' values, edge by edge.
    rhs = np.zeros((n, flat.shape[1]))
    edge_a = miss[a] & ~miss[b]
    np.add.at(rhs, unknown[a[edge_a]], known[b[edge_a]])
    edge_b = miss[b] & ~miss[a]
    np.add.at(rhs, unknown[b[edge_b]], known[a[edge_b]])
    solution = spla.splu(system).solve(rhs)
    # Rounding must not carry the fill past the known range (nor, near the
    # largest float, to infinity).
    solution = np.clip(solution, known[~miss].min(axis=0), known[~miss].max(axis=0))
    flat[miss] = np.ldexp(solution, scale)
    return out


def _power_of_two_scale(values: np.ndarray) -> np.ndarray:
    """Per column of ``values (k, c)``, the exponent ``e`` with ``max |x| <= 2**e`` (0 for zeros).

    Returns ``(c,) int32``; non-finite values are left out of the maximum.
    """
    magnitude = np.where(np.isfinite(values), np.abs(values), 0.0).max(axis=0, initial=0.0)
    _, exponent = np.frexp(magnitude)  # magnitude = m * 2**e, 0.5 <= m < 1
    return exponent.astype(np.int32)


def conceal_layer(image: np.ndarray, missing: np.ndarray, method: str) -> np.ndarray:
    """Conceal the missing pixels of a dequantized layer image ``(h, w, 3)``.

    ``method`` is ``"harmonic"`` (:func:`harmonic_fill`), ``"zero"`` (zero
    there: no displacement) or ``"none"`` (unchanged).
    """
    if method == "harmonic":
        return harmonic_fill(image, missing)
    out = np.array(image, dtype=np.float64)
    if method == "zero":
        out[np.asarray(missing, dtype=bool)] = 0.0
        return out
    if method == "none":
        return out
    raise ConcealmentError(f"unknown concealment {method!r}: one of {', '.join(METHODS)}")
