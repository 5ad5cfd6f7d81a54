"""The isometric phase: the stretch map made direction-aware, without ever folding a face.

The reweighted map of :mod:`~sgi.codec.param.stretch` moves every vertex to
a convex combination of its neighbours; it evens out how much area each
vertex gets but cannot undo anisotropy (a limb tip of the scorpion keeps
pixels 0.16 surface units long one way and 3e-4 the other).  This phase
starts from that map and lowers the symmetric Dirichlet energy

    E = sum_f A_f (|J_f|_F^2 + |J_f^-1|_F^2 + a (log det J_f)^2) / sum_f A_f   (>= 4)

over the interior vertices, ``J_f`` the 2 x 2 Jacobian of face ``f``'s
affine map from the surface (scaled so its area is :data:`SURFACE_AREA`
times the rectangle's, 1) to the strip, ``A_f`` its scaled area and ``a``
:data:`AREA_WEIGHT` (an area term: the symmetric Dirichlet alone trades
area for shape where limbs join).  The energy is infinite on a
collapsed face, so a descent that never crosses det J = 0 stays bijective.

The descent is Rabinovich, Poranne, Panozzo and Sorkine-Hornung's scaled
local-global iteration (SLIM, ACM TOG 2017), written here from the paper:
each round takes every face's closest rotation ``R_f`` and a weight
``W_f = U diag(w) U^T`` from the SVD ``J_f = U S V^T`` (``w_i^2 =
D'(s_i) / (2 (s_i - 1))`` for ``D(s) = s^2 + s^-2``), solves the weighted
least-squares problem ``min sum_f A_f |W_f (J_f - R_f)|_F^2`` for all free
coordinates at once (one sparse symmetric solve), and moves towards that
solution along a line.  The line search is Smith and Schaefer's (SIGGRAPH
2015): the step never exceeds :data:`STEP_FRACTION` of the smallest
positive root of ``det J_f(t) = 0`` over the faces (a quadratic in t per
face, :func:`max_steps`), then halves until the energy falls.

The domain is that of :mod:`~sgi.codec.param.stretch`: u periodic with
period 1 (each face keeps its corners' whole-period shifts from the start
map, so the cylinder's topology in the strip is unchanged), v in [0, 1],
the two boundary loops held on v = 0 and v = 1, every face within
:data:`~sgi.codec.param.stretch.MAX_FACE_SPAN` of a period in u (a step
that breaks it is halved too).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from sgi.codec.param.cut import face_areas
from sgi.codec.param.layout import signed_areas_2d
from sgi.codec.param.stretch import MAX_FACE_SPAN, _period_shifts
from sgi.errors import ParameterizationError

#: The surface is scaled to this times the rectangle's area.  Above 1 the
#: energy leans from the symmetric Dirichlet towards ``|J^-1|^2`` (Sander's
#: L2 stretch of the inverse map), which penalizes under-sampled faces more.
#: Scorpion, 20 rounds, lossless GI-512 d_r / log area ratio p5, for 0.25, 1,
#: 2, 4, 16, 64: 2.14e-3 / -3.00, 1.37e-3 / -2.01, 1.32e-3 / -1.83,
#: 1.24e-3 / -1.76, 1.46e-3 / -1.74, 1.58e-3 / -1.67 (40 rounds at 4:
#: 1.17e-3 / -1.68; at 1: 1.27e-3 / -2.03).
SURFACE_AREA = 4.0
#: Weight of the area term ``(log det J)^2`` added to each face's symmetric
#: Dirichlet energy: the symmetric Dirichlet alone lets the faces where the
#: scorpion's legs join stay anisotropic and small (log area ratio p5 -1.68).
#: Scorpion, 40 rounds, GI-512 d_r / log area p5 / min, weight 0, 1, 4:
#: 1.171e-3 / -1.68 / -4.59, 1.177e-3 / -1.60 / -3.70, 1.203e-3 / -1.36 / -3.33;
#: koala at 0 and 4: 3.34e-4 / -0.76 / -3.39 and 3.30e-4 / -0.58 / -1.54.
AREA_WEIGHT = 4.0
#: Rounds of the local-global iteration at most.
DEFAULT_ITERATIONS = 40
#: Stop when a round lowers the energy by less than this fraction.
MIN_DECREASE = 1e-3
#: A step goes at most this fraction of the way to the first collapsing face.
STEP_FRACTION = 0.8
#: Halvings of a step before the iteration gives up.
MAX_HALVINGS = 30


def surface_frames(vertices: np.ndarray, faces: np.ndarray, scale: float = 1.0):
    """Each face laid flat isometrically in its own frame, as gradient operators.

    ``vertices : (n, 3)``, ``faces : (m, 3)``; the surface is first scaled by
    ``scale`` (a length factor).  Returns ``(dx, dy, area)``, ``dx, dy :
    (m, 3)`` such that a function linear on face ``f`` with corner values
    ``g : (3,)`` has gradient ``(dx[f] @ g, dy[f] @ g)`` in the face's frame
    (corner 0 at the origin, corner 1 on the +x axis), and ``area : (m,)``
    the scaled faces' areas.
    """
    p0, p1, p2 = (vertices[faces[:, i]] * scale for i in range(3))
    e1, e2 = p1 - p0, p2 - p0
    x1 = np.linalg.norm(e1, axis=1)
    x2 = np.einsum("ij,ij->i", e1, e2) / x1
    y2 = np.linalg.norm(np.cross(e1, e2), axis=1) / x1
    zero = np.zeros_like(x1)
    dx = np.stack([-1.0 / x1, 1.0 / x1, zero], axis=1)
    dy = np.stack([(x2 - x1) / (x1 * y2), -x2 / (x1 * y2), 1.0 / y2], axis=1)
    return dx, dy, 0.5 * x1 * y2


def jacobians(corners: np.ndarray, dx: np.ndarray, dy: np.ndarray) -> np.ndarray:
    """``(m, 2, 2)``: ``J[f, k, b]`` = d(uv_k)/d(x_b) of every face's affine map.

    ``corners : (m, 3, 2)`` the faces' images (u unwrapped), ``dx, dy`` from
    :func:`surface_frames`.
    """
    return np.stack(
        [np.einsum("mc,mck->mk", dx, corners), np.einsum("mc,mck->mk", dy, corners)], axis=2
    )


def symmetric_dirichlet(J: np.ndarray) -> np.ndarray:
    """``(m,)``: ``|J|_F^2 + |J^-1|_F^2`` per face, 4 for a rotation, inf if det J <= 0."""
    frob = np.einsum("mij,mij->m", J, J)
    det = J[:, 0, 0] * J[:, 1, 1] - J[:, 0, 1] * J[:, 1, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        energy = frob * (1.0 + 1.0 / det**2)
    return np.where(det > 0, energy, np.inf)


def face_energy(J: np.ndarray, area_weight: float = AREA_WEIGHT) -> np.ndarray:
    """``(m,)``: :func:`symmetric_dirichlet` plus ``area_weight (log det J)^2``.

    Infinite where det J <= 0, as the symmetric Dirichlet is.
    """
    det = J[:, 0, 0] * J[:, 1, 1] - J[:, 0, 1] * J[:, 1, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        area_term = area_weight * np.log(np.where(det > 0, det, 1.0)) ** 2
    return symmetric_dirichlet(J) + area_term


def isometric_energy(
    vertices: np.ndarray,
    faces: np.ndarray,
    corners: np.ndarray,
    surface_area: float = SURFACE_AREA,
    area_weight: float = AREA_WEIGHT,
) -> float:
    """The energy the phase minimizes, at least 4, inf if a face is flipped or collapsed.

    ``vertices : (n, 3)``, ``faces : (m, 3)``, ``corners : (m, 3, 2)`` the
    faces' images; the surface is scaled to ``surface_area`` times the
    images' total area, and each face's :func:`symmetric_dirichlet` weighted
    by its share of the surface.
    """
    scale = np.sqrt(
        surface_area * signed_areas_2d(corners).sum() / face_areas(vertices, faces).sum()
    )
    dx, dy, area = surface_frames(vertices, faces, scale)
    return float(area @ face_energy(jacobians(corners, dx, dy), area_weight) / area.sum())


def max_steps(corners: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """``(m,)``: the smallest t > 0 at which face f of ``corners + t direction`` collapses.

    ``corners, direction : (m, 3, 2)``; every face of ``corners`` positively
    oriented.  Twice the signed area along the line is ``a t^2 + b t + c``
    with ``c > 0``; returns its smallest positive root, inf where there is
    none (the face never collapses moving that way).
    """
    e1, e2 = corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]
    d1, d2 = direction[:, 1] - direction[:, 0], direction[:, 2] - direction[:, 0]

    def cross(p, q):
        return p[:, 0] * q[:, 1] - p[:, 1] * q[:, 0]

    a = cross(d1, d2)
    b = cross(e1, d2) + cross(d1, e2)
    c = cross(e1, e2)
    out = np.full(len(c), np.inf)
    disc = b * b - 4 * a * c
    real = disc >= 0
    root = np.sqrt(np.where(real, disc, 0.0))
    # The stable pair of roots: q = -(b + sign(b) sqrt(disc)) / 2, t = q / a and c / q.
    q = -0.5 * (b + np.where(b >= 0, root, -root))
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = np.where(real & (a != 0), q / a, np.inf)
        t2 = np.where(real & (q != 0), c / q, np.inf)
    for t in (t1, t2):
        out = np.where((t > 0) & (t < out), t, out)
    return out


def svd_2x2(J: np.ndarray):
    """Closed-form signed SVD of ``J : (m, 2, 2)``: ``J = Rot(phi) diag(s1, s2) Rot(theta)``.

    Returns ``(phi, s1, s2, theta)``, each ``(m,)``, ``s1 >= |s2|`` and ``s2``
    of the sign of det J (angles in radians, Rot the counter-clockwise rotation).
    """
    a, b, c, d = J[:, 0, 0], J[:, 0, 1], J[:, 1, 0], J[:, 1, 1]
    e, f, g, h = 0.5 * (a + d), 0.5 * (a - d), 0.5 * (c + b), 0.5 * (c - b)
    q, r = np.hypot(e, h), np.hypot(f, g)
    a1, a2 = np.arctan2(g, f), np.arctan2(h, e)
    return 0.5 * (a2 + a1), q + r, q - r, 0.5 * (a2 - a1)


def slim_weights(J: np.ndarray, area_weight: float = AREA_WEIGHT):
    """SLIM's proxy for :func:`face_energy` at ``J : (m, 2, 2)`` (det J > 0).

    Returns ``(W, target)``, each ``(m, 2, 2)``: the symmetric weight
    ``U diag(w) U^T`` with ``w_i^2 = (df/ds_i) / (2 (s_i - 1))`` for ``f =
    D(s_1) + D(s_2) + a (log s_1 s_2)^2``, ``D(s) = s^2 + s^-2``: that is
    ``(s_i + 1)(s_i^2 + 1) / s_i^3 + a log(s_1 s_2) / (s_i (s_i - 1))``,
    kept at least a tenth of its first part (the area part can make it
    negative; the line search, not the proxy, guarantees descent), and
    ``W R`` with ``R = U V^T`` the closest rotation.
    """
    phi, s1, s2, theta = svd_2x2(J)
    log_det = np.log(s1 * s2)
    weights = []
    for s in (s1, s2):
        base = (s + 1) * (s * s + 1) / s**3
        gap = s - 1
        with np.errstate(divide="ignore", invalid="ignore"):
            area = np.where(np.abs(gap) > 1e-9, area_weight * log_det / (s * gap), 0.0)
        weights.append(np.sqrt(np.maximum(base + area, 0.1 * base)))
    w1, w2 = weights
    c, s = np.cos(phi), np.sin(phi)
    W = np.empty_like(J)
    W[:, 0, 0] = w1 * c * c + w2 * s * s
    W[:, 1, 1] = w1 * s * s + w2 * c * c
    W[:, 0, 1] = W[:, 1, 0] = (w1 - w2) * c * s
    angle = phi + theta
    R = np.empty_like(J)
    R[:, 0, 0] = R[:, 1, 1] = np.cos(angle)
    R[:, 1, 0] = np.sin(angle)
    R[:, 0, 1] = -R[:, 1, 0]
    return W, np.einsum("mij,mjk->mik", W, R)


def _solve(matrix, rhs):
    """``matrix^-1 rhs`` for the symmetric positive definite ``matrix`` (sparse LU,
    minimum-degree ordering of ``A + A^T``, diagonal pivots)."""
    lu = spla.splu(
        matrix, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True}
    )
    return lu.solve(rhs)


def minimize_isometric(
    vertices: np.ndarray,
    faces: np.ndarray,
    loops: tuple[np.ndarray, np.ndarray],
    vertex_uv: np.ndarray,
    face_uv: np.ndarray,
    iterations: int = DEFAULT_ITERATIONS,
    slide: bool = False,
    surface_area: float = SURFACE_AREA,
    progress=None,
    area_weight: float = AREA_WEIGHT,
) -> tuple[np.ndarray, float]:
    """The map of least :func:`face_energy` reached from a bijective one.

    ``vertices : (n, 3)`` and ``faces : (m, 3)`` the cut cylinder,
    ``loops`` its two boundary loops (held on v = 0 and v = 1; held fixed, or
    with ``slide`` free to move in u, their order kept), ``vertex_uv : (n, 2)``
    (u in [0, 1)) and ``face_uv : (m, 3, 2)`` a bijective map of the strip
    (corners unwrapped).  The surface is scaled so its area is
    ``surface_area`` times the rectangle's (above 1 the energy leans towards
    ``|J^-1|^2``, Sander's L2 stretch); ``area_weight`` weighs the area
    term.  Returns ``(vertex_uv (n, 2), energy)``, u in [0,
    1), the energy as in the module's docstring.  Raises
    :class:`ParameterizationError` if the start map has a collapsed face or
    the result is not bijective.
    """
    if iterations < 0 or not surface_area > 0:
        raise ParameterizationError(
            f"iterations must be >= 0 and surface_area > 0, not {iterations}, {surface_area}"
        )
    V, F = vertices, faces
    n, m = len(V), len(F)
    _, shift = _period_shifts(F, vertex_uv, face_uv)
    if np.any(signed_areas_2d(face_uv) <= 0):
        raise ParameterizationError("the isometric phase needs a bijective start map")
    scale = np.sqrt(surface_area * signed_areas_2d(face_uv).sum() / face_areas(V, F).sum())
    dx, dy, area = surface_frames(V, F, scale)
    weight = area / area.sum()
    boundary = np.zeros(n, bool)
    boundary[np.concatenate(loops)] = True
    movable = ~boundary | slide
    movable[loops[0][0]] = False  # u is defined up to a translation: one vertex holds it
    free_u = np.flatnonzero(movable)
    free_v = np.flatnonzero(~boundary)
    ku, kv = len(free_u), len(free_v)
    index_u, index_v = np.full(n, -1), np.full(n, -1)
    index_u[free_u] = np.arange(ku)
    index_v[free_v] = ku + np.arange(kv)

    def corners_of(uv: np.ndarray) -> np.ndarray:
        corners = uv[F].copy()
        corners[..., 0] += shift
        return corners

    def energy_of(corners: np.ndarray) -> float:
        if np.abs(corners[:, 1:, 0] - corners[:, :1, 0]).max() >= MAX_FACE_SPAN:
            return float("inf")
        return float(weight @ face_energy(jacobians(corners, dx, dy), area_weight))

    # The least-squares rows: for face f and entry (a, b) of W J, the
    # coefficient of u at corner c is W[a, 0] D_b[c], of v W[a, 1] D_b[c].
    grads = np.stack([dx, dy], axis=1)  # (m, 2 b, 3 c)
    row_ids = np.arange(4 * m).reshape(m, 2, 2)  # (f, a, b)
    cols_u, cols_v = index_u[F], index_v[F]  # (m, 3), -1 at known corners
    ok_u = np.broadcast_to((cols_u >= 0)[:, None, None, :], (m, 2, 2, 3))
    ok_v = np.broadcast_to((cols_v >= 0)[:, None, None, :], (m, 2, 2, 3))
    cols = np.concatenate(
        [
            np.broadcast_to(c[:, None, None, :], (m, 2, 2, 3))[ok]
            for c, ok in ((cols_u, ok_u), (cols_v, ok_v))
        ]
    )
    rows = np.broadcast_to(row_ids[..., None], (m, 2, 2, 3))
    rows = np.concatenate([rows[ok_u], rows[ok_v]])
    root_area = np.sqrt(weight)

    uv = vertex_uv.copy()
    corners = corners_of(uv)
    energy = energy_of(corners)
    if not np.isfinite(energy):
        raise ParameterizationError("the isometric phase's start map has a face too wide in u")
    for step in range(iterations):
        W, target = slim_weights(jacobians(corners, dx, dy), area_weight)
        # Coefficients (m, a, b, c) on u and on v, scaled by sqrt(area).
        coef_u = W[:, :, 0, None, None] * grads[:, None, :, :] * root_area[:, None, None, None]
        coef_v = W[:, :, 1, None, None] * grads[:, None, :, :] * root_area[:, None, None, None]
        # Known part: the known corners' coordinates and the period shifts.
        known_u = np.where(cols_u >= 0, shift, corners[..., 0])  # (m, 3)
        known_v = np.where(cols_v >= 0, 0.0, corners[..., 1])
        known = np.einsum("mabc,mc->mab", coef_u, known_u) + np.einsum(
            "mabc,mc->mab", coef_v, known_v
        )
        rhs = (target * root_area[:, None, None] - known).ravel()
        A = sp.csr_matrix(
            (np.concatenate([coef_u[ok_u], coef_v[ok_v]]), (rows, cols)), shape=(4 * m, ku + kv)
        )
        normal = (A.T @ A).tocsc()
        solution = _solve(normal, A.T @ rhs)
        proposal = uv.copy()
        proposal[free_u, 0] = solution[:ku]
        proposal[free_v, 1] = solution[ku:]
        direction = corners_of(proposal) - corners
        t = min(1.0, STEP_FRACTION * float(max_steps(corners, direction).min()))
        for _ in range(MAX_HALVINGS):
            trial = corners + t * direction
            figure = energy_of(trial)
            if figure < energy:
                break
            t *= 0.5
        else:
            break
        uv = uv + t * (proposal - uv)
        corners = corners_of(uv)
        gain = (energy - figure) / energy
        energy = figure
        if progress is not None:
            progress(step + 1, iterations, f"isometric {energy:.4g}")
        if gain < MIN_DECREASE:
            break
    if np.any(signed_areas_2d(corners) <= 0):
        raise ParameterizationError("the isometric phase folded a face (a degenerate face?)")
    uv[:, 0] %= 1.0
    return uv, energy
