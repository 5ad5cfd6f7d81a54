"""The original connectivity and image coordinates as a mesh coder codes them (Draco).

An ``.sgi`` file of the original-connectivity mode needs, besides the
layers, the input's faces, every cylinder vertex's image coordinates
``(u, v)`` and which vertices lie in the cut disks.  Written raw (format
version 1: int32 faces and 32-bit fixed-point uv under zlib) that is most of
a small model's file (spot: 48 kB against a few kB of layers).  Here the
three travel as one Draco mesh (edgebreaker connectivity, parallelogram-
predicted attributes): its positions are ``(u, v, flag)`` with ``flag`` 1 on
the cut-disk vertices and 0 elsewhere, quantized to ``bits`` per coordinate.

Draco reorders vertices along its traversal.  The traversal depends on the
connectivity alone (measured: the same faces with the input's positions,
random positions or image coordinates decode to identical face arrays at
every compression level), so :func:`draco_order` recomputes it from the
input mesh: a decode is in *Draco order*, and whoever holds the input (an
evaluation) maps the input into that order with :func:`draco_order` instead
of the file carrying a permutation (about 12 bits a vertex in Draco's own
coding of an index attribute on spot).

The cut-disk vertices have no image coordinates; they get the average of
their neighbours' (a few Jacobi sweeps from their kept neighbours), which
Draco's predictor codes in a few bits.  Points that are equal in float32
(what Draco reads) are moved apart by a few ulps, so that Draco's merging of
equal points never joins two of them.

The coordinates are quantized on a fixed grid, ``k / (2**bits - 1)`` (the
Draco section's origin 0 and range 1), and the encoder chooses each kept
vertex's grid point by analysis-by-synthesis, :func:`fit_uv`: the point
near the map's ``(u, v)`` at which the decoder's bilinear sample of the
image lies nearest the input vertex, rather than the nearest grid point to
``(u, v)``.  The decoder is unchanged (it reads coordinates and samples);
the decode is more accurate than with the map's exact coordinates, so fewer
bits keep the lossless d_r.  Measured on the six shared meshes (GI 256,
``python -m bench.size --modes side``; the reference is the lossless d_r
with the map's 32-bit coordinates): rounding needs 12-14 bits to stay
within 1 % of it, the fitted grid points 10-12 bits, 23-34 % fewer bytes,
at a d_r from 19 % below it (koala) to 0.15 % above (nefertiti).  Other
codings measured on spot at 11 bits:
compression levels 7/8/9 against 10 (this one) +9/+9/+3 %; the flag as a
generic attribute +2 %, no flag at all +0.7 % (it costs nothing); the
coordinates as Draco texture coordinates beside 4- or 6-bit positions
(Draco refuses constant positions) +42/+37 %; Draco already wraps the
predictions across the u seam (a period of exactly 2**bits steps: +0.1 %).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from sgi.codec.geometry_image import bilinear_cell
from sgi.errors import CodecError, ContainerError

#: Draco's slowest, smallest setting (valence edgebreaker).
COMPRESSION_LEVEL = 10
#: Bits per quantized coordinate :func:`draco_order` uses: far below any
#: vertex spacing of a unit-cube mesh (a step of 1e-6; Draco slows down
#: exponentially above ~22 bits), so matching decoded points to the
#: input is exact.
ORDER_BITS = 20
#: Jacobi sweeps that give the cut-disk vertices their stand-in coordinates.
_FILL_SWEEPS = 64
#: How far :func:`fit_uv` may move a vertex from the map's coordinates, in
#: pixels of the image (so it never jumps to another part of the surface
#: that passes near the vertex).
FIT_RADIUS_PIXELS = 2.0
#: Gauss-Newton steps of the continuous closest-point fit.
FIT_ITERATIONS = 8
#: ... and at most this fraction of its shortest edge in the map.
FIT_EDGE_FRACTION = 0.25
#: Grid steps searched each way around the rounded continuous fit.
FIT_WINDOW = 2
#: A face whose fitted area in the map falls below this share of the map's
#: (or flips) sends its vertices back to the grid point nearest the map's.
FIT_MIN_AREA = 0.5


def _draco():
    import DracoPy

    return DracoPy


def _encode(points: np.ndarray, faces: np.ndarray, bits: int, unit_grid: bool = False) -> bytes:
    """Draco bytes; ``unit_grid``: quantize on ``k / (2**bits - 1)`` (origin 0, range 1)."""
    grid = {}
    if unit_grid:
        grid = {"quantization_origin": np.zeros(3), "quantization_range": 1.0}
    try:
        return _draco().encode(
            np.ascontiguousarray(points, dtype=np.float64),
            np.ascontiguousarray(faces, dtype=np.uint32),
            quantization_bits=int(bits),
            compression_level=COMPRESSION_LEVEL,
            **grid,
        )
    except Exception as exc:  # DracoPy raises its own exception types
        raise CodecError(f"Draco cannot encode the connectivity: {exc}") from None


def _decode(data: bytes) -> tuple[np.ndarray, np.ndarray]:
    try:
        mesh = _draco().decode(bytes(data))
    except Exception as exc:
        raise ContainerError(f"the Draco connectivity section does not decode: {exc}") from None
    points = np.asarray(mesh.points, dtype=np.float64).reshape(-1, 3)
    faces = np.asarray(mesh.faces, dtype=np.int64).reshape(-1, 3)
    return points, faces


def draco_order(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Draco's vertex order of a mesh and its faces in that order.

    Parameters
    ----------
    vertices : (n, 3) float64, distinct (a validated mesh)
    faces : (f, 3) int64

    Returns
    -------
    order : (n,) int64
        ``order[i]`` is the input index of Draco's vertex ``i``.
    draco_faces : (f, 3) int64
        The faces as Draco decodes them (``order[draco_faces]`` are the
        input's faces, reordered).

    Raises :class:`CodecError` when Draco drops or merges anything.
    """
    from scipy.spatial import cKDTree

    vertices = np.asarray(vertices, dtype=np.float64)
    points, draco_faces = _decode(_encode(vertices, faces, ORDER_BITS))
    _, order = cKDTree(vertices).query(points)
    order = np.asarray(order, dtype=np.int64)
    if len(points) != len(vertices) or len(draco_faces) != len(faces):
        raise CodecError(
            f"Draco kept {len(points)} of {len(vertices)} vertices, {len(draco_faces)} of "
            f"{len(faces)} faces"
        )
    if np.unique(order).size != len(vertices):
        raise CodecError("Draco's vertices do not match the input's one to one")
    return order, draco_faces


