"""The flat metric: discrete conformal (Yamabe / Ricci) flow on an intrinsic triangulation.

Vertex scaling ``l_ij = exp((u_i + u_j) / 2) l0_ij`` (Luo 2004), solved by
Newton's method on the convex energy of Springborn, Schroeder and Pinkall
(2008), whose gradient is the curvature error and whose Hessian is the
cotangent Laplacian of the current metric (the Newton form of Jin, Kim, Luo
and Gu 2008).  The triangulation is kept intrinsically Delaunay with Ptolemy
flips (:class:`IntrinsicTriangulation`; Gillespie, Springborn and Crane
2021), without which vertex scaling cannot reach the flat metric on
nefertiti.  The triangle geometry (angles and cotangents from edge lengths)
is here too, since the flow is its main user.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from sgi.codec import constants
from sgi.codec.param.cut import edge_table
from sgi.errors import ParameterizationError
from sgi.progress import Progress

# --------------------------------------------------------------------------- #
# Triangle geometry from edge lengths


def triangle_angles(lengths: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Corner angles and the validity of triangles given by edge lengths.

    ``lengths : (m, 3)``, ``lengths[f, i]`` opposite corner i.  Returns
    ``angles : (m, 3)`` and ``valid : (m,) bool`` (strict triangle
    inequality).  Invalid triangles get the angles (pi, 0, 0) of the
    degenerate triangle, the continuous extension of Bobenko, Pinkall and
    Springborn (2015).  Angles use ``atan2(4A, b^2 + c^2 - a^2)`` with
    Kahan's area formula, accurate for slivers.
    """
    a, b, c = lengths[:, 0], lengths[:, 1], lengths[:, 2]
    s = np.sort(lengths, axis=1)
    z, y, x = s[:, 0], s[:, 1], s[:, 2]  # x >= y >= z
    prod = (x + (y + z)) * (z - (x - y)) * (z + (x - y)) * (x + (y - z))
    valid = (z - (x - y)) > 0
    area4 = np.sqrt(np.where(valid, prod, 0.0))  # = 4A
    angles = np.stack(
        [
            np.arctan2(area4, b * b + c * c - a * a),
            np.arctan2(area4, c * c + a * a - b * b),
            np.arctan2(area4, a * a + b * b - c * c),
        ],
        axis=1,
    )
    if not valid.all():
        bad = ~valid
        longest = np.argmax(lengths[bad], axis=1)
        deg = np.zeros((bad.sum(), 3))
        deg[np.arange(len(longest)), longest] = np.pi
        angles[bad] = deg
    return angles, valid


