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
Draco's predictor codes in a few bits, plus a unique offset below the
quantization step, so that Draco's merging of points with equal values
never joins two of them.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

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


def _draco():
    import DracoPy

    return DracoPy


def _encode(points: np.ndarray, faces: np.ndarray, bits: int) -> bytes:
    try:
        return _draco().encode(
            np.ascontiguousarray(points, dtype=np.float64),
            np.ascontiguousarray(faces, dtype=np.uint32),
            quantization_bits=int(bits),
            compression_level=COMPRESSION_LEVEL,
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


def side_points(
    n: int, faces: np.ndarray, kept: np.ndarray, vertex_uv: np.ndarray, bits: int
) -> np.ndarray:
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
        # Distinct inputs, so Draco's merge of equal points never joins two of them.
        step = 1.0 / ((1 << bits) - 1)
        offsets = np.arange(1, removed.sum() + 1) / (removed.sum() + 2) * step * 1e-3
        points[removed, :2] = uv[removed] + offsets[:, None]
    return points


def encode_side(
    n: int, faces: np.ndarray, kept: np.ndarray, vertex_uv: np.ndarray, bits: int
) -> bytes:
    """The Draco section: connectivity, image coordinates at ``bits``, the cut-disk flags."""
    if not 2 <= bits <= 30:
        raise CodecError(f"image-coordinate bits must be 2..30, not {bits}")
    return _encode(side_points(n, faces, kept, vertex_uv, bits), faces, bits)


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
