"""A coarse copy of a cut cylinder: its topology, its boundary and a subset of its vertices.

The parameterization of a large mesh is computed on a coarse copy and
carried to the full mesh (:mod:`~sgi.codec.param.coarse`).  That copy must
be a manifold cylinder with the same two boundary loops, or the flow has
another surface to flatten: quadric decimation (fast-simplification) made
nefertiti subdivided to 140k a non-manifold surface of Euler characteristic
2 (two edges in four faces) with zero-area slivers, so this module collapses
edges itself, with the checks that keep the surface what it was.

Each round collapses many edges at once, each ``a -> b`` (a half-edge
collapse: vertex ``a`` goes, ``b`` stays where it is, so the coarse vertices
are input vertices and the coarse surface interpolates the input):

- the candidates are edges with both ends inside (boundary vertices never
  move or go, so the loops are the input's);
- an edge is chosen when it has the least priority (its length, jittered by
  a seeded generator) among all edges within one edge of it, so no face has
  vertices of two chosen edges and the collapses are independent of each
  other (each one's checks, made on the mesh before the round, still hold
  after all of them);
- a chosen edge is collapsed when its ends have exactly the two common
  neighbours of its two faces (the link condition: the surface stays a
  manifold of the same topology) and, in the direction chosen, no face of
  ``a``'s star turns by more than :data:`MAX_NORMAL_TURN` or falls below
  :data:`MIN_QUALITY`.

Lengths are in the input's units; the module keeps no state.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from sgi.codec.param.cut import edge_table
from sgi.errors import ParameterizationError

#: A collapse may turn no face's normal by more than this (cosine of the angle, 40 degrees).
MAX_NORMAL_TURN = float(np.cos(np.radians(40.0)))
#: A collapse may leave no face of shape quality below this
#: (``4 sqrt(3) area / sum of squared edge lengths``: 1 equilateral, 0 collapsed).
MIN_QUALITY = 0.15
#: Rounds at most (each removes a few percent to a fifth of the vertices).
MAX_ROUNDS = 400
#: Passes of the independent-set selection within one round.
SELECTION_PASSES = 3


def face_quality(points: np.ndarray) -> np.ndarray:
    """``(m,)``: ``4 sqrt(3) A / (l_0^2 + l_1^2 + l_2^2)`` of triangles ``points : (m, 3, 3)``."""
    e0 = points[:, 1] - points[:, 0]
    e1 = points[:, 2] - points[:, 1]
    e2 = points[:, 0] - points[:, 2]
    area = 0.5 * np.linalg.norm(np.cross(e0, -e2), axis=1)
    squares = (e0 * e0).sum(1) + (e1 * e1).sum(1) + (e2 * e2).sum(1)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(squares > 0, 4.0 * np.sqrt(3.0) * area / squares, 0.0)


def _select(edges: np.ndarray, priority: np.ndarray, n: int) -> np.ndarray:
    """Indices of edges of least priority within one edge of them (an independent set).

    ``edges : (e, 2)``, ``priority : (e,)`` distinct finite values (inf: not a
    candidate).  Repeated :data:`SELECTION_PASSES` times, every edge within
    one edge of a chosen one left out of the later passes.
    """
    adjacency = sp.csr_matrix(
        (np.ones(2 * len(edges), bool), (edges.ravel(), edges[:, ::-1].ravel())), shape=(n, n)
    )
    chosen = []
    blocked = np.zeros(n, bool)  # vertices within one edge of a chosen edge
    p = priority.copy()
    for _ in range(SELECTION_PASSES):
        p[blocked[edges].any(axis=1)] = np.inf
        if not np.isfinite(p).any():
            break
        # m1: least priority of the edges at each vertex; m2: over its 1-ring too.
        m1 = np.full(n, np.inf)
        np.minimum.at(m1, edges[:, 0], p)
        np.minimum.at(m1, edges[:, 1], p)
        m2 = m1.copy()
        np.minimum.at(m2, edges[:, 0], m1[edges[:, 1]])
        np.minimum.at(m2, edges[:, 1], m1[edges[:, 0]])
        pick = np.flatnonzero(np.isfinite(p) & (p == m2[edges[:, 0]]) & (p == m2[edges[:, 1]]))
        if len(pick) == 0:
            break
        chosen.append(pick)
        near = np.zeros(n, bool)
        near[edges[pick].ravel()] = True
        # Everything within one edge of a chosen edge's vertices.
        blocked |= near | (adjacency @ near.astype(np.int8) > 0)
        p[pick] = np.inf
    return np.concatenate(chosen) if chosen else np.zeros(0, np.int64)


def _collapse_checks(vertices, faces, incidence, removed_vertex, kept_vertex):
    """Per collapse ``removed_vertex[k] -> kept_vertex[k]``: whether its geometry is acceptable,
    and its worst new face quality (the higher the better)."""
    k = len(removed_vertex)
    starts, ends = incidence.indptr[removed_vertex], incidence.indptr[removed_vertex + 1]
    counts = ends - starts
    owner = np.repeat(np.arange(k), counts)
    offsets = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    star = incidence.indices[np.repeat(starts, counts) + offsets]
    old = faces[star]
    keep = ~(old == kept_vertex[owner, None]).any(axis=1)  # faces with both ends go
    new = np.where(old == removed_vertex[owner, None], kept_vertex[owner, None], old)
    p_old, p_new = vertices[old], vertices[new]
    n_old = np.cross(p_old[:, 1] - p_old[:, 0], p_old[:, 2] - p_old[:, 0])
    n_new = np.cross(p_new[:, 1] - p_new[:, 0], p_new[:, 2] - p_new[:, 0])
    norms = np.linalg.norm(n_old, axis=1) * np.linalg.norm(n_new, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        turn = np.where(norms > 0, (n_old * n_new).sum(1) / norms, -1.0)
    quality = face_quality(p_new)
    bad = keep & ((turn < MAX_NORMAL_TURN) | (quality < MIN_QUALITY))
    ok = np.bincount(owner, weights=bad, minlength=k) == 0
    worst = np.full(k, np.inf)
    np.minimum.at(worst, owner[keep], quality[keep])
    return ok, worst


def decimate_cylinder(
    vertices: np.ndarray,
    faces: np.ndarray,
    target_vertices: int,
    rng: np.random.Generator | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """A coarse copy of a mesh, its boundary kept, by independent half-edge collapses.

    ``vertices : (n, 3) float64``, ``faces : (m, 3) int64`` an oriented
    manifold (here the cut cylinder), ``target_vertices`` how many vertices
    to keep at most (fewer collapses are possible when every candidate fails
    its checks; the result then has more).  Returns ``(kept (k,) int64,
    coarse_faces (m_c, 3) int64)``: the input indices of the coarse vertices
    (ascending; every boundary vertex among them) and the coarse faces
    indexing ``kept``, oriented as the input.  The Euler characteristic and
    the boundary loops are the input's; raises :class:`ParameterizationError`
    if a round breaks that (which the checks should prevent).
    """
    rng = np.random.default_rng(0) if rng is None else rng
    n = len(vertices)
    F = np.asarray(faces, np.int64).copy()
    edges, _ = edge_table(F)
    chi0 = n - len(edges) + len(F)
    alive = np.zeros(n, bool)
    alive[F.ravel()] = True
    boundary = _boundary_vertices(F, n)
    for _ in range(MAX_ROUNDS):
        if alive.sum() <= target_vertices:
            break
        edges, face_edges = edge_table(F)
        inside = ~boundary[edges].any(axis=1)
        length = np.linalg.norm(vertices[edges[:, 0]] - vertices[edges[:, 1]], axis=1)
        priority = np.where(inside, length * (1.0 + 0.05 * rng.random(len(edges))), np.inf)
        pick = _select(edges, priority, n)
        if len(pick) == 0:
            break
        # Too many would overshoot the target: the shortest first.
        excess = int(alive.sum()) - target_vertices
        if len(pick) > excess:
            pick = pick[np.argsort(priority[pick])[:excess]]
        a, b = edges[pick, 0], edges[pick, 1]
        # The link condition: exactly two common neighbours (the faces' third corners).
        adjacency = sp.csr_matrix(
            (np.ones(2 * len(edges)), (edges.ravel(), edges[:, ::-1].ravel())), shape=(n, n)
        )
        common = np.asarray(adjacency[a].multiply(adjacency[b]).sum(axis=1)).ravel()
        link_ok = common == 2
        incidence = sp.csr_matrix(
            (np.ones(F.size), (F.ravel(), np.repeat(np.arange(len(F)), 3))), shape=(n, len(F))
        )
        ok_ab, worst_ab = _collapse_checks(vertices, F, incidence, a, b)
        ok_ba, worst_ba = _collapse_checks(vertices, F, incidence, b, a)
        use_ba = ok_ba & (~ok_ab | (worst_ba > worst_ab))
        go = link_ok & (ok_ab | ok_ba)
        if not go.any():
            break
        removed = np.where(use_ba, b, a)[go]
        kept = np.where(use_ba, a, b)[go]
        remap = np.arange(n)
        remap[removed] = kept
        F = remap[F]
        F = F[(F[:, 0] != F[:, 1]) & (F[:, 1] != F[:, 2]) & (F[:, 2] != F[:, 0])]
        alive[removed] = False
    edges, _ = edge_table(F)
    kept = np.flatnonzero(alive)
    chi = len(kept) - len(edges) + len(F)
    uses = np.bincount(edge_table(F)[1].ravel(), minlength=len(edges))
    if chi != chi0 or uses.max() > 2:
        raise ParameterizationError(
            f"decimation changed the surface (Euler characteristic {chi0} -> {chi})"
        )
    index = np.full(n, -1, np.int64)
    index[kept] = np.arange(len(kept))
    return kept, index[F]


def _boundary_vertices(faces: np.ndarray, n: int) -> np.ndarray:
    """``(n,) bool``: vertices on an edge of only one face."""
    edges, face_edges = edge_table(faces)
    uses = np.bincount(face_edges.ravel(), minlength=len(edges))
    out = np.zeros(n, bool)
    out[edges[uses == 1].ravel()] = True
    return out
