"""Encoding a mesh to an ``.sgi`` file and back: layers, JPEG 2000, container.

The flow (one way): mesh -> harmonics and parameterization -> layer images
(:mod:`common.layers`) -> one rate-controlled JPEG 2000 codestream per layer
(:func:`sgi.codec.jp2k.encode_lossy`) -> the container (:mod:`common.container`).
The conventional geometry image is the one-layer case (``kind="gi"``).

Budget.  Bits per pixel are the bits of all layer codestreams divided by the
pixel count of the highest-resolution layer (the paper's Table 1: 65,536
pixels for both GI 256 x 256 and SGI 128/128/256), so GI and SGI at the same
bpp get the same bytes.  The decoder's side information (connectivity,
per-vertex image coordinates, cut-disk values) is reported separately: the
paper does not count it either.

Split.  How the budget is shared between the layers is chosen to minimize
d_H (the paper's measure of visual quality): every layer is encoded once at
each multiple of ``1 / split_steps`` of the budget, and every combination
adding up to the whole budget (the first layer never empty, the others
possibly dropped) is decoded and measured; the least d_H wins.  Layers are
coded independently, so this costs ``~ l * split_steps`` encodes, not one
per combination.

What the header holds (format version 1 of :mod:`common.container`):
``kind``, ``mesh`` (vertex and face counts, content hash, the normalization
``center`` and ``scale``), ``param`` (cylinder and cut-disk vertex counts,
modulus, cut ends), ``spectrum`` (tolerances, m_i, mass kind), ``tile_size``,
``budget``, ``split`` and one entry per layer (``width``, ``height``, the
per-channel ``min`` / ``max``, codestream ``bytes`` and ``target_bytes``,
``psnr_db``; ``bytes`` 0 means the layer was not sent).  Sections:
``faces`` (int32), ``removed`` (int32 cut-disk vertex indices, ascending;
the cylinder's vertices are the others, ascending), ``vertex_uv`` (uint32
per cylinder vertex: u * 2**32 mod 2**32 and v * (2**32 - 1)), ``removed_values``
(uint16 ``(l, r, 3)``, each layer's quantizer) and ``layer1`` ... ``layerl``.

Grid-only files (format version 2, header ``"grid_only": true``) carry only
the header and the layer codestreams: no ``faces``, ``removed``,
``vertex_uv`` or ``removed_values``, which are most of a small model's file
(46 of spot's 53 kB).  They decode to the closed grid mesh of the composed
top-resolution image (:func:`common.geometry_image.grid_mesh`: two triangles
per pixel quad, the periodic u seam welded, each end capped by a fan around
the mean of its row), not to the input's vertices.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from sgi.codec import jp2k
from sgi.codec.constants import JP2K_DEFAULT_TILE_SIZE, JP2K_RATE_TOLERANCE
from sgi.codec.container import GRID_ONLY_VERSION, Container, header_get, pack_array, unpack_array
from sgi.codec.geometry_image import grid_mesh, sample_bilinear
from sgi.codec.layers import (
    QuantizedLayer,
    closed_loop_layer_images,
    compose,
    eigenfunction_counts,
    layer_vertex_signals,
    quantize_layers,
)
from sgi.codec.mesh import Mesh, Normalization
from sgi.codec.metrics import compare, mean_curvature_error, rms_error, surface_distance
from sgi.codec.param import Parameterization
from sgi.codec.quantize import dequantize
from sgi.codec.spectrum import HarmonicBasis
from sgi.errors import CodecError, ContainerError

KINDS = ("sgi", "gi")
#: Default number of budget shares the split search tries per layer.
DEFAULT_SPLIT_STEPS = 8
#: What the split search minimizes (:func:`split_objective`).  "d_H": the
#: integrated mean-curvature error (the default, as in the paper's section 5);
#: "d_r": RMS vertex error; "p2s": connectivity-free point-to-surface RMS;
#: "normal": RMS normal angle at closest points.  The default stays d_H until a
#: validation supports another (``python -m bench.quality``, issue 13).
OBJECTIVES = ("d_H", "d_r", "p2s", "normal")
DEFAULT_OBJECTIVE = "d_H"
#: Samples a side for the sampled objectives in the split search (seeded 0, so
#: every candidate is measured at the same points of the original).
OBJECTIVE_SAMPLES = 5000
#: Image coordinates are 32-bit fixed point: 16 bits moved armadillo's vertices in its
#: thin limbs (squeezed into a few pixels) far enough to fold triangles (lossless GI
#: 512: d_H 3.7e7 with 16-bit uv, 3.19e-3 with 32-bit or exact uv, 3.25e-3 float32).
_U_SCALE, _V_SCALE = 1 << 32, (1 << 32) - 1
#: Decoding refuses a header that declares more vertices than this (the shared
#: meshes have at most 35k; the decode holds about 150 bytes a vertex).
MAX_MESH_VERTICES = 1 << 21
#: A layer's width and height at most: what ``sgi encode --res`` accepts.
MAX_LAYER_SIDE = 8192


def quantize_uv(vertex_uv: np.ndarray) -> np.ndarray:
    """``(k, 2) float64`` image coordinates to ``(k, 2) uint32`` (u periodic)."""
    u = np.rint(np.mod(vertex_uv[:, 0], 1.0) * _U_SCALE).astype(np.int64) % _U_SCALE
    v = np.rint(np.clip(vertex_uv[:, 1], 0.0, 1.0) * _V_SCALE).astype(np.int64)
    return np.stack([u, v], axis=1).astype(np.uint32)


def dequantize_uv(quantized: np.ndarray) -> np.ndarray:
    """Inverse of :func:`quantize_uv`: ``(k, 2) float64`` with u in [0, 1), v in [0, 1]."""
    q = np.asarray(quantized, dtype=np.float64)
    return np.stack([q[:, 0] / _U_SCALE, q[:, 1] / _V_SCALE], axis=1)


@dataclass(frozen=True)
class Layout:
    """What the decoder needs besides the layers to rebuild every input vertex.

    ``faces : (f, 3) int64`` the input connectivity; ``removed : (r,) int64``
    the cut-disk vertices (ascending); ``kept : (n - r,) int64`` the others
    (ascending); ``vertex_uv : (n - r, 2) float64`` their image coordinates
    after 32-bit fixed-point quantization.
    """

    n_vertices: int
    faces: np.ndarray
    removed: np.ndarray
    kept: np.ndarray
    vertex_uv: np.ndarray

    @classmethod
    def of(cls, mesh: Mesh, param: Parameterization) -> Layout:
        return cls(
            mesh.n_vertices,
            mesh.faces,
            param.cut.removed,
            param.cut.kept,
            dequantize_uv(quantize_uv(param.vertex_uv)),
        )


def reconstruct_vertices(
    layout: Layout, images: Sequence[np.ndarray | None], removed_values: Sequence[np.ndarray]
) -> tuple[np.ndarray, np.ndarray]:
    """Every input vertex from the decoded layers, and the composed image.

    ``images`` are the dequantized layers ``(h_i, w_i, 3)`` (None: absent),
    ``removed_values`` each layer's ``(r, 3)`` cut-disk values.  The present
    layers are upsampled to the highest present one and added (Fig. 8), the
    cylinder's vertices sampled in the sum at their (u, v), the cut-disk
    ones are the sum of their present layers' values.  Returns
    ``(vertices (n, 3), image (h, w, 3))`` in unit-cube units.
    """
    image = compose(images)
    removed = sum(r for r, im in zip(removed_values, images, strict=True) if im is not None)
    n = layout.n_vertices
    out = np.empty((n, 3))
    out[layout.kept] = sample_bilinear(image, layout.vertex_uv)
    out[layout.removed] = removed
    return out, image


# --------------------------------------------------------------------------- #
# Preparing the layers


@dataclass
class PreparedModel:
    """A mesh's layers, quantized and ready to code.

    ``counts`` are m_1..m_{l-1} (empty for a GI), ``quantized`` one
    :class:`~common.layers.QuantizedLayer` per layer.
    """

    kind: str
    mesh: Mesh
    param: Parameterization
    layout: Layout
    tolerances: list[float]
    counts: list[int]
    resolutions: list[tuple[int, int]]
    quantized: list[QuantizedLayer]
    mass: str = "barycentric"

    @property
    def top_pixels(self) -> int:
        """Pixel count of the highest-resolution layer (the bpp denominator)."""
        return max(w * h for w, h in self.resolutions)

    def lossless_reconstruction(self) -> np.ndarray:
        """``(n, 3)``: all layers at 16 bits, no JPEG 2000 loss."""
        vertices, _ = reconstruct_vertices(
            self.layout,
            [q.image() for q in self.quantized],
            [q.removed_values() for q in self.quantized],
        )
        return vertices


def prepare_model(
    mesh: Mesh,
    param: Parameterization,
    resolutions: Sequence[tuple[int, int]],
    basis: HarmonicBasis | None = None,
    tolerances: Sequence[float] = (),
    mass: str = "barycentric",
) -> PreparedModel:
    """Layers of ``mesh`` by the tolerance rule (``basis`` given) or its GI (no basis).

    ``resolutions`` one ``(width, height)`` per layer: ``len(tolerances) + 1``
    of them for an SGI, one for a GI.
    """
    V = mesh.unit_vertices
    tolerances = [float(e) for e in tolerances]
    if basis is None:
        if tolerances:
            raise CodecError("tolerances need the harmonic basis")
        kind, counts = "gi", []
    else:
        kind, counts = "sgi", eigenfunction_counts(basis, V, tolerances)
    if len(resolutions) != len(counts) + 1:
        raise CodecError(
            f"{len(counts) + 1} layers need {len(counts) + 1} resolutions, got {len(resolutions)}"
        )
    resolutions = [(int(w), int(h)) for w, h in resolutions]
    signals = layer_vertex_signals(V, basis, counts)
    # Closed loop: each layer is the displacement from the upsampled layers
    # below it, so decoding 1..i gives M_i on layer i's grid.  Measured on
    # spot (3 layers 128/128/256 against open-loop layers): d_H 3.91e-3
    # against 4.31e-3 at 0.55 bpp, 2.76e-3 against 3.59e-3 at 1 bpp.
    images = closed_loop_layer_images(param, signals, resolutions)
    quantized = quantize_layers(param, signals, images)
    return PreparedModel(
        kind, mesh, param, Layout.of(mesh, param), tolerances, counts, resolutions, quantized, mass
    )


# --------------------------------------------------------------------------- #
# Rate control and the split search


@dataclass
class SplitSearch:
    """The split search's record: each tried split and what it decoded to."""

    steps: int
    objective: str = DEFAULT_OBJECTIVE
    tried: list[dict] = field(default_factory=list)
    failed: list[dict] = field(default_factory=list)
    encodes: int = 0


