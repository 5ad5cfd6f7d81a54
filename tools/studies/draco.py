"""The baseline a user would pick instead of SGI: Draco on the decimated original mesh.

For a byte budget, every quantization setting in ``quantization_bits`` is
tried: the mesh is decimated (quadric edge collapse, fast-simplification)
to the most faces whose Draco file (DracoPy, compression level 10) still
fits the budget, found by bisection over the face count; the full mesh is
taken when it fits as is.  Each candidate is decoded and measured against
the original with the connectivity-free surface distance of
:func:`common.metrics.surface_distance`; the one of least point-to-surface
RMS wins.  Decimation and Draco see unit-cube coordinates, so the figures
are in unit-cube units like the rest of the study.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from sgi.codec.metrics import surface_distance
from sgi.errors import CodecError

#: Quantization bits per coordinate tried for each budget (Draco's default is 11 for
#: positions in its tools, 14 in DracoPy).
DEFAULT_QUANTIZATION_BITS = (8, 9, 10, 11, 12, 14, 16)
#: Draco's slowest, smallest setting: the baseline gets its best shot.
COMPRESSION_LEVEL = 10
#: Fewest faces a decimation may go down to (a tetrahedron has 4).
MIN_FACES = 4


@dataclass
class DracoResult:
    """The chosen Draco encoding of a mesh at a byte budget.

    ``vertices : (k, 3)`` and ``faces : (f, 3)`` are the decoded mesh in
    unit-cube units; ``distance`` its :func:`~common.metrics.surface_distance`
    figures against the original; ``tried`` one entry per quantization
    setting (bits, faces kept, bytes, p2s RMS; or why it could not fit).
    """

    data: bytes
    quantization_bits: int
    faces_kept: int
    vertices: np.ndarray
    faces: np.ndarray
    distance: dict
    tried: list[dict] = field(default_factory=list)
    encodes: int = 0


def draco_bytes(vertices: np.ndarray, faces: np.ndarray, bits: int) -> bytes:
    """Draco file of ``(vertices (n, 3) float64, faces (m, 3) int)`` at ``bits`` per coordinate."""
    import DracoPy

    return DracoPy.encode(
        np.ascontiguousarray(vertices, dtype=np.float64),
        np.ascontiguousarray(faces, dtype=np.uint32),
        quantization_bits=int(bits),
        compression_level=COMPRESSION_LEVEL,
    )


def draco_decode(data: bytes) -> tuple[np.ndarray, np.ndarray]:
    """``(vertices (n, 3) float64, faces (m, 3) int64)`` of a Draco file."""
    import DracoPy

    mesh = DracoPy.decode(data)
    return (
        np.asarray(mesh.points, dtype=np.float64).reshape(-1, 3),
        np.asarray(mesh.faces, dtype=np.int64).reshape(-1, 3),
    )


class _Decimator:
    """Decimations of one mesh by face count, each computed once."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        self.vertices, self.faces = vertices, faces
        self._done: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def __call__(self, count: int) -> tuple[np.ndarray, np.ndarray]:
        if count >= len(self.faces):
            return self.vertices, self.faces
        if count not in self._done:
            import fast_simplification

            V, F = fast_simplification.simplify(
                self.vertices, self.faces.astype(np.int32), target_count=int(count)
            )
            self._done[count] = (np.asarray(V, np.float64), np.asarray(F, np.int64))
        return self._done[count]


def encode_to_budget(
    vertices: np.ndarray,
    faces: np.ndarray,
    target_bytes: int,
    rng_seed: int = 0,
    quantization_bits: Sequence[int] = DEFAULT_QUANTIZATION_BITS,
    samples: int = 20000,
    search_samples: int = 5000,
) -> DracoResult:
    """The best Draco file of at most ``target_bytes`` for the mesh (see the module doc).

    Parameters
    ----------
    vertices : (n, 3) float64, unit-cube coordinates of the original.
    faces : (m, 3) int64.
    target_bytes : the budget for the whole Draco file.
    rng_seed : seed of the surface samples (``numpy.random.default_rng``); the
        same seed draws the same points on the original for every candidate.
    samples, search_samples : surface samples per side for the final figures
        and for comparing the candidates.

    Raises
    ------
    CodecError
        When not even the coarsest decimation fits the budget at any setting.
    """
    V = np.asarray(vertices, dtype=np.float64)
    F = np.asarray(faces, dtype=np.int64)
    decimate = _Decimator(V, F)
    tried, encodes, best = [], 0, None
    for bits in quantization_bits:
        # Largest face count whose file fits: bisection (sizes grow with the count).
        lo, hi, fit = MIN_FACES, len(F), None
        data = draco_bytes(V, F, bits)
        encodes += 1
        if len(data) <= target_bytes:
            fit = (len(F), data)
        else:
            while lo <= hi and hi - lo > max(2, len(F) // 2000):
                mid = (lo + hi) // 2
                data = draco_bytes(*decimate(mid), bits)
                encodes += 1
                if len(data) <= target_bytes:
                    fit, lo = (mid, data), mid + 1
                else:
                    hi = mid - 1
        if fit is None:
            tried.append({"bits": int(bits), "error": f"{MIN_FACES} faces exceed the budget"})
            continue
        count, data = fit
        dV, dF = draco_decode(data)
        d = surface_distance(V, F, dV, dF, np.random.default_rng(rng_seed), search_samples)
        tried.append(
            {"bits": int(bits), "faces": len(dF), "bytes": len(data), "p2s_rms": d["p2s_rms"]}
        )
        if best is None or d["p2s_rms"] < best[0]:
            best = (d["p2s_rms"], bits, count, data, dV, dF)
    if best is None:
        raise CodecError(f"no Draco file of the mesh fits {target_bytes} bytes")
    _, bits, count, data, dV, dF = best
    distance = surface_distance(V, F, dV, dF, np.random.default_rng(rng_seed), samples)
    return DracoResult(data, int(bits), len(dF), dV, dF, distance, tried, encodes)
