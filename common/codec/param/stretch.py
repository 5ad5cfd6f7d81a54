"""The stretch-minimizing map: the conformal strip re-spread so all of the surface gets pixels.

The conformal map of section 3.2 preserves angles and pays in area: a limb,
an ear or a wing shrinks exponentially with its length over its girth (on
the shared meshes to e^-43 of its share of the surface), and a geometry image
then samples it with almost no pixels.  This module keeps the paper's domain,
the periodic rectangle [0, 1) x [0, 1] with the two cuts on its first and
last rows, and moves the interior vertices inside it to minimize a stretch
measure (Sander et al.'s L2 geometric stretch, SIGGRAPH 2001, balanced with
the area stretch, :data:`BALANCE`), by the reweighting scheme of Yoshizawa,
Belyaev and Seidel (SMI 2004):

1. Every vertex is a convex combination of its neighbours with Floater's
   mean-value weights of the 3D mesh (positive on any triangulation), the
   boundary loops held where the conformal map put them.  On the strip (the
   universal cover of the cylinder, a convex domain) such a map is a
   bijection (Tutte, and Gortler, Gotsman and Thurston 2006 for periodic
   domains): no triangle can flip, whatever the weights.
2. Each round divides the weights towards every vertex by its stretch to the
   power ``eta``: a region sampled too sparsely pulls less on its neighbours
   and spreads out.  The round is kept when the total stretch falls, else
   ``eta`` is halved and the round is tried again from the best weights.

The period crossings of the conformal map are kept: an edge that crosses the
seam (u = 0 = 1) crosses it the same number of times after the map, so the
cylinder's topology in the strip is unchanged.  Two things are checked on
every round and a round that violates them is refused: no face is flipped or
collapsed (in floating point a convex combination can still collapse a
sliver), and every face stays within half a period in u of its first corner
(the decoder rebuilds faces from vertex coordinates that way, see
:func:`~sgi.codec.param.rectangle.unwrap_faces`).

All lengths are in the input's units (unit-cube units recommended); stretch
is dimensionless, normalized so that 1 is a map with the same area scale
everywhere and no anisotropy.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from sgi.codec.param.cut import face_areas
from sgi.codec.param.layout import signed_areas_2d
from sgi.errors import ParameterizationError

#: The measure minimized blends L2 stretch and area stretch, ``s^(1-b) a^b``
#: (b = this): L2 stretch alone leaves over-sampled slivers unpenalized (a face
#: of the scorpion grew to half the image's width), area alone lets faces turn
#: anisotropic.  Lossless GI-512 d_r, b = 0 / 0.5 / 1, principal-axis cuts:
#: scorpion 6.8e-2 / 8.8e-3 / 5.0e-3, hand 1.4e-3 / 2.3e-4 / 3.2e-4,
#: armadillo 5.3e-4 / 4.5e-4 / 5.2e-4, spot 3.2e-4 / 3.2e-4 / 5.2e-4.
BALANCE = 0.5
#: Rounds of reweighting at most; the shared meshes settle in 5-40.
DEFAULT_ROUNDS = 60
#: Stop when a round lowers the total stretch by less than this factor.
MIN_GAIN = 1e-3
#: A face's corners must stay within this much of a period of its first corner in u.
MAX_FACE_SPAN = 0.49


def l2_stretch(vertices: np.ndarray, faces: np.ndarray, corners: np.ndarray):
    """Per-face L2 stretch of the map from the plane to the surface (Sander et al. 2001).

    ``vertices : (n, 3)``, ``faces : (m, 3)``, ``corners : (m, 3, 2)`` every
    face's image in the plane.  Returns ``(stretch (m,), signed_area (m,))``:
    ``sqrt((Gamma^2 + gamma^2) / 2)`` of the singular values of the affine map
    from a face's image onto the face (surface length per parameter length;
    inf for a flipped or collapsed image), and the images' signed areas.
    """
    p0, p1, p2 = (vertices[faces[:, i]] for i in range(3))
    s, t = corners[..., 0], corners[..., 1]
    signed = signed_areas_2d(corners)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / (2.0 * signed)
        ds = (
            p0 * (t[:, 1] - t[:, 2])[:, None]
            + p1 * (t[:, 2] - t[:, 0])[:, None]
            + p2 * (t[:, 0] - t[:, 1])[:, None]
        ) * inv[:, None]
        dt = (
            p0 * (s[:, 2] - s[:, 1])[:, None]
            + p1 * (s[:, 0] - s[:, 2])[:, None]
            + p2 * (s[:, 1] - s[:, 0])[:, None]
        ) * inv[:, None]
        stretch = np.sqrt(0.5 * (np.einsum("ij,ij->i", ds, ds) + np.einsum("ij,ij->i", dt, dt)))
    return np.where(signed > 0, stretch, np.inf), signed


def total_stretch(vertices: np.ndarray, faces: np.ndarray, corners: np.ndarray) -> float:
    """The map's L2 stretch over the whole surface, 1 at best (inf if any face is flipped).

    ``sqrt(sum_f A_f s_f^2 / sum_f A_f) * sqrt(sum_f a_f / sum_f A_f)`` with
    ``A_f`` the surface and ``a_f`` the parameter areas: scale-free, so a map
    and the same map scaled have the same figure.
    """
    return balanced_stretch(vertices, faces, corners, balance=0.0)


def balanced_stretch(
    vertices: np.ndarray, faces: np.ndarray, corners: np.ndarray, balance: float = BALANCE
) -> float:
    """The measure the map minimizes: :func:`total_stretch` of ``s^(1-b) a^b`` per face.

    ``s`` the face's L2 stretch, ``a = sqrt(A_f / a_f)`` its area stretch, ``b =
    balance``; 1 at best (a similarity everywhere), inf if a face is flipped,
    scale-free.  ``balance=0`` is the plain L2 stretch.
    """
    stretch, signed = l2_stretch(vertices, faces, corners)
    if not np.all(np.isfinite(stretch)):
        return float("inf")
    area = face_areas(vertices, faces)
    total = area.sum()
    measure = stretch ** (1 - balance) * np.sqrt(area / signed) ** balance
    return float(np.sqrt((area * measure**2).sum() / total) * np.sqrt(signed.sum() / total))


def mean_value_weights(vertices: np.ndarray, faces: np.ndarray):
    """Floater's mean-value weights, one per (vertex, neighbour) corner pair.

    Returns ``(rows, cols, weights)`` of length ``6 m``: the weight of
    neighbour ``cols[k]`` in vertex ``rows[k]``'s combination from one face
    (a vertex's weight for a neighbour is the sum over the two faces of the
    edge), ``tan(alpha / 2) / |v_j - v_i|`` with alpha the face's angle at
    ``v_i``.  Positive for every non-degenerate triangle.
    """
    rows, cols, weights = [], [], []
    for k in range(3):
        i, j, h = faces[:, k], faces[:, (k + 1) % 3], faces[:, (k + 2) % 3]
        a, b = vertices[j] - vertices[i], vertices[h] - vertices[i]
        la, lb = np.linalg.norm(a, axis=1), np.linalg.norm(b, axis=1)
        cos = np.clip(np.einsum("ij,ij->i", a, b) / (la * lb), -1.0, 1.0)
        half = np.tan(0.5 * np.arccos(cos))
        rows += [i, i]
        cols += [j, h]
        weights += [half / la, half / lb]
    return np.concatenate(rows), np.concatenate(cols), np.concatenate(weights)


def _period_shifts(faces, vertex_uv, face_uv) -> tuple[np.ndarray, np.ndarray]:
    """Whole periods in u: per (vertex, neighbour) pair as :func:`mean_value_weights` orders
    them ``(6 m,)``, and per corner ``(m, 3)``, that turn vertex coordinates into the strip's."""
    corner = np.round(face_uv[..., 0] - vertex_uv[faces, 0])
    pairs = []
    for k in range(3):
        for other in ((k + 1) % 3, (k + 2) % 3):
            pairs.append(corner[:, other] - corner[:, k])
    return np.concatenate(pairs), corner


