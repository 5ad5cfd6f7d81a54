"""Geometry images: per-vertex signals resampled onto the periodic rectangle, and back.

The image grid over the rectangle of :mod:`sgi.codec.param`: column j samples
u = j / w (u is periodic, so there is no duplicated last column) and row i
samples v = i / (h - 1), so the first and last rows lie exactly on the two
cuts.  Every pixel lies in some face of the parameterization because the
faces tile [0, 1) x [0, 1]; a face that crosses the periodic seam is drawn
once on each side.

The conventional geometry image of Gu et al. (2002) is the baseline: the
positions quantized to 16 bits per channel with the range in a header
(:class:`GeometryImage`, through :mod:`sgi.codec.quantize`), stored as a
16-bit RGB PNG (:mod:`sgi.codec.png`; Pillow cannot keep 16-bit RGB).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np

from sgi.codec.param import Parameterization
from sgi.codec.png import PNGError, decode_png, encode_png
from sgi.codec.quantize import channel_range, dequantize_values, quantize_values
from sgi.errors import SGIError

#: Candidate (face, pixel) pairs examined at once; bounds the rasterizer's memory.
RASTER_CHUNK = 1 << 22

#: Barycentric slack for pixels on an edge or a cut (relative, in pixels).
COVER_TOLERANCES = (1e-9, 1e-6, 1e-3)


class GeometryImageError(SGIError):
    """A geometry image or its file is malformed or does not fit the mesh."""


# --------------------------------------------------------------------------- #
# Rasterization


@dataclass(frozen=True)
class Raster:
    """Which face covers each pixel, and where in it.

    ``face : (h, w) int64`` indexes the parameterization's faces,
    ``bary : (h, w, 3) float64`` are the barycentric coordinates of the pixel
    centre in that face (summing to 1).
    """

    face: np.ndarray
    bary: np.ndarray

    @property
    def shape(self) -> tuple[int, int]:
        return self.face.shape

    def sample(self, faces: np.ndarray, signal: np.ndarray) -> np.ndarray:
        """Interpolate a per-vertex ``signal : (n,) or (n, c)`` to ``(h, w[, c])``."""
        corners = faces[self.face]  # (h, w, 3)
        values = signal[corners]  # (h, w, 3[, c])
        if values.ndim == 3:
            return np.einsum("hwk,hwk->hw", self.bary, values)
        return np.einsum("hwk,hwkc->hwc", self.bary, values)


def _pixel_coords(face_uv: np.ndarray, w: int, h: int) -> np.ndarray:
    """``(m, 3, 2)`` corners in pixel units: x = u w, y = v (h - 1)."""
    out = np.empty_like(face_uv)
    out[..., 0] = face_uv[..., 0] * w
    out[..., 1] = face_uv[..., 1] * (h - 1)
    return out


def rasterize(face_uv: np.ndarray, width: int, height: int) -> Raster:
    """Find, for every pixel of a ``width x height`` grid, its face and barycentrics.

    ``face_uv : (m, 3, 2)`` per-corner coordinates with u unwrapped per face
    (:func:`sgi.codec.param.unwrap_faces`).  Vectorized over (face, pixel)
    candidate pairs from each face's bounding box, in chunks.  Raises
    :class:`GeometryImageError` if a pixel stays uncovered (the faces do not
    tile the rectangle).
    """
    if width < 2 or height < 2:
        raise GeometryImageError(f"image must be at least 2 x 2, not {width} x {height}")
    w, h = int(width), int(height)
    pts = _pixel_coords(face_uv, w, h)
    m = len(pts)
    # Each face drawn at shifts -w, 0, +w so that the seam wraps.
    shifts = np.array([-w, 0, w], float)
    face_ids = np.repeat(np.arange(m), 3)
    shift = np.tile(shifts, m)
    lo = pts.min(axis=1)[face_ids]
    hi = pts.max(axis=1)[face_ids]
    j0 = np.maximum(np.ceil(lo[:, 0] + shift - 1e-6), 0).astype(np.int64)
    j1 = np.minimum(np.floor(hi[:, 0] + shift + 1e-6), w - 1).astype(np.int64)
    i0 = np.maximum(np.ceil(lo[:, 1] - 1e-6), 0).astype(np.int64)
    i1 = np.minimum(np.floor(hi[:, 1] + 1e-6), h - 1).astype(np.int64)
    nx, ny = j1 - j0 + 1, i1 - i0 + 1
    keep = (nx > 0) & (ny > 0)
    face_ids, shift, j0, i0, nx, ny = (a[keep] for a in (face_ids, shift, j0, i0, nx, ny))
    counts = nx * ny

    best_score = np.full(h * w, -np.inf)
    best_face = np.full(h * w, -1, np.int64)
    best_bary = np.zeros((h * w, 3))
    # Chunk boundaries over candidate pairs.
    ends = np.cumsum(counts)
    starts = ends - counts
    chunk_edges = np.searchsorted(ends, np.arange(0, ends[-1] if len(ends) else 0, RASTER_CHUNK))
    chunk_edges = np.unique(np.concatenate([chunk_edges, [len(counts)]]))
    for a, b in zip(chunk_edges[:-1], chunk_edges[1:], strict=True):
        c = counts[a:b]
        idx = np.repeat(np.arange(a, b), c)
        k = np.arange(c.sum()) - np.repeat(starts[a:b] - starts[a], c)
        jj = j0[idx] + k % nx[idx]
        ii = i0[idx] + k // nx[idx]
        f = face_ids[idx]
        p = pts[f]  # (q, 3, 2)
        x = jj - shift[idx]
        y = ii.astype(float)
        e1 = p[:, 1] - p[:, 0]
        e2 = p[:, 2] - p[:, 0]
        det = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
        dx, dy = x - p[:, 0, 0], y - p[:, 0, 1]
        with np.errstate(divide="ignore", invalid="ignore"):
            b1 = (dx * e2[:, 1] - dy * e2[:, 0]) / det
            b2 = (e1[:, 0] * dy - e1[:, 1] * dx) / det
        b0 = 1.0 - b1 - b2
        bary = np.stack([b0, b1, b2], axis=1)
        score = np.where(det > 0, bary.min(axis=1), -np.inf)
        pix = ii * w + jj
        # Keep, per pixel, the candidate most inside its face.
        order = np.lexsort((score, pix))
        last = np.ones(len(order), bool)
        last[:-1] = pix[order][1:] != pix[order][:-1]
        sel = order[last]
        better = score[sel] > best_score[pix[sel]]
        sel = sel[better]
        best_score[pix[sel]] = score[sel]
        best_face[pix[sel]] = f[sel]
        best_bary[pix[sel]] = bary[sel]
    uncovered = best_score < -COVER_TOLERANCES[-1]
    if uncovered.any():
        raise GeometryImageError(
            f"{int(uncovered.sum())} of {h * w} pixels lie in no face of the parameterization"
        )
    # Pixels on an edge or a cut may be a hair outside: clamp and renormalize.
    best_bary = np.clip(best_bary, 0.0, None)
    best_bary /= best_bary.sum(axis=1, keepdims=True)
    return Raster(best_face.reshape(h, w), best_bary.reshape(h, w, 3))


def resample(param: Parameterization, signal: np.ndarray, width: int, height: int) -> np.ndarray:
    """A per-vertex signal on the cylinder as a ``(height, width[, c])`` image.

    ``signal : (n_cut,) or (n_cut, c)``, indexed like ``param.cut.kept``.
    """
    raster = rasterize(param.face_uv, width, height)
    return raster.sample(param.cut.faces, np.asarray(signal, float))


# --------------------------------------------------------------------------- #
# Image -> mesh


def bilinear_cell(h: int, w: int, uv: np.ndarray) -> tuple[np.ndarray, ...]:
    """The image cell of every point ``uv : (k, 2)`` on an ``h x w`` image, and its weights.

    Returns ``(i0, j0, j1, fx, fy)``: the cell's top row ``i0 (k,)`` (its
    bottom is ``i0 + 1``), left and right columns ``j0, j1 (k,)`` (periodic in
    u: column w-1's right neighbour is 0), and the point's fractions across it
    ``fx, fy (k, 1)`` in [0, 1].  u in [0, 1) maps to columns, v in [0, 1]
    (clipped) to rows 0 .. h-1.
    """
    x = np.mod(uv[:, 0], 1.0) * w
    y = np.clip(uv[:, 1], 0.0, 1.0) * (h - 1)
    j0 = np.floor(x).astype(np.int64)
    i0 = np.minimum(np.floor(y).astype(np.int64), h - 2)
    fx, fy = (x - j0)[:, None], (y - i0)[:, None]
    j0 %= w
    j1 = (j0 + 1) % w
    return i0, j0, j1, fx, fy


def sample_bilinear(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear samples of ``image : (h, w, c)`` at ``uv : (k, 2)``, periodic in u.

    Returns ``(k, c)``.  u in [0, 1) maps to columns (wrapping from w-1 to
    0), v in [0, 1] to rows 0 .. h-1 (:func:`bilinear_cell`).
    """
    h, w = image.shape[:2]
    i0, j0, j1, fx, fy = bilinear_cell(h, w, uv)
    i1 = i0 + 1
    img = image.reshape(h, w, -1)
    out = (
        img[i0, j0] * (1 - fx) * (1 - fy)
        + img[i0, j1] * fx * (1 - fy)
        + img[i1, j0] * (1 - fx) * fy
        + img[i1, j1] * fx * fy
    )
    return out.reshape((len(uv),) + image.shape[2:])


def original_mesh_from_image(
    image: np.ndarray, param: Parameterization, removed_positions: np.ndarray
) -> np.ndarray:
    """Every input vertex, back from a position image: ``(n, 3)``.

    Cylinder vertices are sampled bilinearly at their own (u, v); the
    vertices inside the two cut disks, which are not in the image, come from
    ``removed_positions : (r, 3)``, ordered like ``param.cut.removed``.
    """
    n = len(param.cut.kept) + len(param.cut.removed)
    out = np.empty((n, image.shape[2]))
    out[param.cut.kept] = sample_bilinear(image, param.vertex_uv)
    out[param.cut.removed] = removed_positions
    return out


def grid_faces(width: int, height: int) -> np.ndarray:
    """Faces of the closed grid mesh of a ``height x width`` image, ``(2 w (h-1) + 2 w, 3)``.

    Vertex ``i * w + j`` is pixel (i, j); the seam is welded (column w-1
    joins column 0), and each cut end is capped by a fan around one extra
    vertex: ``h * w`` for row 0, ``h * w + 1`` for row h-1.  Counter-clockwise
    in (u, v), so outward when the parameterization preserves orientation.

    Filled in place, one image row at a time: 48 bytes a pixel (the faces
    themselves, int64) and a few rows of temporaries, where stacking whole
    index planes took about 190 (a 1024 x 1024 decode peaked at 383 MB).
    """
    w, h = int(width), int(height)
    quads = 2 * w * (h - 1)
    out = np.empty((quads + 2 * w, 3), dtype=np.int64)
    j = np.arange(w, dtype=np.int64)
    right = (j + 1) % w
    lower = out[: w * (h - 1)].reshape(h - 1, w, 3)  # (p00, p01, p11) of each quad
    upper = out[w * (h - 1) : quads].reshape(h - 1, w, 3)  # (p00, p11, p10)
    for i in range(h - 1):
        row, below = i * w, (i + 1) * w
        lower[i, :, 0] = row + j
        lower[i, :, 1] = row + right
        lower[i, :, 2] = below + right
        upper[i, :, 0] = row + j
        upper[i, :, 1] = below + right
        upper[i, :, 2] = below + j
    bottom, top = out[quads : quads + w], out[quads + w :]
    bottom[:, 0], bottom[:, 1], bottom[:, 2] = h * w, right, j
    top_row = (h - 1) * w
    top[:, 0], top[:, 1], top[:, 2] = h * w + 1, top_row + j, top_row + right
    return out


def grid_mesh(image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The image's own closed mesh: ``V : (h w + 2, 3)``, ``F`` from :func:`grid_faces`.

    The two cap centres are the means of the first and last rows.
    """
    h, w = image.shape[:2]
    c = image.shape[2] if image.ndim == 3 else 1
    floating = np.issubdtype(image.dtype, np.floating)
    vertices = np.empty((h * w + 2, c), dtype=image.dtype if floating else np.float64)
    vertices[: h * w] = image.reshape(h * w, c)
    vertices[h * w] = image[0].reshape(w, c).mean(axis=0)
    vertices[h * w + 1] = image[-1].reshape(w, c).mean(axis=0)
    return vertices, grid_faces(w, h)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals, ``(n, 3)`` (zero where undefined)."""
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    fn = np.cross(b - a, c - a)
    normals = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(normals, faces[:, k], fn)
    norm = np.linalg.norm(normals, axis=1, keepdims=True)
    return np.divide(normals, norm, out=np.zeros_like(normals), where=norm > 0)


def normal_map(image: np.ndarray) -> np.ndarray:
    """``(h, w, 3) uint8``: the grid mesh's unit normals as RGB, ``(n + 1) / 2 * 255``."""
    h, w = image.shape[:2]
    V, F = grid_mesh(image)
    n = vertex_normals(V, F)[: h * w].reshape(h, w, 3)
    return np.round((n + 1.0) * 127.5).clip(0, 255).astype(np.uint8)


# --------------------------------------------------------------------------- #
# 16-bit geometry image


_HEADER = struct.Struct("<4sBHH6d")
_MAGIC = b"SGIG"
_VERSION = 1
_CHUNK_TYPE = b"sgHd"  # ancillary, private, safe to copy


@dataclass(frozen=True)
class GeometryImage:
    """Positions quantized to 16 bits per channel, with the range in the header.

    ``pixels : (h, w, 3) uint16``; a value q means
    ``lo + q / 65535 * (hi - lo)`` per channel.
    """

    pixels: np.ndarray
    lo: np.ndarray
    hi: np.ndarray

    @classmethod
    def quantize(cls, image: np.ndarray, lo=None, hi=None) -> GeometryImage:
        """``image : (h, w, 3) float64`` -> 16 bits; the range defaults to the image's."""
        low, high = channel_range(image)
        lo = low if lo is None else np.asarray(lo, float)
        hi = high if hi is None else np.asarray(hi, float)
        return cls(quantize_values(image, lo, hi), lo.copy(), hi.copy())

    def quantize_points(self, points: np.ndarray) -> np.ndarray:
        """Points ``(k, 3)`` through the same quantizer (for side information)."""
        return dequantize_values(quantize_values(points, self.lo, self.hi), self.lo, self.hi)

    def positions(self) -> np.ndarray:
        """``(h, w, 3) float64``: the dequantized positions."""
        return dequantize_values(self.pixels, self.lo, self.hi)

    def header(self) -> bytes:
        h, w = self.pixels.shape[:2]
        return _HEADER.pack(_MAGIC, _VERSION, w, h, *self.lo, *self.hi)

    @staticmethod
    def parse_header(data: bytes) -> tuple[int, int, np.ndarray, np.ndarray]:
        """``(w, h, lo, hi)`` from :meth:`header` bytes; raises on anything else."""
        if len(data) != _HEADER.size:
            raise GeometryImageError(
                f"geometry image header is {len(data)} bytes, expected {_HEADER.size}"
            )
        magic, version, w, h, *rng = _HEADER.unpack(data)
        if magic != _MAGIC or version != _VERSION:
            raise GeometryImageError(
                f"not an SGI geometry image header (magic {magic!r}, version {version})"
            )
        return w, h, np.array(rng[:3]), np.array(rng[3:])

    def to_png(self) -> bytes:
        """A 16-bit RGB PNG with the header in a private chunk (:mod:`sgi.codec.png`)."""
        return encode_png(self.pixels, {_CHUNK_TYPE: self.header()})

    @classmethod
    def from_png(cls, data: bytes) -> GeometryImage:
        """Inverse of :meth:`to_png`, whatever filters wrote the rows.

        Raises :class:`GeometryImageError` on a PNG that is corrupt, not
        16-bit RGB, or lacks the header chunk or disagrees with it.
        """
        try:
            pixels, chunks = decode_png(data)
        except PNGError as exc:
            raise GeometryImageError(str(exc)) from None
        if pixels.ndim != 3 or pixels.dtype != np.uint16:
            raise GeometryImageError("geometry image must be 16-bit RGB")
        if _CHUNK_TYPE not in chunks:
            raise GeometryImageError(f"PNG lacks the SGI header chunk {_CHUNK_TYPE!r}")
        w, h, lo, hi = cls.parse_header(chunks[_CHUNK_TYPE])
        if (w, h) != (pixels.shape[1], pixels.shape[0]):
            raise GeometryImageError(
                f"header says {w} x {h}, PNG says {pixels.shape[1]} x {pixels.shape[0]}"
            )
        return cls(pixels, lo, hi)


# --------------------------------------------------------------------------- #
# The baseline GI end to end


@dataclass
class GIResult:
    """A lossless (16-bit) geometry image of a mesh and what it reconstructs."""

    gi: GeometryImage
    positions: np.ndarray  # (h, w, 3) dequantized
    reconstruction: np.ndarray  # (n, 3) every input vertex
    removed_positions: np.ndarray  # (r, 3) quantized side information


def geometry_image(
    param: Parameterization, unit_vertices: np.ndarray, width: int, height: int
) -> GIResult:
    """The conventional 16-bit geometry image of a parameterized mesh.

    ``unit_vertices : (n, 3)`` all input vertices in unit-cube units.  The
    quantizer's range covers the image and the cut-disk vertices, which are
    carried through the same quantizer.
    """
    image = resample(param, unit_vertices[param.cut.kept], width, height)
    removed = unit_vertices[param.cut.removed]
    pts = np.concatenate([image.reshape(-1, 3), removed])
    gi = GeometryImage.quantize(image, pts.min(axis=0), pts.max(axis=0))
    positions = gi.positions()
    removed_q = gi.quantize_points(removed)
    recon = original_mesh_from_image(positions, param, removed_q)
    return GIResult(gi, positions, recon, removed_q)
