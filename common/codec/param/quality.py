"""How conformal, and how area-preserving, a parameterization is.

The figures ``sgi param --json`` reports: flipped triangles, the
quasi-conformal ratio of every face's affine map (1 for a similarity), the
log of the area ratio, and the flow's own record.
"""

from __future__ import annotations

import numpy as np

from sgi.codec.param.cut import face_areas
from sgi.codec.param.layout import signed_areas_2d
from sgi.codec.param.rectangle import Parameterization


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
    area3 = face_areas(V, F)
    area2 = np.abs(signed)
    with np.errstate(divide="ignore"):
        log_ratio = np.log((area2 / area2.sum()) / (area3 / area3.sum()))
    finite = np.isfinite(log_ratio)
    return {
        "map": param.map,
        "stretch": param.stretch,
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