def _cotangents_from_angles(angles: np.ndarray, valid: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore"):
        cot = np.cos(angles) / np.maximum(np.sin(angles), constants.COT_SINE_FLOOR)
    cot[~valid] = 0.0
    return cot


# --------------------------------------------------------------------------- #
# Discrete conformal (Yamabe / Ricci) flow, Newton's method


@dataclass
class FlowResult:
    """Outcome of :func:`ricci_flow`.

    ``u : (n,)`` log scale factors, ``edge_lengths : (e,)`` the flat metric,
    ``curvature_error`` the max |K_i - K_target_i| (radians) at the end,
    ``history`` that error after each iteration.
    """

    u: np.ndarray
    edge_lengths: np.ndarray
    iterations: int
    curvature_error: float
    converged: bool
    history: list[float] = field(default_factory=list)
    seconds: float = 0.0
    factor_seconds: float = 0.0
    flips: int = 0
    factorizations: int = 0


class IntrinsicTriangulation:
    """A triangulation whose edges carry lengths and can be flipped.

    Discrete conformal equivalence with vertex scaling alone is too rigid
    for meshes with slivers (nefertiti's 177-degree triangles reach the
    triangle inequality long before the flow converges).  Following
    Gillespie, Springborn and Crane (2021, "Discrete conformal equivalence of
    polyhedral surfaces"), the flow keeps the triangulation Delaunay in the
    current metric and flips edges with the Ptolemy formula, which preserves
    the discrete conformal class; in a Delaunay triangulation every triangle
    satisfies the triangle inequality, so the energy is defined for every u.

    Attributes
    ----------
    faces : (m, 3) int64, current faces (the input's after no flip).
    face_edges : (m, 3) int64, edge opposite each corner.
    edge_faces : (e, 2) int64, the faces on either side (-1 on the boundary).
    log_lengths : (e,) float64, the base (u = 0) log edge lengths.
    edge_ends : (e, 2) int64, the edge's two vertices.
    flips : the number of Ptolemy flips done so far.
    blocked : non-Delaunay edges left unflipped because their two faces share
        another edge too.
    """

    def __init__(
        self,
        faces: np.ndarray,
        lengths: np.ndarray | None = None,
        vertices: np.ndarray | None = None,
    ):
        self.faces = faces.copy()
        self.edge_ends, self.face_edges = edge_table(faces)
        if lengths is None:
            lengths = np.linalg.norm(
                vertices[self.edge_ends[:, 0]] - vertices[self.edge_ends[:, 1]], axis=1
            )
        self.log_lengths = np.log(lengths)
        e = len(self.edge_ends)
        self.edge_faces = np.full((e, 2), -1, np.int64)
        flat = self.face_edges.ravel()
        order = np.argsort(flat, kind="stable")
        first = np.ones(len(flat), bool)
        first[1:] = flat[order][1:] != flat[order][:-1]
        self.edge_faces[flat[order][first], 0] = order[first] // 3
        self.edge_faces[flat[order][~first], 1] = order[~first] // 3
        self.flips = 0
        self.blocked = 0

    def scaled_lengths(self, u: np.ndarray) -> np.ndarray:
        """``(e,)``: ``l_ij = exp((u_i + u_j) / 2) l0_ij``."""
        return np.exp(self.log_lengths + 0.5 * (u[self.edge_ends[:, 0]] + u[self.edge_ends[:, 1]]))

    def _delaunay_margin(self, edge: np.ndarray, lengths: np.ndarray) -> np.ndarray:
        """``cos a + cos b`` scaled by the edge: negative iff the edge is not Delaunay.

        Written with squared lengths only, so it is defined even for triangles
        that violate the triangle inequality.
        """
        out = np.zeros(len(edge))
        le = lengths[edge]
        for side in range(2):
            f = self.edge_faces[edge, side]
            i = np.argmax(self.face_edges[f] == edge[:, None], axis=1)
            lb = lengths[self.face_edges[f, (i + 1) % 3]]
            lc = lengths[self.face_edges[f, (i + 2) % 3]]
            out += (lb * lb + lc * lc - le * le) / (lb * lc)
        return out

    def _delaunay_margin_one(self, e: int, lengths: np.ndarray) -> float:
        """:meth:`_delaunay_margin` of one edge, in plain Python (the flip loop's hot path)."""
        le = lengths[e]
        total = 0.0
        for f in self.edge_faces[e].tolist():
            row = self.face_edges[f].tolist()
            i = row.index(e)
            lb, lc = lengths[row[(i + 1) % 3]], lengths[row[(i + 2) % 3]]
            total += (lb * lb + lc * lc - le * le) / (lb * lc)
        return total

    def make_delaunay(self, u: np.ndarray) -> int:
        """Flip (Ptolemy) until every interior edge is Delaunay for the metric u."""
        lengths = self.scaled_lengths(u)
        interior = np.flatnonzero(self.edge_faces[:, 1] >= 0)
        tol = constants.DELAUNAY_FLIP_TOL
        queue = interior[self._delaunay_margin(interior, lengths) < -tol].tolist()
        done = 0
        ef, fe, F, L = self.edge_faces, self.face_edges, self.faces, self.log_lengths
        while queue:
            e = queue.pop()
            f, g = ef[e].tolist()
            if g < 0 or self._delaunay_margin_one(e, lengths) >= -tol:
                continue
            rf, rg = fe[f].tolist(), fe[g].tolist()
            i, j = rf.index(e), rg.index(e)
            a, b, c = F[f, i], F[f, (i + 1) % 3], F[f, (i + 2) % 3]
            d = F[g, j]
            if f == g or a == d or len(set(rf) | set(rg)) < 5:
                # The two faces share more than this edge (a vertex of degree
                # 2 or a self-folded pair): flipping would leave a degenerate
                # cell this data structure does not represent.
                self.blocked += 1
                continue
            e_ca, e_ab = rf[(i + 1) % 3], rf[(i + 2) % 3]
            e_bd, e_dc = rg[(j + 1) % 3], rg[(j + 2) % 3]
            # Ptolemy on the base lengths (the relation is homogeneous, so it
            # holds for the scaled ones too).
            log_new = float(np.logaddexp(L[e_ab] + L[e_dc], L[e_bd] + L[e_ca]) - L[e])
            F[f] = (a, b, d)
            fe[f] = (e_bd, e, e_ab)
            F[g] = (a, d, c)
            fe[g] = (e_dc, e_ca, e)
            ef[e_bd][ef[e_bd] == g] = f
            ef[e_ca][ef[e_ca] == f] = g
            self.edge_ends[e] = (min(a, d), max(a, d))
            L[e] = log_new
            lengths[e] = np.exp(log_new + 0.5 * (u[a] + u[d]))
            queue += [e_ab, e_bd, e_dc, e_ca]
            done += 1
        self.flips += done
        return done


def _hessian(faces: np.ndarray, cot: np.ndarray, n: int) -> sp.csc_matrix:
    """The cotangent stiffness matrix, ``(n, n)``, with its null space pinned."""
    rows, cols, vals = [], [], []
    for i in range(3):
        a, b = faces[:, (i + 1) % 3], faces[:, (i + 2) % 3]
        w = 0.5 * cot[:, i]
        rows += [a, b, a, b]
        cols += [b, a, a, b]
        vals += [-w, -w, w, w]
    hess = sp.coo_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)
    ).tocsc()
    # The Hessian's null space is the constants (a global scale); adding to
    # the (0, 0) entry makes it definite and leaves the solution for a
    # right-hand side orthogonal to the constants unchanged.
    hess[0, 0] += max(1.0, abs(hess[0, 0]))
    return hess