def _adjacency(n: int, faces: np.ndarray) -> sp.csr_matrix:
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    a = sp.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n)).tocsr()
    return ((a + a.T) > 0).astype(np.float64)


def side_points(n: int, faces: np.ndarray, kept: np.ndarray, vertex_uv: np.ndarray) -> np.ndarray:
    """``(n, 3) float64`` points Draco codes: ``(u, v, 0)`` kept, ``(stand-in, 1)`` cut-disk.

    ``kept : (k,) int64`` the cylinder's vertices, ``vertex_uv : (k, 2)`` theirs.
    """
    points = np.zeros((n, 3))
    points[:, 2] = 1.0
    points[kept, :2] = vertex_uv
    points[kept, 2] = 0.0
    removed = np.ones(n, dtype=bool)
    removed[kept] = False
    if removed.any():
        adjacency = _adjacency(n, faces)
        degree = np.maximum(np.asarray(adjacency.sum(axis=1)).ravel(), 1.0)
        uv = points[:, :2].copy()
        uv[removed] = np.mean(vertex_uv, axis=0)
        for _ in range(_FILL_SWEEPS):
            uv[removed] = (adjacency @ uv)[removed] / degree[removed, None]
        points[removed, :2] = uv[removed]
    return _distinct_float32(np.clip(points, 0.0, 1.0))


def _distinct_float32(points: np.ndarray) -> np.ndarray:
    """``points`` with rows equal in float32 moved apart by ulps of their first coordinate.

    Draco reads float32 and merges equal points; an ulp is far below any
    quantization step used here (a grid point stays in its bin).
    """
    p = np.asarray(points, dtype=np.float32).copy()
    for _ in range(64):
        _, first = np.unique(p, axis=0, return_index=True)
        duplicate = np.ones(len(p), dtype=bool)
        duplicate[first] = False
        if not duplicate.any():
            return p.astype(np.float64)
        # Toward the middle, so that the unit grid's range [0, 1] still holds them.
        toward = np.where(p[duplicate, 0] < 0.5, np.float32(1), np.float32(0))
        p[duplicate, 0] = np.nextafter(p[duplicate, 0], toward)
    raise CodecError("cannot make the Draco points distinct")


