"""Conformal parameterization of a closed genus-0 mesh to a periodic rectangle.

The paper, section 3.2 and Figure 3: two cuts make the surface a topological
cylinder M'; discrete Ricci flow gives it a flat metric conformal to the
original one; the flat surface is laid out in the plane and mapped to a
rectangle that is periodic in one direction.

How this module does each step, and why
---------------------------------------
Cuts.  Each cut removes a small geodesic disk around one end of the model
(:func:`cut_disks`).  The disk's interior vertices are not in the image; the
decoder carries them explicitly (:attr:`CutMesh.removed`), so every input
vertex is reconstructed.  A disk rather than a slit because then each cut
is one loop of ordinary boundary vertices with one target each (slits were
not tried).  The disk is grown until no edge of the remaining surface is a
chord of its boundary (such an edge would have to lie along the straight
cut).  The ends are the extremes of the principal axis (or a geodesically
farthest pair) unless the caller names them.

Metric.  Discrete conformal ("Yamabe") flow with vertex scaling,
``l_ij = exp((u_i + u_j) / 2) l0_ij`` (Luo 2004), solved by Newton's method on
the convex energy of Springborn, Schroeder and Pinkall (2008), whose gradient
is the curvature error and whose Hessian is the cotangent Laplacian of the
current metric (the Newton form of Jin, Kim, Luo and Gu 2008).  Vertex
scaling alone cannot reach the flat metric on nefertiti (its 177-degree
triangles break the triangle inequality on the way), so the flow keeps the
triangulation intrinsically Delaunay with Ptolemy flips (Gillespie,
Springborn and Crane 2021, the discrete conformal equivalence of Bobenko,
Pinkall and Springborn 2015): the curvature error is that of this intrinsic
triangulation, and the image of the *input* triangles is the straight-line
map through the flat vertex positions (its flips are counted, and are zero
on the shared meshes).  The target is
the *flat cylinder*: Gaussian curvature 0 at interior vertices and geodesic
curvature 0 at boundary vertices.  This is the uniform flat metric of the
paper pulled back by the log map: the paper's annulus with total geodesic
curvature 2 pi and -2 pi on its two circles is ``exp`` of this cylinder.
Solving for the cylinder directly has two advantages: the targets are fixed
numbers (constant geodesic curvature *per unit length* on a circle would make
the targets depend on u), and the layout is the rectangle itself, with
straight boundaries, so no curved image of a straight edge has to be
approximated.  :func:`canonical_annulus` gives the paper's annulus (Fig. 3c);
:func:`moebius_to_canonical_annulus` is the paper's Moebius step for a
layout whose circles are not concentric (tested, but not needed by this
pipeline, whose annulus is canonical by construction).

Note on the paper's last step: it writes ``psi(z) = |z| + i arg z``; the
conformal map from an annulus to a rectangle is ``log z = log|z| + i arg z``
(``|z|`` is not conformal).  We use ``log``.

Layout.  Each face is placed in its own frame from its flat edge lengths;
the rigid motions between neighbouring faces are composed along a spanning
tree of the dual graph by pointer doubling (no Python loop over faces).  On
the flat cylinder the composed motions disagree across the tree's cut only
by one translation T, the period; rotating T onto the x axis gives the strip.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.sparse.csgraph import breadth_first_order, connected_components, dijkstra

from sgi.codec import constants
from sgi.errors import ParameterizationError
from sgi.progress import Progress

CUT_AXES = ("pca", "x", "y", "z", "geodesic")


# --------------------------------------------------------------------------- #
# Connectivity helpers


def edge_table(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Undirected edges and, per corner, the edge opposite it.

    Returns ``edges : (e, 2) int64`` (sorted pairs, in lexicographic order)
    and ``face_edges : (m, 3) int64`` with ``face_edges[f, i]`` the edge
    joining corners i+1 and i+2 of face f.
    """
    a = faces[:, [1, 2, 0]].ravel()
    b = faces[:, [2, 0, 1]].ravel()
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    n = int(faces.max()) + 1 if faces.size else 1
    keys, inverse = np.unique(lo * n + hi, return_inverse=True)
    edges = np.stack([keys // n, keys % n], axis=1)
    return edges, inverse.reshape(faces.shape)


def boundary_loops(faces: np.ndarray) -> list[np.ndarray]:
    """Boundary loops as ordered vertex arrays, following the faces' orientation."""
    half = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    key = np.sort(half, axis=1)
    _, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    bnd = half[counts[inverse.ravel()] == 1]
    if len(bnd) == 0:
        return []
    succ = dict(zip(bnd[:, 0].tolist(), bnd[:, 1].tolist(), strict=True))
    loops, seen = [], set()
    for start in bnd[:, 0].tolist():
        if start in seen:
            continue
        loop = [start]
        seen.add(start)
        v = succ[start]
        while v != start:
            if v in seen or v not in succ:
                raise ParameterizationError("the cut surface has a non-manifold boundary")
            loop.append(v)
            seen.add(v)
            v = succ[v]
        loops.append(np.array(loop, dtype=np.int64))
    return loops


def _face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)


# --------------------------------------------------------------------------- #
# Cuts


def cut_ends(
    vertices: np.ndarray, axis: str = "pca", faces: np.ndarray | None = None
) -> tuple[int, int]:
    """The two end vertices: the extremes of an axis through the centroid.

    ``axis="geodesic"`` instead takes a pair of (approximately) geodesically
    farthest vertices, by a double sweep of Dijkstra along the edges starting
    from the first principal-axis end; it needs ``faces``.

    ``axis="pca"`` uses the principal axis (largest variance), oriented so
    that the larger coordinate of its largest component is the second end, so
    the choice is reproducible.  ``"x"``, ``"y"``, ``"z"`` use that axis.
    Ties are broken by the lowest vertex index.
    """
    if axis not in CUT_AXES:
        raise ParameterizationError(f"cut axis must be one of {', '.join(CUT_AXES)}, not {axis!r}")
    if axis == "geodesic":
        if faces is None:
            raise ParameterizationError("geodesic cut ends need the faces")
        graph = _edge_graph(vertices, faces)
        start = cut_ends(vertices, "pca")[0]
        a = int(np.argmax(dijkstra(graph, indices=start)))
        b = int(np.argmax(dijkstra(graph, indices=a)))
        return (a, b) if vertices[a] @ np.ones(3) <= vertices[b] @ np.ones(3) else (b, a)
    centred = vertices - vertices.mean(axis=0)
    if axis == "pca":
        _, vecs = np.linalg.eigh(centred.T @ centred)
        direction = vecs[:, -1]
        direction = direction * np.sign(direction[np.argmax(np.abs(direction))])
    else:
        direction = np.eye(3)[CUT_AXES.index(axis) - 1]
    proj = centred @ direction
    return int(np.argmin(proj)), int(np.argmax(proj))


def _edge_graph(vertices: np.ndarray, faces: np.ndarray) -> sp.csr_matrix:
    """Symmetric ``(n, n)`` graph of the edges weighted by their lengths."""
    n = len(vertices)
    edges, _ = edge_table(faces)
    lengths = np.linalg.norm(vertices[edges[:, 0]] - vertices[edges[:, 1]], axis=1)
    graph = sp.coo_matrix((lengths, (edges[:, 0], edges[:, 1])), shape=(n, n)).tocsr()
    return graph + graph.T


@dataclass(frozen=True)
class CutMesh:
    """A closed mesh with a disk removed at each end: a topological cylinder.

    Attributes
    ----------
    kept : (n_cut,) int64, the input index of every vertex of the cylinder.
    faces : (m_cut, 3) int64, the cylinder's faces, indexing ``kept``.
    removed : (r,) int64, input indices of the vertices inside the two disks;
        they are not in the image and are carried explicitly.
    removed_faces : (m - m_cut,) int64, input face indices of the two disks.
    loops : the two boundary loops (cylinder indices), the cut at ``ends[0]``
        first.
    ends : the input indices of the two end vertices.
    cut_area : the fraction of the surface area asked for at each end.
    removed_area : the fraction actually removed at each end.
    """

    kept: np.ndarray
    faces: np.ndarray
    removed: np.ndarray
    removed_faces: np.ndarray
    loops: tuple[np.ndarray, np.ndarray]
    ends: tuple[int, int]
    cut_area: float
    removed_area: tuple[float, float]


def _disk_faces(faces, areas, end, cut_area, graph, star):
    """Faces of the geodesic disk around ``end`` holding ``cut_area`` of the area.

    At least the star of ``end``; shrunk until it is a topological disk.
    """
    dist = dijkstra(graph, indices=end)
    face_dist = dist[faces].max(axis=1)
    order = np.argsort(face_dist, kind="stable")
    cumulative = np.cumsum(areas[order]) / areas.sum()
    count = max(int(np.searchsorted(cumulative, cut_area)) + 1, len(star))
    while count >= len(star):
        # Take whole distance shells so the disk is round.
        radius = face_dist[order[count - 1]]
        chosen = _without_chords(faces, np.flatnonzero(face_dist <= radius))
        if _is_disk(faces[chosen]):
            return chosen
        count = int(np.searchsorted(face_dist[order], radius, side="left"))
    return _without_chords(faces, np.asarray(star))


def _without_chords(faces: np.ndarray, chosen: np.ndarray, max_rounds: int = 100) -> np.ndarray:
    """Grow a disk of faces until no remaining edge is a chord of its boundary.

    An edge of the remaining surface whose two ends lie on the cut but which
    is not a cut edge itself (an "ear" triangle has one) must be straight
    *along* the cut in the flat cylinder, which degenerates or flips the
    faces beside it.  Adding those faces to the disk removes the chord.
    """
    m = len(faces)
    for _ in range(max_rounds):
        in_disk = np.zeros(m, bool)
        in_disk[chosen] = True
        edges, face_edges = edge_table(faces)
        disk_edge_count = np.bincount(face_edges[in_disk].ravel(), minlength=len(edges))
        kept_edge_count = np.bincount(face_edges[~in_disk].ravel(), minlength=len(edges))
        cut_edge = (disk_edge_count == 1) & (kept_edge_count == 1)
        on_cut = np.zeros(faces.max() + 1, bool)
        on_cut[edges[cut_edge].ravel()] = True
        chord = (kept_edge_count == 2) & on_cut[edges[:, 0]] & on_cut[edges[:, 1]]
        if not chord.any():
            return chosen
        add = np.flatnonzero(~in_disk & chord[face_edges].any(axis=1))
        chosen = np.union1d(chosen, add)
    return chosen


def _is_disk(faces: np.ndarray) -> bool:
    if len(faces) == 0:
        return False
    edges, _ = edge_table(faces)
    verts = np.unique(faces)
    chi = len(verts) - len(edges) + len(faces)
    try:
        loops = boundary_loops(faces)
    except ParameterizationError:
        return False
    remap = np.searchsorted(verts, edges)
    graph = sp.coo_matrix(
        (np.ones(len(edges)), (remap[:, 0], remap[:, 1])), shape=(len(verts),) * 2
    )
    ncomp, _ = connected_components(graph, directed=False)
    return chi == 1 and len(loops) == 1 and ncomp == 1


def cut_disks(
    vertices: np.ndarray,
    faces: np.ndarray,
    ends: tuple[int, int] | None = None,
    cut_area: float = constants.DEFAULT_CUT_AREA,
    axis: str = "pca",
) -> CutMesh:
    """Remove a small geodesic disk around each end, leaving a cylinder.

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int64, a closed genus-0 mesh.
    ends : two vertex indices, or None for :func:`cut_ends` along ``axis``.
    cut_area : fraction of the total area to remove at each end (at least
        the one-ring of the end vertex is removed).
    """
    n = len(vertices)
    if ends is None:
        ends = cut_ends(vertices, axis, faces)
    ends = (int(ends[0]), int(ends[1]))
    if not (0 <= ends[0] < n and 0 <= ends[1] < n) or ends[0] == ends[1]:
        raise ParameterizationError(
            f"cut ends must be two different vertex indices in 0..{n - 1}, got {ends}"
        )
    if not 0 <= cut_area < 0.25:
        raise ParameterizationError(f"cut area must be in [0, 0.25), got {cut_area}")
    graph = _edge_graph(vertices, faces)
    areas = _face_areas(vertices, faces)
    incidence = sp.csr_matrix(
        (np.ones(faces.size), (faces.ravel(), np.repeat(np.arange(len(faces)), 3))),
        shape=(n, len(faces)),
    )
    disks = []
    for end in ends:
        star = incidence.indices[incidence.indptr[end] : incidence.indptr[end + 1]]
        disks.append(_disk_faces(faces, areas, end, cut_area, graph, star))
    v0, v1 = np.unique(faces[disks[0]]), np.unique(faces[disks[1]])
    if np.intersect1d(v0, v1).size:
        raise ParameterizationError(
            f"the cuts around vertices {ends[0]} and {ends[1]} touch; choose ends "
            "farther apart or a smaller --cut-area"
        )
    removed_faces = np.concatenate(disks)
    keep_face = np.ones(len(faces), bool)
    keep_face[removed_faces] = False
    cyl = faces[keep_face]
    kept = np.unique(cyl)
    removed = np.setdiff1d(np.arange(n), kept)
    remap = np.full(n, -1, np.int64)
    remap[kept] = np.arange(len(kept))
    cyl = remap[cyl]
    loops = boundary_loops(cyl)
    if len(loops) != 2:
        raise ParameterizationError(
            f"cutting the surface left {len(loops)} boundary loops instead of 2"
        )
    # Order the loops: the cut at ends[0] first.
    if not np.isin(kept[loops[0]], v0).all():
        loops = loops[::-1]
    cyl_edges, _ = edge_table(cyl)
    chi = len(kept) - len(cyl_edges) + len(cyl)
    if chi != 0:
        raise ParameterizationError(
            f"the cut surface has Euler characteristic {chi}, not 0; is the mesh genus 0?"
        )
    total = areas.sum()
    return CutMesh(
        kept=kept,
        faces=cyl,
        removed=removed,
        removed_faces=np.sort(removed_faces),
        loops=(loops[0], loops[1]),
        ends=ends,
        cut_area=float(cut_area),
        removed_area=(float(areas[disks[0]].sum() / total), float(areas[disks[1]].sum() / total)),
    )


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


# --------------------------------------------------------------------------- #
# Layout


def _local_frames(corner_lengths: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """``(m, 3) complex``: each face in its own frame, corner 0 at 0, corner 1 on +x."""
    z = np.zeros(corner_lengths.shape, complex)
    z[:, 1] = corner_lengths[:, 2]
    z[:, 2] = corner_lengths[:, 1] * np.exp(1j * angles[:, 0])
    return z


def _corner_of_edge(face_edges: np.ndarray, f: np.ndarray, e: np.ndarray) -> np.ndarray:
    return np.argmax(face_edges[f] == e[:, None], axis=1)


def layout_faces(
    mesh: IntrinsicTriangulation, edge_lengths: np.ndarray
) -> tuple[np.ndarray, complex]:
    """Place every face in the plane, consistently along a dual spanning tree.

    Returns ``corners : (m, 3) complex`` and the period: neighbours in the
    tree share their edge exactly; across the tree's cut they differ by the
    metric's holonomy, for a flat cylinder one translation.
    """
    faces, fe = mesh.faces, mesh.face_edges
    m = len(faces)
    corner_lengths = edge_lengths[fe]
    angles, _ = triangle_angles(corner_lengths)
    local = _local_frames(corner_lengths, angles)

    interior = np.flatnonzero(mesh.edge_faces[:, 1] >= 0)
    f1, f2 = mesh.edge_faces[interior, 0], mesh.edge_faces[interior, 1]
    dual = sp.coo_matrix((interior + 1.0, (f1, f2)), shape=(m, m)).tocsr()
    _, parent = breadth_first_order(dual + dual.T, 0, directed=False, return_predecessors=True)
    if (parent[1:] < 0).any():
        raise ParameterizationError("the cut surface is not connected")
    parent[0] = 0
    # Which edge joins each face to its parent (any one, if there are two).
    key = np.minimum(f1, f2) * m + np.maximum(f1, f2)
    order = np.argsort(key)
    child = np.arange(1, m)
    par = parent[child]
    ckey = np.minimum(child, par) * m + np.maximum(child, par)
    tree_edge = interior[order[np.searchsorted(key[order], ckey)]]

    # The rigid motion z -> A z + B from each face's frame into its parent's;
    # the shared edge runs (i+1 -> i+2) in the child and (j+2 -> j+1) in the parent.
    i = _corner_of_edge(fe, child, tree_edge)
    j = _corner_of_edge(fe, par, tree_edge)
    qa, qb = local[child, (i + 1) % 3], local[child, (i + 2) % 3]
    pa, pb = local[par, (j + 2) % 3], local[par, (j + 1) % 3]
    rot = (pb - pa) / (qb - qa)
    rot /= np.abs(rot)
    A = np.ones(m, complex)
    B = np.zeros(m, complex)
    A[child] = rot
    B[child] = 0.5 * (pa + pb) - rot * 0.5 * (qa + qb)
    # Pointer doubling: compose each face's motion with its ancestors' up to the root.
    anc = parent.copy()
    while (anc != 0).any():
        A, B = A[anc] * A, A[anc] * B + B[anc]
        anc = anc[anc]
    corners = A[:, None] * local + B[:, None]

    # The period: the mismatch across edges off the tree.
    i1 = _corner_of_edge(fe, f1, interior)
    i2 = _corner_of_edge(fe, f2, interior)
    d = corners[f1, (i1 + 1) % 3] - corners[f2, (i2 + 2) % 3]
    mag = np.abs(d)
    if mag.max() <= 0:
        raise ParameterizationError("the flat layout has no period; the surface is not a cylinder")
    big = mag > 0.5 * mag.max()
    ref = d[np.argmax(mag)]
    aligned = np.where((d[big] * np.conj(ref)).real >= 0, d[big], -d[big])
    return corners, complex(aligned.mean())


# --------------------------------------------------------------------------- #
# Annulus and Moebius (paper Fig. 3b-d)


def canonical_annulus(uv: np.ndarray, modulus: float) -> np.ndarray:
    """``exp`` of the strip: the canonical annulus of Fig. 3c, outer radius 1.

    ``uv : (..., 2)`` with u in [0, 1) periodic and v in [0, 1].  Returns
    complex points; the cut at end 0 is the inner circle of radius
    ``exp(-2 pi modulus)``.
    """
    s, t = uv[..., 0], uv[..., 1]
    return np.exp(2 * np.pi * (modulus * (t - 1.0) + 1j * s))


def moebius_to_canonical_annulus(
    z: np.ndarray, outer: tuple[complex, float], inner: tuple[complex, float]
) -> np.ndarray:
    """The paper's Moebius map taking two nested circles to concentric ones.

    ``outer = (c1, r1)``, ``inner = (c2, r2)``: centres and radii.  Finds the
    points z1, z2 symmetric with respect to both circles, and returns
    ``w(z) = rho (z - z1) / (z - z2)`` with rho chosen so that the outer
    circle becomes the unit circle.
    """
    c1, r1 = outer
    c2, r2 = inner
    # Work in coordinates where both centres lie on the real axis, c1 at 0.
    d = c2 - c1
    dist = abs(d)
    if dist < 1e-15 * r1:
        return (z - c1) / r1
    rot = d / dist
    # Symmetric points x1, x2 on the line: x1 x2 = r1^2, (x1 - dist)(x2 - dist) = r2^2.
    # => x1 + x2 = (r1^2 - r2^2 + dist^2) / dist.
    s = (r1 * r1 - r2 * r2 + dist * dist) / dist
    disc = np.sqrt(s * s - 4 * r1 * r1)
    x1, x2 = (s - disc) / 2, (s + disc) / 2  # x1 inside the inner circle
    z1, z2 = c1 + rot * x1, c1 + rot * x2
    z3 = c1 + r1
    rho = abs(z3 - z2) / abs(z3 - z1)
    return rho * (z - z1) / (z - z2)


# --------------------------------------------------------------------------- #
# The whole parameterization


@dataclass
class Parameterization:
    """A closed mesh mapped conformally onto the periodic rectangle [0,1) x [0,1].

    Attributes
    ----------
    cut : the cylinder and what was removed.
    vertex_uv : (n_cut, 2) float64, u in [0, 1) (periodic, around the model)
        and v in [0, 1] (v = 0 on the cut at ``cut.ends[0]``).
    face_uv : (m_cut, 3, 2) float64, per-corner coordinates without wrapping:
        each face is one piece, u may leave [0, 1) by less than one period.
    modulus : height / period of the flat cylinder, the surface's conformal
        modulus; an image of w x h pixels has square pixels when h / w ==
        modulus.
    flow : the Ricci flow's record.
    seconds : wall time of cutting, flow and layout.
    """

    cut: CutMesh
    vertex_uv: np.ndarray
    face_uv: np.ndarray
    modulus: float
    flow: FlowResult
    seconds: float
    boundary_straightness: float = 0.0

    @property
    def conformal_uv(self) -> np.ndarray:
        """``(m_cut, 3, 2)``: corners in the conformal strip (period 1, height modulus)."""
        out = self.face_uv.copy()
        out[..., 1] *= self.modulus
        return out


def parameterize(
    vertices: np.ndarray,
    faces: np.ndarray,
    ends: tuple[int, int] | None = None,
    cut_area: float = constants.DEFAULT_CUT_AREA,
    axis: str = "pca",
    tol: float = constants.RICCI_CURVATURE_TOL,
    progress: Progress | None = None,
) -> Parameterization:
    """Cut, flatten and map a closed genus-0 mesh to the periodic rectangle.

    ``vertices : (n, 3) float64`` (unit-cube units recommended),
    ``faces : (m, 3) int64``.  Raises :class:`ParameterizationError` if the
    cuts or the flow fail, with the reason.
    """
    start = time.perf_counter()
    cut = cut_disks(vertices, faces, ends, cut_area, axis)
    V = vertices[cut.kept]
    F = cut.faces
    n = len(V)
    intrinsic = IntrinsicTriangulation(F, vertices=V)
    target = np.full(n, 2 * np.pi)
    target[np.concatenate(cut.loops)] = np.pi
    flow = ricci_flow(intrinsic, target, tol=tol, progress=progress)
    if not flow.converged:
        raise ParameterizationError(
            f"Ricci flow did not converge: curvature error {flow.curvature_error:.3g} > {tol:g} "
            f"after {flow.iterations} Newton steps"
        )
    corners, period = layout_faces(intrinsic, flow.edge_lengths)
    P = abs(period)
    corners = corners * (np.conj(period) / P) / P  # period 1 along +x
    Fi = intrinsic.faces
    loop0, loop1 = cut.loops
    vy = np.bincount(Fi.ravel(), weights=corners.imag.ravel(), minlength=n)
    vy /= np.bincount(Fi.ravel(), minlength=n)
    if vy[loop0].mean() > vy[loop1].mean():
        corners = -corners
        vy = -vy
    y0, y1 = vy[loop0].mean(), vy[loop1].mean()
    modulus = float(y1 - y0)
    straightness = float(max(np.ptp(vy[loop0]), np.ptp(vy[loop1])) / modulus)
    # One corner per vertex gives its u (all agree modulo the period); u = 0
    # at the first boundary vertex of cut 0.
    vx = np.empty(n)
    vx[Fi.ravel()] = corners.real.ravel()
    vertex_uv = np.stack([(vx - vx[loop0[0]]) % 1.0, (vy - y0) / modulus], axis=1)
    # Exact boundaries: the flow leaves them straight to ~tol; snap the
    # rounding so rows 0 and h-1 of an image lie on the cuts.
    vertex_uv[loop0, 1] = 0.0
    vertex_uv[loop1, 1] = 1.0
    face_uv = unwrap_faces(vertex_uv, F)
    return Parameterization(
        cut=cut,
        vertex_uv=vertex_uv,
        face_uv=face_uv,
        modulus=modulus,
        flow=flow,
        seconds=time.perf_counter() - start,
        boundary_straightness=straightness,
    )


def unwrap_faces(vertex_uv: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """``(m, 3, 2)``: each face's corners with u unwrapped across the periodic seam.

    Corner 0 keeps its u in [0, 1); the others move by a whole period to be
    within half a period of it.
    """
    uv = vertex_uv[faces].copy()
    du = uv[:, 1:, 0] - uv[:, :1, 0]
    uv[:, 1:, 0] -= np.round(du)
    return uv


# --------------------------------------------------------------------------- #
# Quality


def signed_areas_2d(corners: np.ndarray) -> np.ndarray:
    """``(m,)`` signed areas of 2D triangles ``corners : (m, 3, 2)``."""
    e1 = corners[:, 1] - corners[:, 0]
    e2 = corners[:, 2] - corners[:, 0]
    return 0.5 * (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])


def quasi_conformal_ratios(vertices: np.ndarray, faces: np.ndarray, corners: np.ndarray):
    """Per-face quasi-conformal ratio sigma_max / sigma_min of the affine map 3D -> 2D.

    ``vertices : (n, 3)``, ``faces : (m, 3)``, ``corners : (m, 3, 2)`` the
    image of every face.  Returns ``(m,) float64``, 1 for a similarity, inf
    for a flipped or collapsed image.
    """
    p0, p1, p2 = (vertices[faces[:, i]] for i in range(3))
    e1, e2 = p1 - p0, p2 - p0
    l1 = np.linalg.norm(e1, axis=1)
    x2 = np.einsum("ij,ij->i", e1, e2) / l1
    y2 = np.linalg.norm(np.cross(e1, e2), axis=1) / l1
    z1 = l1 + 0j
    z2 = x2 + 1j * y2
    w = corners[..., 0] + 1j * corners[..., 1]
    w1, w2 = w[:, 1] - w[:, 0], w[:, 2] - w[:, 0]
    # w = a z + b conj(z): solve the 2x2 complex system by Cramer's rule.
    det = z1 * np.conj(z2) - np.conj(z1) * z2
    a = (w1 * np.conj(z2) - np.conj(z1) * w2) / det
    b = (z1 * w2 - w1 * z2) / det
    ma, mb = np.abs(a), np.abs(b)
    with np.errstate(divide="ignore"):
        return np.where(ma > mb, (ma + mb) / np.maximum(ma - mb, 1e-300), np.inf)


def quality(param: Parameterization, vertices: np.ndarray) -> dict:
    """The figures ``sgi param --json`` reports, in the strip's conformal coordinates.

    ``vertices : (n, 3)`` the input vertices the parameterization was built from.
    """
    F = param.cut.faces
    V = vertices[param.cut.kept]
    conf = param.conformal_uv
    signed = signed_areas_2d(conf)
    qc = quasi_conformal_ratios(V, F, conf)
    area3 = _face_areas(V, F)
    area2 = np.abs(signed)
    with np.errstate(divide="ignore"):
        log_ratio = np.log((area2 / area2.sum()) / (area3 / area3.sum()))
    finite = np.isfinite(log_ratio)
    return {
        "vertices": int(len(vertices)),
        "cylinder_vertices": int(len(V)),
        "removed_vertices": int(len(param.cut.removed)),
        "cut_ends": list(param.cut.ends),
        "cut_area": param.cut.cut_area,
        "removed_area": list(param.cut.removed_area),
        "boundary_lengths": [int(len(loop)) for loop in param.cut.loops],
        "flipped_triangles": int((signed <= 0).sum()),
        "quasi_conformal": {
            "mean": float(qc.mean()),
            "max": float(qc.max()),
            "p95": float(np.percentile(qc, 95)),
        },
        "area_log_ratio": {
            "mean": float(log_ratio[finite].mean()),
            "p5": float(np.percentile(log_ratio[finite], 5)),
            "p95": float(np.percentile(log_ratio[finite], 95)),
            "min": float(log_ratio[finite].min()),
        },
        "newton_iterations": param.flow.iterations,
        "ptolemy_flips": param.flow.flips,
        "factorizations": param.flow.factorizations,
        "curvature_error": param.flow.curvature_error,
        "curvature_history": param.flow.history,
        "boundary_straightness": param.boundary_straightness,
        "modulus": param.modulus,
        "aspect_ratio": param.modulus,
        "flow_seconds": param.flow.seconds,
        "factor_seconds": param.flow.factor_seconds,
        "seconds": param.seconds,
    }