@dataclass
class EncodedModel:
    """The chosen encoding: per-layer codestreams (None: not sent) and figures."""

    prepared: PreparedModel
    target_bytes: int
    tile_size: int | None
    split: list[float]
    encodings: list[jp2k.LossyEncoding | None]
    vertices: np.ndarray  # (n, 3) unit-cube reconstruction the decoder will produce
    search: SplitSearch

    @property
    def layer_bytes(self) -> int:
        return sum(len(e.codestream) for e in self.encodings if e is not None)

    @property
    def bpp(self) -> float:
        return 8.0 * self.layer_bytes / self.prepared.top_pixels


def budget_bytes(
    prepared: PreparedModel, bpp: float | None = None, nbytes: int | None = None
) -> int:
    """The layers' byte budget from bits per pixel (of the top layer) or given directly."""
    if (bpp is None) == (nbytes is None):
        raise CodecError("give the budget as bits per pixel or as bytes, not both or neither")
    if nbytes is not None:
        if int(nbytes) < 1:
            raise CodecError(f"byte budget must be positive, got {nbytes}")
        return int(nbytes)
    if not (math.isfinite(bpp) and bpp > 0):
        raise CodecError(f"bits per pixel must be positive and finite, got {bpp}")
    return int(round(bpp * prepared.top_pixels / 8.0))


