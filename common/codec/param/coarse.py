"""Carrying a coarse copy's map of the strip to the full cut cylinder, without a fold.

A large mesh is parameterized on a coarse copy
(:func:`~sgi.codec.param.decimate.decimate_cylinder`: a subset of its
vertices, the same boundary loops, the same topology) and the map is
carried back here:

1. every coarse vertex keeps its coordinates (it is an input vertex);
2. every other vertex is projected to its closest point on the coarse
   surface (:func:`closest_points`) and takes the coordinates of that point
   in the coarse map, barycentrically in the face it falls on;
3. where that folds a face (a bump finer than the coarse faces projects
   onto itself), the vertices around the fold are moved to convex
   combinations of their neighbours (:func:`repair_folds`): 2D mean-value
   weights of the carried map where a vertex's star is not folded, which
   that map satisfies exactly (mean-value coordinates reproduce a planar
   star, Floater 2003), and the 3D mean-value weights of the surface where
   it is.  Held on a ring of unchanged vertices, the region is grown until
   no face is folded; the whole cylinder, held on its two loops, is a
   convex-combination map of the periodic strip, a bijection whatever the
   weights (see :mod:`~sgi.codec.param.stretch`).

Coordinates: u in [0, 1) periodic, v in [0, 1]; lengths in the input's units.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.spatial import cKDTree

from sgi.codec.param.layout import signed_areas_2d
from sgi.codec.param.stretch import MAX_FACE_SPAN, _period_shifts, mean_value_weights
from sgi.errors import ParameterizationError


class CarryError(ParameterizationError):
    """The carried map could not be freed of its folds (the full mesh is then mapped itself)."""


#: Nearest coarse faces (by centroid) among which each vertex's closest point is sought.
CANDIDATE_FACES = 8
#: Vertices projected at once (bounds the temporaries to about 100 MB).
PROJECTION_CHUNK = 1 << 16
#: Rings of vertices around the folded faces first moved by :func:`repair_folds`.
REPAIR_RINGS = 2
#: A carried face of twice-signed area below this (in the strip) counts as folded.
MIN_SIGNED_AREA = 1e-14


def closest_points(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray):
    """Each point's closest point on a triangle mesh, among its nearest faces.

    ``points : (p, 3)``, ``vertices : (n, 3)``, ``faces : (m, 3) int64``.
    The closest point is sought on the :data:`CANDIDATE_FACES` faces whose
    centroids are nearest (exact for a point near a mesh of fair triangles,
    which the coarse copy is).  Returns ``(face (p,) int64, bary (p, 3)
    float64, distance (p,) float64)``: the face, the point's barycentric
    coordinates in it (non-negative, summing to 1) and the distance.
    """
    centroids = vertices[faces].mean(axis=1)
    tree = cKDTree(centroids)
    k = min(CANDIDATE_FACES, len(faces))
    face_out = np.empty(len(points), np.int64)
    bary_out = np.empty((len(points), 3))
    dist_out = np.empty(len(points))
    for lo in range(0, len(points), PROJECTION_CHUNK):
        chunk = points[lo : lo + PROJECTION_CHUNK]
        _, near = tree.query(chunk, k=k)
        near = near.reshape(len(chunk), k)
        tri = vertices[faces[near]]  # (c, k, 3 corners, 3)
        bary, d2 = _closest_on_triangles(np.repeat(chunk[:, None, :], k, axis=1), tri)
        best = np.argmin(d2, axis=1)
        rows = np.arange(len(chunk))
        face_out[lo : lo + len(chunk)] = near[rows, best]
        bary_out[lo : lo + len(chunk)] = bary[rows, best]
        dist_out[lo : lo + len(chunk)] = np.sqrt(d2[rows, best])
    return face_out, bary_out, dist_out


def _closest_on_triangles(p: np.ndarray, tri: np.ndarray):
    """Barycentric coordinates ``(..., 3)`` of the closest point of each triangle
    ``tri : (..., 3, 3)`` to ``p : (..., 3)``, and the squared distance ``(...)``.

    Inside the triangle's prism the orthogonal projection; outside it the
    closest point of the nearest edge (a degenerate triangle is its edges).
    """
    a, b, c = tri[..., 0, :], tri[..., 1, :], tri[..., 2, :]
    ab, ac, ap = b - a, c - a, p - a
    d00 = (ab * ab).sum(-1)
    d01 = (ab * ac).sum(-1)
    d11 = (ac * ac).sum(-1)
    d20 = (ap * ab).sum(-1)
    d21 = (ap * ac).sum(-1)
    denom = d00 * d11 - d01 * d01
    with np.errstate(divide="ignore", invalid="ignore"):
        v = (d11 * d20 - d01 * d21) / denom
        w = (d00 * d21 - d01 * d20) / denom
    u = 1.0 - v - w
    inside = (u >= 0) & (v >= 0) & (w >= 0) & np.isfinite(v) & np.isfinite(w)
    bary = np.stack([u, v, w], axis=-1)
    best = np.full(p.shape[:-1], np.inf)
    out = np.zeros(p.shape[:-1] + (3,))
    proj = a + v[..., None] * ab + w[..., None] * ac
    d_in = ((p - proj) ** 2).sum(-1)
    best = np.where(inside, d_in, best)
    out = np.where(inside[..., None], bary, out)
    # The three edges, each as a segment from corner i to corner j.
    for i, j in ((0, 1), (1, 2), (2, 0)):
        s, e = tri[..., i, :], tri[..., j, :]
        se = e - s
        length2 = (se * se).sum(-1)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.clip(((p - s) * se).sum(-1) / length2, 0.0, 1.0)
        t = np.where(length2 > 0, t, 0.0)
        q = s + t[..., None] * se
        d = ((p - q) ** 2).sum(-1)
        closer = ~inside & (d < best)
        edge_bary = np.zeros(out.shape)
        edge_bary[..., i] = 1.0 - t
        edge_bary[..., j] = t
        best = np.where(closer, d, best)
        out = np.where(closer[..., None], edge_bary, out)
    return out, best


def carry_uv(
    vertices: np.ndarray,
    coarse: np.ndarray,
    coarse_faces: np.ndarray,
    coarse_face_uv: np.ndarray,
) -> np.ndarray:
    """``(n, 2)``: every vertex's coordinates in the coarse map (steps 1 and 2 of the module).

    ``vertices : (n, 3)`` the full cut cylinder, ``coarse : (k,) int64`` the
    input indices of the coarse vertices, ``coarse_faces : (m_c, 3)``
    indexing ``coarse``, ``coarse_face_uv : (m_c, 3, 2)`` the coarse map's
    corners (u unwrapped per face).  u in [0, 1), v in [0, 1].
    """
    n = len(vertices)
    uv = np.empty((n, 2))
    other = np.ones(n, bool)
    other[coarse] = False
    rest = np.flatnonzero(other)
    face, bary, _ = closest_points(vertices[rest], vertices[coarse], coarse_faces)
    uv[rest] = np.einsum("pc,pck->pk", bary, coarse_face_uv[face])
    corner_of = np.empty((len(coarse), 2))
    corner_of[coarse_faces.ravel()] = coarse_face_uv.reshape(-1, 2)
    uv[coarse] = corner_of
    uv[:, 0] %= 1.0
    np.clip(uv[:, 1], 0.0, 1.0, out=uv[:, 1])
    return uv


def relax(
    vertices: np.ndarray,
    faces: np.ndarray,
    loops: tuple[np.ndarray, np.ndarray],
    vertex_uv: np.ndarray,
    face_uv: np.ndarray,
    sweeps: int,
) -> np.ndarray:
    """``sweeps`` Jacobi sweeps of the 3D mean-value combination over the interior vertices.

    Each sweep moves every interior vertex to the mean-value combination of
    its neighbours (the loops held): the fine-scale unevenness that
    projecting onto coarse faces leaves smooths out within a few sweeps,
    while the coarse map's spread, at the scale of its faces, moves by no
    more than a few edges.  Returns ``(n, 2)``, u in [0, 1).
    """
    n = len(vertices)
    rows, cols, w = mean_value_weights(vertices, faces)
    shifts, _ = _period_shifts(faces, vertex_uv, face_uv)
    held = np.zeros(n, bool)
    held[np.concatenate(loops)] = True
    total = np.bincount(rows, weights=w, minlength=n)
    uv = vertex_uv.copy()
    for _ in range(sweeps):
        u = np.bincount(rows, weights=w * (uv[cols, 0] + shifts - uv[rows, 0]), minlength=n)
        v = np.bincount(rows, weights=w * (uv[cols, 1] - uv[rows, 1]), minlength=n)
        step = np.stack([u, v], axis=1) / total[:, None]
        step[held] = 0.0
        uv += step
    uv[:, 0] %= 1.0
    return uv


def folded_faces(face_uv: np.ndarray) -> np.ndarray:
    """``(m,) bool``: faces of the strip folded, collapsed or wider than a face may be in u."""
    span = np.abs(face_uv[:, 1:, 0] - face_uv[:, :1, 0]).max(axis=1)
    return (2.0 * signed_areas_2d(face_uv) < MIN_SIGNED_AREA) | (span >= MAX_FACE_SPAN)


def _planar_mean_value_weights(corners: np.ndarray) -> np.ndarray:
    """Mean-value weights of a planar map, per (vertex, neighbour) pair as
    :func:`~sgi.codec.param.stretch.mean_value_weights` orders them ``(6 m,)``;
    ``corners : (m, 3, 2)`` the faces' images (u unwrapped)."""
    weights = []
    for k in range(3):
        i, j, h = corners[:, k], corners[:, (k + 1) % 3], corners[:, (k + 2) % 3]
        a, b = j - i, h - i
        la, lb = np.linalg.norm(a, axis=1), np.linalg.norm(b, axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            cos = np.clip((a * b).sum(1) / (la * lb), -1.0, 1.0)
            half = np.tan(0.5 * np.arccos(cos))
            weights += [half / la, half / lb]
    return np.concatenate(weights)


def repair_folds(
    vertices: np.ndarray,
    faces: np.ndarray,
    loops: tuple[np.ndarray, np.ndarray],
    vertex_uv: np.ndarray,
    face_uv: np.ndarray,
) -> tuple[np.ndarray, int]:
    """The carried map with every fold removed (step 3 of the module).

    ``vertices : (n, 3)``, ``faces : (m, 3)`` the cut cylinder, ``loops`` its
    boundary loops (never moved), ``vertex_uv : (n, 2)`` and ``face_uv : (m,
    3, 2)`` the carried map.  Returns ``(vertex_uv (n, 2), moved)``: the map
    and how many vertices were moved (0 if nothing was folded).  Raises
    :class:`CarryError` if even the whole cylinder's solve folds (its
    convex combinations can collapse a limb's faces in floating point).
    """
    n = len(vertices)
    F = faces
    bad = folded_faces(face_uv)
    if not bad.any():
        return vertex_uv, 0
    fixed_loop = np.zeros(n, bool)
    fixed_loop[np.concatenate(loops)] = True
    shifts, corner_shift = _period_shifts(F, vertex_uv, face_uv)
    rows, cols, w3 = mean_value_weights(vertices, F)
    w2 = _planar_mean_value_weights(face_uv)
    star_folded = np.zeros(n, bool)
    star_folded[F[bad].ravel()] = True
    weights = np.where(star_folded[rows] | ~np.isfinite(w2) | (w2 <= 0), w3, w2)
    adjacency = sp.csr_matrix((np.ones(len(rows), bool), (rows, cols)), shape=(n, n))
    region = star_folded.copy()
    for _ in range(REPAIR_RINGS):
        region |= adjacency @ region
    uv = vertex_uv
    while True:
        free = np.flatnonzero(region & ~fixed_loop)
        uv = _convex_solve(F, vertex_uv, rows, cols, weights, shifts, free)
        corners = uv[F].copy()
        corners[..., 0] += corner_shift
        if not folded_faces(corners).any():
            uv[:, 0] %= 1.0
            return uv, len(free)
        if region.all():
            raise CarryError("the map carried from the coarse copy folds faces")
        # Twice the rings, at least to the folds of this solve.
        grown = region.copy()
        for _ in range(max(REPAIR_RINGS, 1)):
            grown |= adjacency @ grown
        grown[F[folded_faces(corners)].ravel()] = True
        region = grown if grown.sum() < 0.5 * n else np.ones(n, bool)


def _convex_solve(F, uv, rows, cols, weights, shifts, free) -> np.ndarray:
    """``uv`` with the ``free`` vertices moved to the convex combinations ``weights`` give.

    ``rows, cols, weights, shifts : (6 m,)`` per (vertex, neighbour) pair
    (the weight of ``cols[k]`` in ``rows[k]``'s combination and the whole
    periods between them); every other vertex is held.
    """
    n = len(uv)
    index = np.full(n, -1)
    index[free] = np.arange(len(free))
    r, c = index[rows], index[cols]
    keep = r >= 0
    r, c, w, s, cols_k = r[keep], c[keep], weights[keep], shifts[keep], cols[keep]
    to_free = c >= 0
    k = len(free)
    matrix = sp.csc_matrix((-w[to_free], (r[to_free], c[to_free])), shape=(k, k)) + sp.diags(
        np.bincount(r, weights=w, minlength=k)
    )
    held = ~to_free
    rhs_u = np.bincount(r, weights=w * s, minlength=k)
    rhs_u += np.bincount(r[held], weights=(w * uv[cols_k, 0])[held], minlength=k)
    rhs_v = np.bincount(r[held], weights=(w * uv[cols_k, 1])[held], minlength=k)
    lu = spla.splu(sp.csc_matrix(matrix), permc_spec="COLAMD")
    out = uv.copy()
    out[free, 0] = lu.solve(rhs_u)
    out[free, 1] = lu.solve(rhs_v)
    return out