def _sample_with_gradient(image: np.ndarray, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear samples ``(k, c)`` of ``image`` at ``uv`` and their ``(k, c, 2)`` d/d(u, v).

    The same interpolation as :func:`sgi.codec.geometry_image.sample_bilinear`
    (periodic in u, v clipped to [0, 1]; the cell from ``bilinear_cell``).
    """
    h, w = image.shape[:2]
    img = image.reshape(h, w, -1)
    i0, j0, j1, fx, fy = bilinear_cell(h, w, uv)
    a, b, c, d = img[i0, j0], img[i0, j1], img[i0 + 1, j0], img[i0 + 1, j1]
    value = a * (1 - fx) * (1 - fy) + b * fx * (1 - fy) + c * (1 - fx) * fy + d * fx * fy
    du = ((b - a) * (1 - fy) + (d - c) * fy) * w
    dv = ((c - a) * (1 - fx) + (d - b) * fx) * (h - 1)
    return value, np.stack([du, dv], axis=-1)


def _wrapped(d: np.ndarray) -> np.ndarray:
    """u differences around the cylinder, in [-0.5, 0.5)."""
    return (d + 0.5) % 1.0 - 0.5


def _signed_areas(uv: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """``(f,)`` signed areas of ``faces`` (rows of ``uv``) in the periodic rectangle."""
    a, b, c = uv[faces[:, 0]], uv[faces[:, 1]], uv[faces[:, 2]]
    e1 = np.stack([_wrapped(b[:, 0] - a[:, 0]), b[:, 1] - a[:, 1]], axis=1)
    e2 = np.stack([_wrapped(c[:, 0] - a[:, 0]), c[:, 1] - a[:, 1]], axis=1)
    return 0.5 * (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])


def _cylinder_faces(faces: np.ndarray, kept: np.ndarray) -> np.ndarray:
    """The faces of only kept vertices, as rows of the kept vertices (``kept`` ascending)."""
    inside = np.isin(faces, kept).all(axis=1)
    return np.searchsorted(kept, faces[inside])


def fit_uv(
    image: np.ndarray,
    vertex_uv: np.ndarray,
    targets: np.ndarray,
    bits: int,
    faces: np.ndarray,
    kept: np.ndarray,
) -> np.ndarray:
    """Grid coordinates at which the bilinear sample of ``image`` is nearest each target.

    Parameters
    ----------
    image : (h, w, 3) float64
        The image the decoder samples (the composed lossless layers).
    vertex_uv : (k, 2) float64
        The map's coordinates of the kept vertices (u periodic, v in [0, 1]).
    targets : (k, 3) float64
        The input's vertices, in the image's units.
    bits : int
        The grid is ``k / (2**bits - 1)`` per coordinate.
    faces : (f, 3) int64, kept : (k,) int64 ascending
        The input's faces and the input indices of ``vertex_uv``'s rows.

    Returns
    -------
    (k, 2) float64 on the grid, u in [0, 1], v in [0, 1].

    A few Gauss-Newton steps to the closest point of the bilinear surface,
    then the best of the grid points around it and the grid point nearest
    ``vertex_uv`` (so no vertex samples farther from its target than
    rounding would).  A vertex moves at most :data:`FIT_RADIUS_PIXELS` and
    :data:`FIT_EDGE_FRACTION` of its shortest edge in the map; a vertex of a
    face whose map area would flip or shrink below :data:`FIT_MIN_AREA` of
    the map's goes back to rounding (closest points may otherwise collapse
    thin triangles, whose cotangents the curvature error d_H divides by).
    """
    h, w = image.shape[:2]
    scale = np.array([w, h - 1], dtype=np.float64)
    uv0 = np.asarray(vertex_uv, dtype=np.float64)
    targets = np.asarray(targets, dtype=np.float64)
    local = _cylinder_faces(np.asarray(faces, dtype=np.int64), np.asarray(kept, dtype=np.int64))
    edges = np.concatenate([local[:, [0, 1]], local[:, [1, 2]], local[:, [2, 0]]])
    d = uv0[edges[:, 0]] - uv0[edges[:, 1]]
    length = np.hypot(_wrapped(d[:, 0]), d[:, 1])
    shortest = np.full(len(uv0), np.inf)
    np.minimum.at(shortest, edges.ravel(), np.repeat(length, 2))
    radius = np.minimum(FIT_RADIUS_PIXELS / scale, FIT_EDGE_FRACTION * shortest[:, None])

    def error(uv):
        from sgi.codec.geometry_image import sample_bilinear

        return np.sum((sample_bilinear(image, uv) - targets) ** 2, axis=1)

    uv, best = uv0.copy(), error(uv0)
    for _ in range(FIT_ITERATIONS):
        value, jac = _sample_with_gradient(image, uv)
        residual = value - targets
        jtj = np.einsum("kci,kcj->kij", jac, jac)
        jtr = np.einsum("kci,kc->ki", jac, residual)
        jtj += np.eye(2) * (1e-12 + 1e-9 * np.trace(jtj, axis1=1, axis2=2))[:, None, None]
        step = -np.linalg.solve(jtj, jtr[..., None])[..., 0]
        # At most half a pixel a step: the bilinear surface is piecewise.
        step *= np.minimum(1.0, 0.5 / np.maximum(np.abs(step * scale).max(axis=1), 1e-300))[:, None]
        trial = np.clip(uv + step, uv0 - radius, uv0 + radius)
        trial[:, 1] = np.clip(trial[:, 1], 0.0, 1.0)
        trial_error = error(trial)
        better = trial_error < best
        uv[better], best[better] = trial[better], trial_error[better]

    q = (1 << int(bits)) - 1
    centre = np.rint(np.stack([np.mod(uv[:, 0], 1.0), uv[:, 1]], axis=1) * q).astype(np.int64)
    rounded = np.rint(np.stack([np.mod(uv0[:, 0], 1.0), uv0[:, 1]], axis=1) * q).astype(np.int64)
    chosen, best = rounded.copy(), error(rounded / q)
    offsets = range(-FIT_WINDOW, FIT_WINDOW + 1)
    for du in offsets:
        for dv in offsets:
            grid = centre + np.array([du, dv])
            grid[:, 0] %= q  # k / q with k = q is u = 1 = 0: the neighbours wrap
            grid[:, 1] = np.clip(grid[:, 1], 0, q)
            move = grid / q - uv0
            within = np.all(np.abs(np.stack([_wrapped(move[:, 0]), move[:, 1]], 1)) <= radius, 1)
            candidate_error = error(grid / q)
            better = (candidate_error < best) & within
            chosen[better], best[better] = grid[better], candidate_error[better]
    # Faces that flip or collapse send their vertices back to rounding.
    reference = _signed_areas(uv0, local)
    for _ in range(16):
        area = _signed_areas(chosen / q, local) * np.sign(reference)
        bad = local[area < FIT_MIN_AREA * np.abs(reference)].ravel()
        bad = bad[np.any(chosen[bad] != rounded[bad], axis=1)]
        if not bad.size:
            break
        chosen[bad] = rounded[bad]
    return chosen / q


def encode_side(
    n: int, faces: np.ndarray, kept: np.ndarray, vertex_uv: np.ndarray, bits: int
) -> bytes:
    """The Draco section: connectivity, image coordinates at ``bits``, the cut-disk flags."""
    if not 2 <= bits <= 30:
        raise CodecError(f"image-coordinate bits must be 2..30, not {bits}")
    return _encode(side_points(n, faces, kept, vertex_uv), faces, bits, unit_grid=True)


def decode_side(data: bytes, n: int, f: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(faces (f, 3) int64, removed (r,) int64, vertex_uv (n - r, 2) float64)`` in Draco order.

    ``removed`` ascending, the kept vertices are the others ascending and
    ``vertex_uv`` is theirs (u folded into [0, 1), v clipped to [0, 1]).
    Raises :class:`ContainerError` when the section does not decode to
    ``n`` vertices and ``f`` faces within range.
    """
    points, faces = _decode(data)
    if points.shape != (n, 3) or faces.shape != (f, 3):
        raise ContainerError(
            f"the Draco section holds {len(points)} vertices and {len(faces)} faces, the header "
            f"says {n} and {f}"
        )
    if faces.size and (faces.min() < 0 or faces.max() >= n):
        raise ContainerError(f"Draco face indices leave 0..{n - 1}")
    if not np.all(np.isfinite(points)):
        raise ContainerError("the Draco section holds non-finite coordinates")
    flag = points[:, 2] > 0.5
    removed = np.flatnonzero(flag)
    uv = points[~flag, :2]
    uv = np.stack([np.mod(uv[:, 0], 1.0), np.clip(uv[:, 1], 0.0, 1.0)], axis=1)
    return faces, removed, uv