def _splits(layers: int, steps: int) -> list[tuple[int, ...]]:
    """Every way of sharing ``steps`` units between the layers, the first getting >= 1."""
    if layers == 1:
        return [(steps,)]
    out = []
    for cut in itertools.combinations_with_replacement(range(steps + 1), layers - 1):
        parts = np.diff((0, *cut, steps))
        if parts[0] >= 1:
            out.append(tuple(int(p) for p in parts))
    return out


def split_objective(
    objective: str, reference: np.ndarray, vertices: np.ndarray, faces: np.ndarray
) -> float:
    """The figure the split search minimizes (unit-cube units; lower is better).

    ``reference, vertices : (n, 3) float64`` on the shared ``faces``; ``objective``
    one of :data:`OBJECTIVES`: d_H (integrated), d_r, the point-to-surface RMS or
    the RMS normal angle in radians of :func:`sgi.codec.metrics.surface_distance`
    (``OBJECTIVE_SAMPLES`` a side, seed 0).
    """
    if objective == "d_H":
        return mean_curvature_error(reference, vertices, faces)
    if objective == "d_r":
        return rms_error(reference, vertices)
    if objective in ("p2s", "normal"):
        distance = surface_distance(
            reference, faces, vertices, faces, np.random.default_rng(0), OBJECTIVE_SAMPLES
        )
        return distance["p2s_rms" if objective == "p2s" else "normal_rms"]
    raise CodecError(f"objective must be one of {OBJECTIVES}, not {objective!r}")