def minimize_stretch(
    vertices: np.ndarray,
    faces: np.ndarray,
    loops: tuple[np.ndarray, np.ndarray],
    vertex_uv: np.ndarray,
    face_uv: np.ndarray,
    rounds: int = DEFAULT_ROUNDS,
    eta: float = 1.0,
    progress=None,
) -> tuple[np.ndarray, float]:
    """The stretch-minimizing map of the strip, starting from the conformal one.

    ``vertices : (n, 3)`` and ``faces : (m, 3)`` the cut cylinder,
    ``loops`` its two boundary loops (held fixed), ``vertex_uv : (n, 2)`` and
    ``face_uv : (m, 3, 2)`` the conformal map (u periodic, corners unwrapped).
    Returns ``(vertex_uv (n, 2), stretch)``: the new coordinates, u in [0, 1),
    and the map's :func:`balanced_stretch`.  Raises
    :class:`ParameterizationError` if no round gives a bijective map (which a
    valid mesh should never see).  ``progress(done, total, text)`` per round.
    """
    if rounds < 1 or not 0 < eta <= 1:
        raise ParameterizationError(f"rounds must be >= 1 and eta in (0, 1], not {rounds}, {eta}")
    V, F, uv = vertices, faces, vertex_uv
    n = len(V)
    rows, cols, w = mean_value_weights(V, F)
    shifts, corner_shift = _period_shifts(F, uv, face_uv)
    fixed = np.zeros(n, bool)
    fixed[np.concatenate(loops)] = True
    free = np.flatnonzero(~fixed)
    index = np.full(n, -1)
    index[free] = np.arange(len(free))
    r, c = index[rows], index[cols]
    keep = r >= 0  # equations of the free vertices only
    cols, shifts, r, c, w = cols[keep], shifts[keep], r[keep], c[keep], w[keep]
    to_free = c >= 0
    surface = face_areas(V, F)
    star = np.bincount(F.ravel(), weights=np.repeat(surface, 3), minlength=n)

    def solve(weights: np.ndarray) -> np.ndarray:
        k = len(free)
        matrix = sp.csc_matrix(
            (-weights[to_free], (r[to_free], c[to_free])), shape=(k, k)
        ) + sp.diags(np.bincount(r, weights=weights, minlength=k))
        # sum_j w_ij (x_j + shift_ij - x_i) = 0, the fixed x_j on the right.
        rhs_u = np.bincount(r, weights=weights * shifts, minlength=k)
        rhs_u += np.bincount(r[~to_free], weights=(weights * uv[cols, 0])[~to_free], minlength=k)
        rhs_v = np.bincount(r[~to_free], weights=(weights * uv[cols, 1])[~to_free], minlength=k)
        lu = spla.splu(sp.csc_matrix(matrix))
        out = uv.copy()
        out[free, 0] = lu.solve(rhs_u)
        out[free, 1] = lu.solve(rhs_v)
        return out

    def corners_of(new_uv: np.ndarray) -> np.ndarray:
        corners = new_uv[F].copy()
        corners[..., 0] += corner_shift
        return corners

    def admissible(corners: np.ndarray) -> bool:
        span = np.abs(corners[:, 1:, 0] - corners[:, :1, 0]).max()
        return bool(span < MAX_FACE_SPAN)

    best_uv, best_w, best = None, w, float("inf")
    # The first round reweights the mean-value weights by the conformal map's
    # stretch (a collapsed face counts as the most stretched one).
    face_stretch, parameter_area = l2_stretch(V, F, face_uv)
    finite = np.isfinite(face_stretch)
    if not finite.any():
        face_stretch = np.ones(len(F))
    face_stretch[~finite] = face_stretch[finite].max() if finite.any() else 1.0
    failures = 0
    for step in range(rounds):
        with np.errstate(divide="ignore", invalid="ignore"):
            area_stretch = np.sqrt(surface / parameter_area)
        area_stretch = np.where(np.isfinite(area_stretch), area_stretch, face_stretch)
        measure = face_stretch ** (1 - BALANCE) * area_stretch**BALANCE
        per_vertex = np.sqrt(
            np.bincount(F.ravel(), weights=np.repeat(surface * measure**2, 3), minlength=n) / star
        )
        per_vertex /= np.exp(np.mean(np.log(per_vertex)))
        weights = best_w / per_vertex[cols] ** eta
        weights /= np.median(weights)
        new_uv = solve(weights)
        corners = corners_of(new_uv)
        figure = balanced_stretch(V, F, corners) if admissible(corners) else float("inf")
        if progress is not None:
            progress(step + 1, rounds, f"stretch {figure:.4g}")
        if figure < best:
            gain = best / figure
            best_uv, best_w, best = new_uv, weights, figure
            face_stretch, parameter_area = l2_stretch(V, F, corners)
            eta = min(1.0, 1.5 * eta)
            if gain < 1 + MIN_GAIN:
                break
        else:
            eta /= 2
            failures += 1
            if failures > 6:
                break
    if best_uv is None:
        raise ParameterizationError(
            "the stretch-minimizing map folds even with mean-value weights: "
            "a face of the mesh is degenerate (try --param conformal, or --repair)"
        )
    best_uv[:, 0] %= 1.0
    return best_uv, best