def ricci_flow(
    mesh: IntrinsicTriangulation,
    target_angle_sums: np.ndarray,
    tol: float = constants.RICCI_CURVATURE_TOL,
    max_iterations: int = 100,
    progress: Progress | None = None,
) -> FlowResult:
    """Newton's method for the discrete conformal metric with given angle sums.

    Parameters
    ----------
    mesh : the triangulation with its original metric; it is flipped in
        place and ends Delaunay for the returned metric.
    target_angle_sums : (n,) float64, the wanted sum of corner angles at each
        vertex (2 pi - target Gaussian curvature inside; pi - target geodesic
        curvature on the boundary).  Must satisfy Gauss-Bonnet.
    tol : stop when the largest angle-sum error is at most this (radians).

    The energy (Springborn, Schroeder, Pinkall 2008) is convex; its gradient
    is ``target - angle_sum(u)`` and its Hessian the cotangent stiffness
    matrix of the current metric (weights ``(cot a_ij + cot b_ij) / 2``),
    positive semidefinite with the constants as its null space.  Each Newton
    step is followed by a backtracking line search on the gradient norm.
    """
    progress = progress or Progress.quiet()
    start = time.perf_counter()
    n = len(target_angle_sums)
    u = np.zeros(n)

    def evaluate(u):
        mesh.make_delaunay(u)
        lengths = mesh.scaled_lengths(u)
        angles, valid = triangle_angles(lengths[mesh.face_edges])
        sums = np.bincount(mesh.faces.ravel(), weights=angles.ravel(), minlength=n)
        return target_angle_sums - sums, angles, valid, lengths

    grad, angles, valid, lengths = evaluate(u)
    history = [float(np.abs(grad).max())]
    factor_seconds = 0.0
    iterations = 0
    factorizations = 0
    lu = None
    while history[-1] > tol and iterations < max_iterations:
        iterations += 1
        t0 = time.perf_counter()
        hess = _hessian(mesh.faces, _cotangents_from_angles(angles, valid), n)
        step = None
        if lu is not None:
            # Inexact Newton: conjugate gradients preconditioned by an earlier
            # factorization, which stays good as the metric settles.  The
            # forcing term min(0.1, |g|) keeps the convergence quadratic.
            forcing = min(0.1, float(np.linalg.norm(grad)))
            precond = spla.LinearOperator(hess.shape, matvec=lu.solve, dtype=float)
            step, info = spla.cg(hess, -grad, rtol=forcing, maxiter=10, M=precond)
            if info != 0:
                step = None
        if step is None:
            # COLAMD: SuperLU's MMD_AT_PLUS_A ordering stalls for minutes on
            # nefertiti's Laplacian; COLAMD takes under a second.
            lu = spla.splu(hess, permc_spec="COLAMD")
            factorizations += 1
            step = lu.solve(-grad)
        factor_seconds += time.perf_counter() - t0
        step -= step.mean()
        norm0 = np.linalg.norm(grad)
        t = 1.0
        while True:
            g_new, a_new, v_new, l_new = evaluate(u + t * step)
            if v_new.all() and np.linalg.norm(g_new) < norm0 * (1 - 1e-4 * t):
                break
            t *= 0.5
            if t < 1e-12:
                mesh.make_delaunay(u)
                why = (
                    f"{int((~v_new).sum())} triangles break the triangle inequality, most "
                    "along a cut (a boundary edge cannot be flipped)"
                    if not v_new.all()
                    else "no step decreases it"
                )
                raise ParameterizationError(
                    f"Ricci flow stalled after {iterations} Newton steps at curvature "
                    f"error {history[-1]:.3g}: {why}; try other cut ends or a larger "
                    "--cut-area"
                )
        u = u + t * step
        grad, angles, valid, lengths = g_new, a_new, v_new, l_new
        history.append(float(np.abs(grad).max()))
        progress(
            iterations,
            None,
            f"Newton step {iterations}: curvature error "
            f"{history[-1]:.2e}, step {t:g}, {mesh.flips} flips",
        )
    return FlowResult(
        u=u,
        edge_lengths=lengths,
        iterations=iterations,
        curvature_error=history[-1],
        converged=history[-1] <= tol,
        history=history,
        seconds=time.perf_counter() - start,
        factor_seconds=factor_seconds,
        flips=mesh.flips,
        factorizations=factorizations,
    )