def encode_model(
    prepared: PreparedModel,
    target_bytes: int,
    tile_size: int | None = JP2K_DEFAULT_TILE_SIZE,
    split: Sequence[float] | None = None,
    split_steps: int = DEFAULT_SPLIT_STEPS,
    progress=None,
    layer_fractions: Sequence[float] = (1.0,),
    objective: str = DEFAULT_OBJECTIVE,
) -> EncodedModel:
    """Code every layer to its share of ``target_bytes`` and pick the split of least ``objective``.

    ``objective`` one of :data:`OBJECTIVES` (:func:`split_objective`); ties go
    to the smaller d_r.

    ``layer_fractions`` gives every layer's codestream JPEG 2000 quality layers
    (cumulative byte shares, see :func:`sgi.codec.jp2k.encode_lossy`), each coded
    as one tile-part per tile when there are several, so that
    the Table 1 study (:func:`sgi.tools.studies.table1.protection_groups`) can protect them apart.

    ``split`` fixes the shares (fractions adding up to 1; 0 drops a layer);
    otherwise :func:`_splits` of ``split_steps`` are searched.  Every encode
    is rate-checked and PSNR-checked by :func:`sgi.codec.jp2k.encode_lossy`;
    the total is checked again here.  Raises :class:`CodecError` when no
    split can be coded.
    """
    n_layers = len(prepared.quantized)
    if split is not None:
        shares = np.asarray(split, dtype=np.float64)
        if shares.shape != (n_layers,) or np.any(shares < 0) or shares[0] <= 0:
            raise CodecError(
                f"split needs {n_layers} shares >= 0, the first > 0; got {list(split)}"
            )
        if not np.isclose(shares.sum(), 1.0, atol=1e-6):
            raise CodecError(f"split shares must add up to 1, got {shares.sum():g}")
        candidates = [tuple(shares)]
        steps = 0
    else:
        if split_steps < 1:
            raise CodecError(f"split steps must be >= 1, got {split_steps}")
        steps = split_steps
        candidates = [tuple(p / steps for p in parts) for parts in _splits(n_layers, steps)]
    if objective not in OBJECTIVES:
        raise CodecError(f"objective must be one of {OBJECTIVES}, not {objective!r}")
    search = SplitSearch(steps, objective)
    V = prepared.mesh.unit_vertices
    faces = prepared.mesh.faces
    cache: dict[tuple[int, float], jp2k.LossyEncoding | str] = {}

    def encoding(k: int, share: float):
        key = (k, round(share, 9))
        if key not in cache:
            layer = prepared.quantized[k]
            target = int(round(share * target_bytes))
            # A layer that fits in one tile is one tile (OpenJPEG refuses a tile
            # larger than the image), e.g. the 128-pixel layers with 256 tiles.
            tile = (
                None if tile_size is None or tile_size >= max(layer.pixels.shape[:2]) else tile_size
            )
            try:
                cache[key] = jp2k.encode_lossy(
                    layer.pixels,
                    target,
                    tile,
                    layer_fractions=layer_fractions,
                    layer_tile_parts=len(layer_fractions) > 1,
                )
                search.encodes += 1
            except CodecError as exc:
                cache[key] = str(exc)
            if progress is not None:
                progress(len(cache), None, f"layer {k + 1} at {target} bytes")
        return cache[key]

    best = None
    for shares in candidates:
        encs, reason = [], None
        for k, share in enumerate(shares):
            if share == 0:
                encs.append(None)
                continue
            e = encoding(k, share)
            if isinstance(e, str):
                reason = f"layer {k + 1}: {e}"
                break
            encs.append(e)
        if reason is not None:
            search.failed.append({"split": list(shares), "reason": reason})
            continue
        vertices = _decoded_vertices(prepared, encs)
        d_h = mean_curvature_error(V, vertices, faces)
        d_r = rms_error(V, vertices)
        value = d_h if objective == "d_H" else split_objective(objective, V, vertices, faces)
        total = sum(len(e.codestream) for e in encs if e is not None)
        search.tried.append(
            {"split": list(shares), "d_H": d_h, "d_r": d_r, objective: value, "bytes": total}
        )
        if best is None or (value, d_r) < (best[0], best[1]):
            best = (value, d_r, list(shares), encs, vertices)
    if best is None:
        first = search.failed[0]["reason"] if search.failed else "no split"
        raise CodecError(f"no split of {target_bytes} bytes between the layers codes: {first}")
    _, _, shares, encs, vertices = best
    total = sum(len(e.codestream) for e in encs if e is not None)
    if abs(total / target_bytes - 1.0) > JP2K_RATE_TOLERANCE:
        raise CodecError(
            f"layers total {total} bytes, more than {JP2K_RATE_TOLERANCE:.0%} off {target_bytes}"
        )
    return EncodedModel(prepared, int(target_bytes), tile_size, shares, encs, vertices, search)


