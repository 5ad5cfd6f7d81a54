"""The two cuts that make a closed genus-0 surface a topological cylinder (paper, 3.2).

Each cut removes a small geodesic disk around one end of the model
(:func:`cut_disks`).  The disk's interior vertices are not in the image; the
decoder carries them explicitly (:attr:`CutMesh.removed`), so every input
vertex is reconstructed.  A disk rather than a slit because then each cut
is one loop of ordinary boundary vertices with one target each (slits were
not tried).  The disk is grown until no edge of the remaining surface is a
chord of its boundary (such an edge would have to lie along the straight
cut).  The ends are the extremes of the principal axis (or a geodesically
farthest pair) unless the caller names them (:func:`cut_ends`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components, dijkstra

from sgi.codec import constants
from sgi.errors import ParameterizationError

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


def face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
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
    areas = face_areas(vertices, faces)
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
