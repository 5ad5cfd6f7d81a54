"""Error measures of section 4 of the paper, used by every study.

All of them compare two meshes with the same connectivity, vertex by vertex,
in unit-cube units: pass the original's :class:`~common.mesh.Normalization`
so that both meshes are scaled the same way.
"""

from __future__ import annotations

import numpy as np

from .laplacian import stiffness_matrix


def rms_error(reference: np.ndarray, other: np.ndarray) -> float:
    """d_r: root-mean-square vertex distance, ``sqrt(mean_i |v_i - v'_i|^2)``.

    ``reference, other : (n, 3) float64`` in the same units.
    """
    reference, other = np.asarray(reference, float), np.asarray(other, float)
    if reference.shape != other.shape:
        raise ValueError(f"shapes differ: {reference.shape} vs {other.shape}")
    return float(np.sqrt(np.mean(np.sum((reference - other) ** 2, axis=1))))


def cotangent_laplacian_vectors(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """``K v``: the cotangent-Laplacian vector of every vertex, ``(n, 3) float64``.

    ``(K v)_i = 1/2 sum_j (cot a_ij + cot b_ij)(v_i - v_j) = A_i (2 H n)_i``, the
    mean-curvature normal integrated over the vertex's area.
    """
    return stiffness_matrix(vertices, faces) @ vertices


def mean_curvature_error(reference: np.ndarray, other: np.ndarray, faces: np.ndarray) -> float:
    """d_H: RMS difference of the cotangent-Laplacian vectors of both meshes.

    Each mesh's Laplacian is built from its own geometry on the shared
    ``faces : (m, 3) int64``.  We compare ``K v`` (the area-integrated
    mean-curvature normal) rather than the pointwise ``M^{-1} K v``: the
    pointwise one grows like 1 / (edge length) and puts 10 log10(1/d_H) far
    below zero on unit-cube models, while ``K v`` gives the 20-40 dB scale of
    the paper's Table 1 (35.8 dB, i.e. d_H = 2.6e-4, for Bimba).  The
    pointwise vector is :func:`common.laplacian.mean_curvature_normal`.
    """
    a = cotangent_laplacian_vectors(np.asarray(reference, float), faces)
    b = cotangent_laplacian_vectors(np.asarray(other, float), faces)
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