def _decoded_vertices(prepared: PreparedModel, encs) -> np.ndarray:
    images = [
        None if e is None else q.image(e.decoded)
        for q, e in zip(prepared.quantized, encs, strict=True)
    ]
    removed = [q.removed_values() for q in prepared.quantized]
    vertices, _ = reconstruct_vertices(prepared.layout, images, removed)
    return vertices


# --------------------------------------------------------------------------- #
# The container


def to_container(encoded: EncodedModel, grid_only: bool = False) -> Container:
    """The ``.sgi`` container of an encoding (header and sections, see the module doc).

    ``grid_only``: leave out the connectivity, image coordinates and cut-disk
    values (a version-2 file that decodes to the grid mesh).
    """
    p = encoded.prepared
    mesh, layout = p.mesh, p.layout
    layers = []
    if grid_only:
        sections = {}
    else:
        sections = {
            "faces": pack_array(layout.faces, "<i4"),
            "removed": pack_array(layout.removed, "<i4"),
            "vertex_uv": pack_array(quantize_uv(p.param.vertex_uv), "<u4"),
            "removed_values": pack_array(np.stack([q.removed for q in p.quantized]), "<u2"),
        }
    for k, (q, e, (w, h)) in enumerate(
        zip(p.quantized, encoded.encodings, p.resolutions, strict=True)
    ):
        layers.append(
            {
                "width": w,
                "height": h,
                "min": q.low.tolist(),
                "max": q.high.tolist(),
                "bytes": 0 if e is None else len(e.codestream),
                "target_bytes": 0 if e is None else e.target_bytes,
                "psnr_db": None if e is None else float(e.psnr_db),
            }
        )
        sections[f"layer{k + 1}"] = b"" if e is None else e.codestream
    header = {
        "kind": p.kind,
        "mesh": {
            "vertices": mesh.n_vertices,
            "faces": len(mesh.faces),
            "hash": mesh.content_hash(),
            "center": list(mesh.normalization.center),
            "scale": mesh.normalization.scale,
        },
        "param": {
            "cylinder_vertices": len(layout.kept),
            "removed_vertices": len(layout.removed),
            "modulus": p.param.modulus,
            "cut_ends": list(p.param.cut.ends),
            "map": p.param.map,
            "stretch": p.param.stretch,
        },
        "spectrum": {"tolerances": p.tolerances, "counts": p.counts, "mass": p.mass},
        "tile_size": encoded.tile_size,
        "budget": {
            "target_bytes": encoded.target_bytes,
            "pixels": p.top_pixels,
            "layer_bytes": encoded.layer_bytes,
            "bpp": encoded.bpp,
        },
        "split": [float(s) for s in encoded.split],
        "layers": layers,
    }
    if grid_only:
        header["grid_only"] = True
        return Container(header, sections, GRID_ONLY_VERSION)
    return Container(header, sections)


def is_grid_only(container: Container) -> bool:
    """Whether the file carries only the layers (checked against its version)."""
    flag = container.header.get("grid_only", False)
    if not isinstance(flag, bool):
        raise ContainerError(f"header['grid_only'] must be a bool, not {type(flag).__name__}")
    if flag and container.version < GRID_ONLY_VERSION:
        raise ContainerError(
            f"grid-only files are format version {GRID_ONLY_VERSION}, this one says "
            f"{container.version}"
        )
    return flag


