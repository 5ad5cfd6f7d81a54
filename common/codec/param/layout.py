"""Layout: every face of the flat metric placed in the plane, consistently.

Each face is placed in its own frame from its flat edge lengths; the rigid
motions between neighbouring faces are composed along a spanning tree of the
dual graph by pointer doubling (no Python loop over faces).  On the flat
cylinder the composed motions disagree across the tree's cut only by one
translation T, the period; rotating T onto the x axis gives the strip.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import breadth_first_order

from sgi.codec.param.flow import IntrinsicTriangulation, triangle_angles
from sgi.errors import ParameterizationError


def signed_areas_2d(corners: np.ndarray) -> np.ndarray:
    """``(m,)`` signed areas of 2D triangles ``corners : (m, 3, 2)``."""
    e1 = corners[:, 1] - corners[:, 0]
    e2 = corners[:, 2] - corners[:, 0]
    return 0.5 * (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])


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
