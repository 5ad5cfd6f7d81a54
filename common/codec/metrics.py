"""Error measures of section 4 of the paper, used by every study.

All of them compare two meshes with the same connectivity, vertex by vertex,
in unit-cube units: pass the original's :class:`~common.mesh.Normalization`
so that both meshes are scaled the same way.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from sgi.codec.laplacian import mean_curvature_normal, stiffness_matrix


def rms_error(reference: np.ndarray, other: np.ndarray) -> float:
    """d_r: root-mean-square vertex distance, ``sqrt(mean_i |v_i - v'_i|^2)``.

    ``reference, other : (n, 3) float64`` in the same units.
    """
    reference, other = np.asarray(reference, float), np.asarray(other, float)
    if reference.shape != other.shape:
        raise ValueError(f"shapes differ: {reference.shape} vs {other.shape}")
    return float(np.sqrt(np.mean(np.sum((reference - other) ** 2, axis=1))))


DH_FORMS = ("integrated", "pointwise", "uniform")
"""The definitions of the vectors d_H compares, see :func:`laplacian_coordinates`."""


def cotangent_laplacian_vectors(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """``K v``: the cotangent-Laplacian vector of every vertex, ``(n, 3) float64``.

    ``(K v)_i = 1/2 sum_j (cot a_ij + cot b_ij)(v_i - v_j) = A_i (2 H n)_i``, the
    mean-curvature normal integrated over the vertex's area.
    """
    return stiffness_matrix(vertices, faces) @ vertices


def uniform_laplacian_vectors(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """``delta_i = v_i - (1 / |N(i)|) sum_{j in N(i)} v_j``, ``(n, 3) float64``.

    The uniform-weight differential coordinates (Sorkine et al.; the paper's
    reference [21]) over the edge neighbours ``N(i)`` of ``faces``.  Units of
    length; on a regular mesh ``|delta_i|`` is about ``h^2 H`` for edge
    length ``h``, and it has a tangential part where the mesh is irregular.
    A vertex in no face gets 0.
    """
    V = np.asarray(vertices, dtype=np.float64)
    F = np.asarray(faces, dtype=np.int64)
    n = len(V)
    edges = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    edges = np.unique(np.sort(edges, axis=1), axis=0)
    rows = np.concatenate([edges[:, 0], edges[:, 1]])
    cols = np.concatenate([edges[:, 1], edges[:, 0]])
    adjacency = sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n))
    degree = np.asarray(adjacency.sum(axis=1)).ravel()
    mean = (adjacency @ V) / np.maximum(degree, 1.0)[:, None]
    return np.where(degree[:, None] > 0, V - mean, 0.0)


def laplacian_coordinates(
    vertices: np.ndarray, faces: np.ndarray, form: str = "integrated"
) -> np.ndarray:
    """The vector of every vertex that d_H compares, ``(n, 3) float64``.

    ``form`` (one of :data:`DH_FORMS`):

    - ``"integrated"``: ``K v`` (:func:`cotangent_laplacian_vectors`), the
      mean-curvature normal ``2 H n`` integrated over the vertex's area
      ``A_i``; units of length, so it scales like ``s`` with the mesh and
      like ``A_i ~ 1 / n`` with the vertex density.
    - ``"pointwise"``: ``Delta v = M^{-1} K v`` with the barycentric lumped
      mass ``M = diag(A_i)`` (:func:`sgi.codec.laplacian.mean_curvature_normal`),
      the paper's ``Delta v = H n`` (section 4; it converges to ``2 H n``);
      units of 1 / length, scaling like ``1 / s``, independent of density on
      a smooth surface (about ``2 / r`` on a sphere of radius ``r``).
    - ``"uniform"``: :func:`uniform_laplacian_vectors`, units of length,
      scaling like ``s`` and like the squared edge length.
    """
    V = np.asarray(vertices, dtype=np.float64)
    F = np.asarray(faces, dtype=np.int64)
    if form == "integrated":
        return cotangent_laplacian_vectors(V, F)
    if form == "pointwise":
        return mean_curvature_normal(V, F)
    if form == "uniform":
        return uniform_laplacian_vectors(V, F)
    raise ValueError(f"d_H form must be one of {DH_FORMS}, not {form!r}")


def mean_curvature_error(
    reference: np.ndarray, other: np.ndarray, faces: np.ndarray, form: str = "integrated"
) -> float:
    """d_H: RMS over the vertices of the difference of both meshes' Laplacian vectors.

    ``d_H = sqrt(mean_i |L(v)_i - L(v')_i|^2)`` with ``L`` the
    :func:`laplacian_coordinates` of ``form``, each mesh's built from its
    own geometry on the shared ``faces : (m, 3) int64``.  The default
    ``"integrated"`` compares ``K v`` (the area-integrated mean-curvature
    normal): the pointwise one grows like 1 / (edge length) and puts
    10 log10(1/d_H) far below zero on unit-cube models, while ``K v`` gives
    the 20-40 dB scale of the paper's Table 1 (35.8 dB, i.e. d_H = 2.6e-4,
    for Bimba).  ``"pointwise"`` is the paper's formula as written.
    """
    a = laplacian_coordinates(reference, faces, form)
    b = laplacian_coordinates(other, faces, form)
    return rms_error(a, b)


def psnr(d_r: float) -> float:
    """``20 log10(1 / d_r)`` in dB, for d_r in unit-cube units (inf when exact)."""
    return float("inf") if d_r == 0 else float(20 * np.log10(1.0 / d_r))


def curvature_db(d_h: float) -> float:
    """``10 log10(1 / d_H)`` in dB, the figure of the paper's Table 1."""
    return float("inf") if d_h == 0 else float(10 * np.log10(1.0 / d_h))


def compare(reference_unit: np.ndarray, other_unit: np.ndarray, faces: np.ndarray) -> dict:
    """All four figures for two unit-cube vertex arrays on the same faces."""
    d_r = rms_error(reference_unit, other_unit)
    d_h = mean_curvature_error(reference_unit, other_unit, faces)
    return {"d_r": d_r, "d_H": d_h, "psnr_db": psnr(d_r), "curvature_db": curvature_db(d_h)}


# --------------------------------------------------------------------------- #
# Connectivity-free: distances between surfaces from points sampled on both
#
# The measures above need the two meshes to share their faces; a decimated
# Draco mesh or a grid mesh does not.  These compare the surfaces themselves:
# points are sampled uniformly by area on each, and each point's exact
# distance to the other surface (the nearest point of the nearest triangle) is
# taken, both ways.


def sample_surface(
    vertices: np.ndarray, faces: np.ndarray, count: int, rng: np.random.Generator
) -> np.ndarray:
    """``(count, 3) float64`` points uniform by area on the triangles.

    A face is drawn with probability proportional to its area, then a point
    uniform in it by the folded square-root-free map: ``(r1, r2)`` uniform in
    the unit square, folded into the triangle ``r1 + r2 <= 1``.
    """
    return _sample_with_faces(vertices, faces, count, rng)[0]


def _sample_with_faces(vertices, faces, count, rng):
    """:func:`sample_surface`'s points and the ``(count,) int64`` face of each."""
    V = np.asarray(vertices, dtype=np.float64)
    F = np.asarray(faces, dtype=np.int64)
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    areas = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    total = areas.sum()
    if not (np.isfinite(total) and total > 0):
        raise ValueError("the surface has no area to sample")
    picked = rng.choice(len(F), size=count, p=areas / total)
    r = rng.random((count, 2))
    fold = r.sum(axis=1) > 1.0
    r[fold] = 1.0 - r[fold]
    a, b, c = a[picked], b[picked], c[picked]
    return a + r[:, :1] * (b - a) + r[:, 1:] * (c - a), picked


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """``(m, 3) float64`` unit normals by the winding; 0 for a zero-area face."""
    V = np.asarray(vertices, dtype=np.float64)
    F = np.asarray(faces, dtype=np.int64)
    cross = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    length = np.linalg.norm(cross, axis=1, keepdims=True)
    return np.divide(cross, length, out=np.zeros_like(cross), where=length > 0)


def closest_points_on_triangles(
    points: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray
) -> np.ndarray:
    """``(k, 3)``: the point of triangle ``(a_i, b_i, c_i)`` nearest to ``points_i``.

    All inputs ``(k, 3) float64``, one triangle per point.  The Voronoi-region
    case analysis of the triangle (vertex, edge or face region, decided by the
    barycentric signs), vectorized; degenerate triangles fall to their edges.
    """
    p = np.asarray(points, dtype=np.float64)
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = _dot(ab, ap), _dot(ac, ap)
    bp = p - b
    d3, d4 = _dot(ab, bp), _dot(ac, bp)
    cp = p - c
    d5, d6 = _dot(ab, cp), _dot(ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    out = np.empty_like(p)
    done = np.zeros(len(p), dtype=bool)

    def take(mask, value):
        mask = mask & ~done
        out[mask] = value[mask] if value.ndim == 2 else value
        done[mask] = True

    with np.errstate(divide="ignore", invalid="ignore"):
        take((d1 <= 0) & (d2 <= 0), a)
        take((d3 >= 0) & (d4 <= d3), b)
        take((d6 >= 0) & (d5 <= d6), c)
        t = d1 / (d1 - d3)
        take((vc <= 0) & (d1 >= 0) & (d3 <= 0), a + t[:, None] * ab)
        t = d2 / (d2 - d6)
        take((vb <= 0) & (d2 >= 0) & (d6 <= 0), a + t[:, None] * ac)
        t = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        take((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0), b + t[:, None] * (c - b))
        denom = va + vb + vc
        v, w = vb / denom, vc / denom
        inside = a + v[:, None] * ab + w[:, None] * ac
    rest = ~done
    out[rest] = inside[rest]
    # Only a zero-length edge or zero-area triangle gives 0/0 above; its
    # nearest point is on its (remaining) edges.
    bad = ~np.all(np.isfinite(out), axis=1)
    if np.any(bad):
        out[bad] = _nearest_on_edges(p[bad], a[bad], b[bad], c[bad])
    return out


def _dot(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return np.einsum("ij,ij->i", x, y)


def _nearest_on_segment(p, a, b):
    ab = b - a
    length2 = _dot(ab, ab)
    t = np.divide(_dot(p - a, ab), length2, out=np.zeros(len(p)), where=length2 > 0)
    return a + np.clip(t, 0.0, 1.0)[:, None] * ab


def _nearest_on_edges(p, a, b, c):
    candidates = np.stack(
        [_nearest_on_segment(p, a, b), _nearest_on_segment(p, b, c), _nearest_on_segment(p, c, a)]
    )
    d = np.linalg.norm(candidates - p[None], axis=2)
    return candidates[np.argmin(d, axis=0), np.arange(len(p))]


def point_surface_distances(
    points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, candidates: int = 8
) -> np.ndarray:
    """``(k,) float64``: the exact distance of each point to the surface ``(vertices, faces)``.

    The distances of :func:`nearest_faces`.
    """
    return nearest_faces(points, vertices, faces, candidates)[0]


def nearest_faces(
    points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, candidates: int = 8
) -> tuple[np.ndarray, np.ndarray]:
    """``(k,) float64, (k,) int64``: each point's exact distance to the surface and its face.

    The face is one whose nearest point is nearest to the point (on an edge
    or corner shared by several, any of them).

    The triangles are grouped by their radius ``R`` (largest centroid-to-
    corner distance, groups a factor 4 apart).  In each group a KD-tree of
    the centroids gives each point its ``candidates`` nearest triangles and
    their exact distances (:func:`closest_points_on_triangles`).  The best
    distance so far is exact for the group once it is no farther than
    ``c_k - R_group``, ``c_k`` the k-th centroid distance (no triangle beyond
    can come closer); the points where it is not are redone with four times
    as many candidates, until it is or the whole group was tried.  Grouping
    keeps a few large triangles from making the bound useless for all.
    """
    from scipy.spatial import cKDTree

    p = np.asarray(points, dtype=np.float64)
    V = np.asarray(vertices, dtype=np.float64)
    F = np.asarray(faces, dtype=np.int64)
    tri = V[F]  # (m, 3, 3)
    centroids = tri.mean(axis=1)
    radii = np.max(np.linalg.norm(tri - centroids[:, None], axis=2), axis=1)
    scale = max(float(radii.max()), 1e-300)
    group = np.floor(np.log(np.maximum(radii, scale * 1e-6) / scale) / np.log(4.0)).astype(int)
    best = np.full(len(p), np.inf)
    best_face = np.zeros(len(p), dtype=np.int64)
    for g in np.unique(group)[::-1]:  # small triangles (most of them) first
        rows = np.flatnonzero(group == g)
        g_tri, g_radius = tri[rows], float(radii[rows].max())
        tree = cKDTree(centroids[rows])
        todo = np.arange(len(p))
        k, tried = min(candidates, len(rows)), 0
        while todo.size:
            centroid_d, nearest = tree.query(p[todo], k=k)
            centroid_d = centroid_d.reshape(len(todo), k)
            nearest = nearest.reshape(len(todo), k)
            q_points = p[todo]
            for j in range(tried, k):  # the nearer ones were measured in the last round
                t = g_tri[nearest[:, j]]
                q = closest_points_on_triangles(q_points, t[:, 0], t[:, 1], t[:, 2])
                d = np.linalg.norm(q - q_points, axis=1)
                nearer = d < best[todo]
                best[todo[nearer]] = d[nearer]
                best_face[todo[nearer]] = rows[nearest[nearer, j]]
            if k == len(rows):
                break
            todo = todo[best[todo] > centroid_d[:, -1] - g_radius]
            k, tried = min(4 * k, len(rows)), k
    return best, best_face


def surface_distance(
    vertices_a: np.ndarray,
    faces_a: np.ndarray,
    vertices_b: np.ndarray,
    faces_b: np.ndarray,
    rng: np.random.Generator,
    samples: int = 20000,
) -> dict:
    """Symmetric point-to-surface RMS and Hausdorff distance, and normal-angle error.

    ``samples`` points uniform by area on each surface
    (:func:`sample_surface`, drawn from ``rng``), each one's exact distance
    to the other surface (:func:`point_surface_distances`).  Both surfaces
    must be in the same units (pass unit-cube coordinates for unit-cube
    figures); they need not share vertices or faces.

    Returns
    -------
    dict with ``p2s_rms`` = sqrt of the mean squared distance over both
    sample sets, ``hausdorff`` = the largest distance either way (a sampled
    lower bound of the true Hausdorff distance), and the one-sided
    ``rms_ab``, ``rms_ba``, ``max_ab``, ``max_ba`` (``ab``: from points on
    a to surface b); ``normal_rms`` = the RMS over both sample sets of the
    angle in radians between the face normal at each sample and the face
    normal at its nearest point on the other surface (:func:`face_normals`;
    a zero-area nearest face counts pi/2), with the one-sided
    ``normal_rms_ab``, ``normal_rms_ba``.  Face normals are those a flat-
    shaded render shows, and a midpoint subdivision keeps them.
    """
    pa, fa = _sample_with_faces(vertices_a, faces_a, samples, rng)
    pb, fb = _sample_with_faces(vertices_b, faces_b, samples, rng)
    d_ab, near_b = nearest_faces(pa, vertices_b, faces_b)
    d_ba, near_a = nearest_faces(pb, vertices_a, faces_a)
    normals_a = face_normals(vertices_a, faces_a)
    normals_b = face_normals(vertices_b, faces_b)
    angle_ab = _angles(normals_a[fa], normals_b[near_b])
    angle_ba = _angles(normals_b[fb], normals_a[near_a])
    return {
        "normal_rms": float(np.sqrt(0.5 * (np.mean(angle_ab**2) + np.mean(angle_ba**2)))),
        "normal_rms_ab": float(np.sqrt(np.mean(angle_ab**2))),
        "normal_rms_ba": float(np.sqrt(np.mean(angle_ba**2))),
        "p2s_rms": float(np.sqrt(0.5 * (np.mean(d_ab**2) + np.mean(d_ba**2)))),
        "hausdorff": float(max(d_ab.max(), d_ba.max())),
        "rms_ab": float(np.sqrt(np.mean(d_ab**2))),
        "rms_ba": float(np.sqrt(np.mean(d_ba**2))),
        "max_ab": float(d_ab.max()),
        "max_ba": float(d_ba.max()),
    }


def _angles(n1: np.ndarray, n2: np.ndarray) -> np.ndarray:
    """Angles in radians between rows of unit vectors by atan2 (exact near 0); pi/2 for a 0 row."""
    angle = np.arctan2(np.linalg.norm(np.cross(n1, n2), axis=1), _dot(n1, n2))
    zero = ~(np.any(n1 != 0, axis=1) & np.any(n2 != 0, axis=1))
    return np.where(zero, np.pi / 2, angle)


def corresponding_normal_rms(reference: np.ndarray, other: np.ndarray, faces: np.ndarray) -> float:
    """RMS angle in radians between the normals of corresponding faces: the normal
    measure of two meshes on the same ``faces``, without any closest-point search.

    ``reference, other : (n, 3) float64`` in the same units, ``faces : (m, 3)
    int64`` shared.  Face ``f`` of one mesh is compared with face ``f`` of the
    other (:func:`face_normals`, the angle by :func:`_angles`: a zero-area face
    counts pi/2), each side weighted by its own face areas, the mean of the two
    sides' mean squares as in :func:`surface_distance`:
    ``sqrt((sum_f A_f theta_f^2 / sum A + sum_f A'_f theta_f^2 / sum A') / 2)``.
    It is the limit of ``surface_distance(...)["normal_rms"]`` when the closest
    point of every sample lies on its own face, i.e. when the two surfaces are
    near each other compared to their faces' size; O(m), where the sampled
    measure costs a KD-tree search per sample (the split search's candidates,
    ``python -m bench.objective``).
    """
    V = np.asarray(reference, dtype=np.float64)
    W = np.asarray(other, dtype=np.float64)
    F = np.asarray(faces, dtype=np.int64)
    if V.shape != W.shape:
        raise ValueError(f"shapes differ: {V.shape} vs {W.shape}")
    angles = _angles(face_normals(V, F), face_normals(W, F)) ** 2
    sides = []
    for X in (V, W):
        area = 0.5 * np.linalg.norm(
            np.cross(X[F[:, 1]] - X[F[:, 0]], X[F[:, 2]] - X[F[:, 0]]), axis=1
        )
        total = area.sum()
        sides.append(float(area @ angles / total) if total > 0 else float(np.pi**2 / 4))
    return float(np.sqrt(0.5 * (sides[0] + sides[1])))


def normal_db(normal_rms: float) -> float:
    """``20 log10(pi / normal_rms)`` in dB, ``normal_rms`` in radians: 0 dB is every
    normal reversed, +6 dB each halving of the angle (inf when exact)."""
    return float("inf") if normal_rms == 0 else float(20 * np.log10(np.pi / normal_rms))