def read_normalization(container: Container) -> Normalization:
    """The input's normalization (unit cube to its units) from the header alone."""
    mesh = header_get(container.header, "mesh", dict)
    scale = header_get(mesh, "scale", (int, float), "mesh")
    center = _float_list(header_get(mesh, "center", list, "mesh"), 3, "mesh.center")
    if not (math.isfinite(scale) and scale > 0):
        raise ContainerError(f"normalization scale must be positive, got {scale}")
    return Normalization(tuple(float(c) for c in center), float(scale))


@dataclass(frozen=True)
class DecodedModel:
    """A decoded ``.sgi``: every vertex, the composed image, and what the header said.

    ``vertices : (n, 3)`` and ``image : (h, w, 3)`` in unit-cube units; use
    ``normalization.from_unit`` for the input's units.
    """

    kind: str
    vertices: np.ndarray
    faces: np.ndarray
    image: np.ndarray
    normalization: Normalization
    layers_used: int
    header: dict

    @property
    def layer_bytes(self) -> int:
        return sum(layer["bytes"] for layer in self.header["layers"])

    @property
    def grid_only(self) -> bool:
        """Decoded from a grid-only file: ``vertices``, ``faces`` are the grid mesh."""
        return self.header.get("grid_only") is True


def _float_list(value, length: int, where: str) -> np.ndarray:
    if (
        not isinstance(value, list)
        or len(value) != length
        or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in value)
    ):
        raise ContainerError(f"{where} must be a list of {length} numbers")
    out = np.asarray(value, dtype=np.float64)
    if not np.all(np.isfinite(out)):
        raise ContainerError(f"{where} must be finite")
    return out


def read_layout(container: Container) -> tuple[Layout, Normalization]:
    """The decoder's side information, checked against the header."""
    h = container.header
    mesh = header_get(h, "mesh", dict)
    n = header_get(mesh, "vertices", int, "mesh")
    f = header_get(mesh, "faces", int, "mesh")
    scale = header_get(mesh, "scale", (int, float), "mesh")
    center = _float_list(header_get(mesh, "center", list, "mesh"), 3, "mesh.center")
    param = header_get(h, "param", dict)
    n_cut = header_get(param, "cylinder_vertices", int, "param")
    r = header_get(param, "removed_vertices", int, "param")
    if not (4 <= n and 4 <= f and n_cut >= 3 and r >= 0 and n_cut + r == n):
        raise ContainerError(f"inconsistent counts: {n} vertices = {n_cut} + {r}, {f} faces")
    # Every count is checked before any section is inflated: a few hundred kB
    # of zeros once declared 22.4 M faces and decoded at 1.5 GB.
    if n > MAX_MESH_VERTICES:
        raise ContainerError(f"{n} vertices, more than the {MAX_MESH_VERTICES} a model may have")
    if f != 2 * n - 4:
        raise ContainerError(
            f"{f} faces for {n} vertices: a closed genus-0 mesh has 2 n - 4 = {2 * n - 4}"
        )
    if not (math.isfinite(scale) and scale > 0):
        raise ContainerError(f"normalization scale must be positive, got {scale}")
    faces = unpack_array(container.section("faces"), "<i4", (f, 3), "faces").astype(np.int64)
    if faces.min() < 0 or faces.max() >= n:
        raise ContainerError(f"face indices leave 0..{n - 1}")
    removed = unpack_array(container.section("removed"), "<i4", (r,), "removed").astype(np.int64)
    if r and (removed.min() < 0 or removed.max() >= n or np.any(np.diff(removed) <= 0)):
        raise ContainerError("cut-disk vertex indices must ascend within 0..n-1")
    kept = np.setdiff1d(np.arange(n), removed)
    uv = unpack_array(container.section("vertex_uv"), "<u4", (n_cut, 2), "vertex_uv")
    if np.any(uv[:, 1] > _V_SCALE):
        raise ContainerError("vertex v coordinates exceed 1")
    norm = Normalization(tuple(float(c) for c in center), float(scale))
    return Layout(n, faces, removed, kept, dequantize_uv(uv)), norm


