"""The cotangent Laplace-Beltrami operator of a triangle mesh.

Discretization (the paper, section 3.1, after Vallet & Levy 2008)
-----------------------------------------------------------------
The paper writes the symmetric operator

    Delta_ij = (cot a_ij + cot b_ij) / sqrt(A_i A_j),   Delta_ii = -sum_j Delta_ij,

which is ``-D^{-1/2} K D^{-1/2}`` for the finite-element stiffness matrix

    K_ij = -(cot a_ij + cot b_ij) / 2,   K_ii = -sum_{j != i} K_ij

and the lumped mass matrix ``D = diag(A_i)``.  Its eigenvectors ``y`` are
Euclidean-orthonormal; ``H = D^{-1/2} y`` solves the generalized problem
``K H = lambda M H`` with ``H^T M H = I``, which is the form we solve (sparse,
no square roots in the matrix, and the mass inner product is explicit).

The mass matrix is lumped, with one third of every incident triangle's area
per vertex ("barycentric").  We prefer it to the circumcentric Voronoi areas
of the DEC derivation because those turn negative around obtuse triangles,
and M must be positive definite for the generalized problem to be well posed.
The "mixed Voronoi" areas of Meyer et al. (2003) fix that and are offered as
``mass="voronoi"``; on spot the first 300 eigenvalues of the two differ by
0.24 % (median) and 1.0 % at most, and barycentric is the cheaper and simpler
default.

Near-degenerate triangles: ``cot = (u . v) / |u x v|`` with ``|u x v|``
floored at ``COT_SINE_FLOOR * |u| |v|``, so a 1.2-degree sliver (nefertiti)
gives cot = 48, and even a collapsed one gives a large finite weight, never
inf or NaN.  Negative weights across edges opposite obtuse angles are kept:
they are what makes the operator converge to the smooth one.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from sgi.codec import constants

MASS_KINDS = ("barycentric", "voronoi")


def cotangents(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Cotangent of every corner angle.

    Returns ``C : (m, 3) float64`` where ``C[f, i]`` is the cotangent of the
    angle at corner i of face f, which faces the edge (i+1, i+2).
    """
    cot = np.empty(faces.shape, dtype=np.float64)
    for i in range(3):
        p = vertices[faces[:, i]]
        u = vertices[faces[:, (i + 1) % 3]] - p
        v = vertices[faces[:, (i + 2) % 3]] - p
        dot = np.einsum("ij,ij->i", u, v)
        sine = np.linalg.norm(np.cross(u, v), axis=1)
        floor = constants.COT_SINE_FLOOR * np.linalg.norm(u, axis=1) * np.linalg.norm(v, axis=1)
        cot[:, i] = dot / np.maximum(sine, np.maximum(floor, np.finfo(float).tiny))
    return cot


def stiffness_matrix(vertices: np.ndarray, faces: np.ndarray) -> sp.csr_matrix:
    """Cotangent stiffness ``K : (n, n)``, symmetric positive semidefinite.

    ``x^T K x`` is the Dirichlet energy of the piecewise-linear function x;
    constants are its null space.
    """
    n = len(vertices)
    cot = cotangents(vertices, faces)
    rows, cols, vals = [], [], []
    for i in range(3):
        a, b = faces[:, (i + 1) % 3], faces[:, (i + 2) % 3]
        w = -0.5 * cot[:, i]
        rows += [a, b]
        cols += [b, a]
        vals += [w, w]
    off = sp.coo_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)
    ).tocsr()
    return (sp.diags(-np.asarray(off.sum(axis=1)).ravel()) + off).tocsr()


def vertex_areas(vertices: np.ndarray, faces: np.ndarray, kind: str = "barycentric") -> np.ndarray:
    """Lumped mass per vertex, ``(n,) float64``, all positive on a valid mesh.

    ``kind="barycentric"``: a third of each incident triangle.
    ``kind="voronoi"``: mixed Voronoi areas (Meyer et al. 2003): circumcentric
    Voronoi cells in non-obtuse triangles, half / quarter of the area at the
    obtuse / other corners of obtuse ones.
    """
    if kind not in MASS_KINDS:
        raise ValueError(f"mass kind must be one of {MASS_KINDS}, not {kind!r}")
    n = len(vertices)
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    if kind == "barycentric":
        share = np.repeat(area[:, None] / 3.0, 3, axis=1)
    else:
        cot = cotangents(vertices, faces)
        sq = np.stack(
            [
                np.sum((c - b) ** 2, axis=1),  # edge opposite corner 0
                np.sum((a - c) ** 2, axis=1),
                np.sum((b - a) ** 2, axis=1),
            ],
            axis=1,
        )
        # Voronoi share of corner i: (|e_{i+1}|^2 cot_{i+1} + |e_{i+2}|^2 cot_{i+2}) / 8,
        # where e_j is the edge opposite corner j.
        share = np.empty_like(cot)
        for i in range(3):
            j, k = (i + 1) % 3, (i + 2) % 3
            share[:, i] = (sq[:, j] * cot[:, j] + sq[:, k] * cot[:, k]) / 8.0
        obtuse = cot < 0
        any_obtuse = obtuse.any(axis=1)
        share[any_obtuse] = np.where(
            obtuse[any_obtuse], area[any_obtuse, None] / 2, area[any_obtuse, None] / 4
        )
    return np.bincount(faces.ravel(), weights=share.ravel(), minlength=n)


def mass_matrix(
    vertices: np.ndarray, faces: np.ndarray, kind: str = "barycentric"
) -> sp.dia_matrix:
    """Diagonal lumped mass matrix ``M : (n, n)``."""
    return sp.diags(vertex_areas(vertices, faces, kind))


def mean_curvature_normal(
    vertices: np.ndarray, faces: np.ndarray, kind: str = "barycentric"
) -> np.ndarray:
    """``Delta v = M^{-1} K v``, ``(n, 3) float64``: the mean-curvature normal 2Hn.

    With K as above this is ``(1 / 2A_i) sum_j (cot a + cot b)(v_i - v_j)``,
    which converges to ``2 H n`` (H the mean curvature, n the outward normal).
    It is the quantity the paper's d_H compares (section 4).
    """
    K = stiffness_matrix(vertices, faces)
    return (K @ vertices) / vertex_areas(vertices, faces, kind)[:, None]