def _layer_entry(container: Container, k: int, entry) -> tuple[int, int, dict, bytes]:
    """``(width, height, ranges, codestream)`` of layer ``k``, every size checked.

    The codestream's own image size (its SIZ marker) must be the header's:
    :func:`sgi.codec.jp2k.decode` would otherwise allocate what a damaged SIZ says.
    """
    where = f"layers[{k}]"
    if not isinstance(entry, dict):
        raise ContainerError(f"{where} must be a map")
    w = header_get(entry, "width", int, where)
    hh = header_get(entry, "height", int, where)
    nbytes = header_get(entry, "bytes", int, where)
    if not (2 <= w <= MAX_LAYER_SIDE and 2 <= hh <= MAX_LAYER_SIDE):
        raise ContainerError(f"{where}: resolution {w} x {hh} out of range")
    ranges = {
        "min": _float_list(header_get(entry, "min", list, where), 3, f"{where}.min"),
        "max": _float_list(header_get(entry, "max", list, where), 3, f"{where}.max"),
    }
    if np.any(ranges["max"] < ranges["min"]):
        raise ContainerError(f"{where}: range max below min")
    codestream = container.section(f"layer{k + 1}")
    if len(codestream) != nbytes:
        raise ContainerError(f"{where}: {len(codestream)} codestream bytes, header {nbytes}")
    if codestream:
        grid = jp2k.Codestream.parse(codestream).grid
        if (grid.width, grid.height) != (w, hh):
            raise ContainerError(
                f"{where}: codestream is {grid.width} x {grid.height}, header {w} x {hh}"
            )
    return w, hh, ranges, codestream


def decode_container(container: Container, upto_layer: int | None = None) -> DecodedModel:
    """Decode the layers (up to ``upto_layer``, 1-based; None: all) into every vertex.

    A grid-only file (:func:`is_grid_only`) decodes to the grid mesh of the
    composed image instead: ``vertices`` and ``faces`` are then
    :func:`common.geometry_image.grid_mesh`'s.  Raises
    :class:`ContainerError` for a header or section that does not fit the
    format, :class:`~common.errors.CodecError` for a codestream OpenJPEG or
    the parser refuses.
    """
    h = container.header
    kind = header_get(h, "kind", str)
    if kind not in KINDS:
        raise ContainerError(f"unknown kind {kind!r}")
    grid_only = is_grid_only(container)
    if grid_only:
        layout, norm = None, read_normalization(container)
    else:
        layout, norm = read_layout(container)
    entries = header_get(h, "layers", list)
    n_layers = len(entries)
    if not 1 <= n_layers <= 16:
        raise ContainerError(f"a model has 1 to 16 layers, this one {n_layers}")
    if upto_layer is None:
        upto_layer = n_layers
    if not 1 <= upto_layer <= n_layers:
        raise ContainerError(f"--upto-layer must be in 1..{n_layers}, got {upto_layer}")
    layers = [_layer_entry(container, k, entry) for k, entry in enumerate(entries)]
    if layout is not None:
        r = len(layout.removed)
        removed_q = unpack_array(
            container.section("removed_values"), "<u2", (n_layers, r, 3), "removed_values"
        )
    images: list[np.ndarray | None] = []
    removed_values = []
    for k, (w, hh, ranges, codestream) in enumerate(layers):
        if layout is not None:
            removed_values.append(dequantize(removed_q[k][None], ranges)[0])
        if k >= upto_layer or not codestream:
            images.append(None)
            continue
        images.append(dequantize(jp2k.decode(codestream, shape=(hh, w)), ranges))
    if images[0] is None:
        raise ContainerError("the first layer is empty")
    if layout is None:
        image = compose(images)
        vertices, faces = grid_mesh(image)
        return DecodedModel(kind, vertices, faces, image, norm, upto_layer, h)
    vertices, image = reconstruct_vertices(layout, images, removed_values)
    return DecodedModel(kind, vertices, layout.faces, image, norm, upto_layer, h)


def evaluate(original: Mesh, decoded: DecodedModel) -> dict:
    """d_r, d_H, PSNR and 10 log10(1/d_H) of a decode against the mesh it came from.

    Both in the original's unit cube (the decode's vertices are mapped through
    the stored normalization first, so a model decoded from another file's
    normalization is still compared fairly).  Raises :class:`ContainerError`
    if the connectivity differs.
    """
    if original.n_vertices != len(decoded.vertices) or not np.array_equal(
        original.faces, decoded.faces
    ):
        raise ContainerError(
            "the model was not encoded from this mesh (vertex count or faces differ)"
        )
    mine = original.normalization.to_unit(decoded.normalization.from_unit(decoded.vertices))
    return compare(original.unit_vertices, mine, original.faces)
