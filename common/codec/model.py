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
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from sgi.codec import connectivity, jp2k
from sgi.codec.constants import JP2K_DEFAULT_TILE_SIZE, JP2K_RATE_TOLERANCE
from sgi.codec.container import (
    COMPACT_VERSION,
    GRID_ONLY_VERSION,
    Container,
    header_get,
    pack_array,
    unpack_array,
)
from sgi.codec.container import FORMAT_VERSION as FORMAT_VERSION_RAW
from sgi.codec.geometry_image import grid_faces, sample_bilinear
from sgi.codec.layers import (
    QuantizedLayer,
    closed_loop_layer_images,
    compose,
    eigenfunction_counts,
    layer_vertex_signals,
    quantize_layers,
)
from sgi.codec.mesh import Mesh, Normalization
from sgi.codec.metrics import (
    compare,
    corresponding_normal_rms,
    laplacian_coordinates,
    mean_curvature_error,
    rms_error,
    surface_distance,
)
from sgi.codec.param import Parameterization
from sgi.codec.quantize import dequantize, dequantize_values
from sgi.codec.spectrum import HarmonicBasis
from sgi.errors import CodecError, ContainerError

KINDS = ("sgi", "gi")
#: Default number of budget shares the split search tries per layer.
DEFAULT_SPLIT_STEPS = 8
#: What the split search minimizes (:func:`split_objective`).  "d_H": the
#: integrated mean-curvature error (the paper's section 5); "d_r": RMS vertex
#: error; "p2s": connectivity-free point-to-surface RMS; "normal" (the
#: default): the RMS normal angle, the measure ``python -m bench.quality``
#: validated (issue 13), estimated on corresponding faces.
OBJECTIVES = ("d_H", "d_r", "p2s", "normal")
DEFAULT_OBJECTIVE = "normal"
#: Samples a side for the sampled objectives in the split search (seeded 0, so
#: every candidate is measured at the same points of the original).
OBJECTIVE_SAMPLES = 5000
#: Meshes of more vertices than this have the split search's candidates measured
#: on a seeded sample (seed 0) of :data:`SPLIT_SAMPLE_VERTICES` vertices and
#: their stars (:func:`_split_sample`): d_r and d_H at the sampled vertices
#: (their stars make their Laplacians exact), the normal angle on their star
#: faces.  Every candidate is measured at the same sample, so the search's
#: cost no longer grows with the mesh; the chosen split's vertices are then
#: decoded whole.
SPLIT_SAMPLE_ABOVE = 60_000
SPLIT_SAMPLE_VERTICES = 20_000
#: Image coordinates are 32-bit fixed point: 16 bits moved armadillo's vertices in its
#: thin limbs (squeezed into a few pixels) far enough to fold triangles (lossless GI
#: 512: d_H 3.7e7 with 16-bit uv, 3.19e-3 with 32-bit or exact uv, 3.25e-3 float32).
_U_SCALE, _V_SCALE = 1 << 32, (1 << 32) - 1
#: Decoding refuses a header that declares more vertices than this (the shared
#: meshes have at most 35k; the decode holds about 150 bytes a vertex).
MAX_MESH_VERTICES = 1 << 21
#: A layer's width and height at most, and its pixels at most: what ``sgi
#: encode --res`` accepts, and what a decode refuses beyond before it
#: allocates anything.  The pixel cap keeps every decode of a file under
#: 256 MB of RSS (issue 15): a grid-only 1024 x 1024 decode written as PLY
#: peaks at about 200 MB (``python -m bench.reliability --only
#: declared_size``), of which about 110 MB is the imports.  The largest layer
#: the paper codes is 512 x 512.
MAX_LAYER_SIDE = 8192
MAX_LAYER_PIXELS = jp2k.openjpeg.MAX_DECODE_PIXELS
#: Pixels (or vertices) of the top image a decode composes at once: the
#: whole-image temporaries of dequantizing and upsampling were about 150
#: bytes a pixel.
COMPOSE_CHUNK_PIXELS = 1 << 16
#: How the original connectivity travels: "raw" (format version 1: zlib'd int32
#: faces, 32-bit uv, in the input's vertex order) or "draco" (version 3, one
#: Draco mesh, :mod:`sgi.codec.connectivity`; decodes in Draco's vertex order).
SIDE_CODINGS = ("raw", "draco")
#: Image-coordinate bits the "draco" coding tries (:func:`compact_side`): the
#: fewest whose lossless reconstruction's d_r is within UV_BITS_TOLERANCE of the
#: map's 32-bit coordinates'.  Measured on spot (GI 256, lossless d_r 6.742e-4
#: with 32-bit uv), grid points fitted (:func:`sgi.codec.connectivity.fit_uv`):
#: 10 bits 8.52e-4 (4,329 B), 11 bits 6.26e-4 (5,212 B), 12 bits 5.53e-4
#: (6,171 B), 16 bits 5.27e-4 (11,815 B); rounded, as before: 13 bits 6.80e-4
#: (7,280 B).  Scorpion's fitted coordinates pass at 9 bits.
UV_BITS = tuple(range(8, 21))
UV_BITS_TOLERANCE = 0.01
#: The header's "param" keys a compact file keeps (the decoder's counts).
COMPACT_PARAM_KEYS = ("cylinder_vertices", "removed_vertices")
#: Hex digits of the mesh's content hash a compact file keeps (64 bits: it
#: names the source, it does not secure it).
COMPACT_HASH_CHARS = 16
#: What a budget counts: "total" every byte of the file (prefix, header, side
#: information, layers), "layers" the layer codestreams only (the paper's bpp).
BUDGET_SCOPES = ("total", "layers")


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


@dataclass(frozen=True)
class CompactSide:
    """The "draco" side information of a prepared model.

    ``data`` the Draco section (:func:`sgi.codec.connectivity.encode_side`),
    ``bits`` its image-coordinate bits, ``order : (n,) int64`` Draco's vertex
    order (``order[i]`` the input index of decoded vertex ``i``),
    ``removed_rows : (r,) int64`` the input's cut-disk vertex rows of
    ``removed_values`` in Draco order.
    """

    data: bytes
    bits: int
    order: np.ndarray
    removed_rows: np.ndarray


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
    side: CompactSide | None = None  # None: the raw (version-1) side sections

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


def compact_side(prepared: PreparedModel, bits: int | None = None) -> PreparedModel:
    """``prepared`` with its side information coded by Draco (format version 3).

    The layout's image coordinates become the ones the decoder will read
    back (quantized to ``bits``; None: the fewest of :data:`UV_BITS` whose
    lossless d_r is within :data:`UV_BITS_TOLERANCE` of the 32-bit one), so
    an encode of the returned model measures exactly what the file decodes
    to.  Raises :class:`CodecError` if Draco's traversal of the image
    coordinates differs from its traversal of the input (it must not).
    """
    mesh, layout = prepared.mesh, prepared.layout
    V = mesh.unit_vertices
    order, draco_faces = connectivity.draco_order(V, mesh.faces)
    reference = rms_error(V, prepared.lossless_reconstruction())
    # The grid points the decoder samples nearest the input (connectivity.fit_uv).
    image = compose([q.image() for q in prepared.quantized])
    tries = [bits] if bits is not None else list(UV_BITS)
    best = None
    for b in tries:
        fitted = connectivity.fit_uv(
            image, layout.vertex_uv, V[layout.kept], b, mesh.faces, layout.kept
        )
        data = connectivity.encode_side(layout.n_vertices, mesh.faces, layout.kept, fitted, b)
        faces, removed, uv = connectivity.decode_side(data, layout.n_vertices, len(mesh.faces))
        if not np.array_equal(faces, draco_faces):
            raise CodecError("Draco traversed the image coordinates differently from the mesh")
        kept_input = order[np.setdiff1d(np.arange(layout.n_vertices), removed)]
        if not np.array_equal(np.sort(order[removed]), layout.removed):
            raise CodecError("the Draco section does not keep the cut-disk flags")
        vertex_uv = np.empty_like(layout.vertex_uv)
        # The layout lists kept vertices ascending in input order.
        rank = np.searchsorted(layout.kept, kept_input)
        vertex_uv[rank] = uv
        candidate = replace(
            prepared,
            layout=Layout(layout.n_vertices, mesh.faces, layout.removed, layout.kept, vertex_uv),
            side=CompactSide(data, b, order, np.searchsorted(layout.removed, order[removed])),
        )
        best = candidate
        d_r = rms_error(V, candidate.lossless_reconstruction())
        if d_r <= reference * (1.0 + UV_BITS_TOLERANCE):
            break
    return best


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
    #: Asked for a split that refines in every layer (``encode_model(progressive=True)``),
    #: and whether one was found (else the plain best was kept).
    progressive: bool = False
    progressive_met: bool | None = None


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
    budget: dict | None = None  # what the header's "budget" adds (scope, total target)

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


def file_overhead(
    prepared: PreparedModel,
    grid_only: bool,
    total_bytes: int,
    tile_size: int | None = JP2K_DEFAULT_TILE_SIZE,
    compact: bool | None = None,
) -> int:
    """Bytes of a file besides its layer codestreams: prefix, header, side sections.

    Measured on the container itself with every layer entry at its widest
    (``total_bytes`` each, a PSNR) and no codestream bytes; a compact file's
    shared main headers are layer bytes here (its layers are coded with them
    inline and lose their COM markers in the file, which :func:`encode_total`
    gives back to the layers).
    """
    n, total_bytes = len(prepared.quantized), int(total_bytes)
    placeholder = [(b"", total_bytes, 0.0)] * n
    budget = {"scope": "total", "total_bytes": int(total_bytes)}
    container = _container(
        prepared, tile_size, total_bytes, [1.0 / n] * n, placeholder, grid_only, compact, budget
    )
    return len(bytes(container))


#: :func:`encode_total` codes the layers once more, at the split it found,
#: when the file misses its total by more than this fraction.
TOTAL_RETARGET = 0.01


def encode_total(
    prepared: PreparedModel,
    total_bytes: int,
    grid_only: bool = False,
    compact: bool | None = None,
    tile_size: int | None = JP2K_DEFAULT_TILE_SIZE,
    split: Sequence[float] | None = None,
    **options,
) -> EncodedModel:
    """:func:`encode_model` to a budget of the whole file: every byte a decoder needs.

    The layers get ``total_bytes`` less :func:`file_overhead`; the split is
    searched at that target, and when the written file (:func:`to_container`
    with ``grid_only`` and ``compact``) misses ``total_bytes`` by more than
    :data:`TOTAL_RETARGET`, the layers are coded once more at that split,
    retargeted by the miss.  Raises :class:`CodecError` when the header and
    side information alone exceed the budget, or the file misses it by more
    than the rate tolerance.
    """
    total_bytes = int(total_bytes)
    overhead = file_overhead(prepared, grid_only, total_bytes, tile_size, compact)
    budget = {"scope": "total", "total_bytes": total_bytes}
    layers = total_bytes - overhead
    if layers < 16 * len(prepared.quantized):
        raise CodecError(
            f"a budget of {total_bytes} bytes does not cover the {overhead} bytes of header and "
            "side information with room for the layers"
        )
    encoded = encode_model(prepared, layers, tile_size, split=split, **options)
    encoded.budget = budget
    size = len(bytes(to_container(encoded, grid_only, compact)))
    if abs(size - total_bytes) > TOTAL_RETARGET * total_bytes:
        again = encode_model(
            prepared,
            encoded.target_bytes + total_bytes - size,
            tile_size,
            split=encoded.split,
            **{k: v for k, v in options.items() if k != "split_steps"},
        )
        again.search = encoded.search
        again.budget = budget
        encoded = again
        size = len(bytes(to_container(encoded, grid_only, compact)))
    if abs(size / total_bytes - 1.0) > JP2K_RATE_TOLERANCE:
        raise CodecError(
            f"the file is {size} bytes, more than {JP2K_RATE_TOLERANCE:.0%} off the budget of "
            f"{total_bytes}"
        )
    return encoded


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


def cap_base_share(
    candidates: Sequence[tuple[float, ...]], base_bytes: int, target_bytes: int
) -> list[tuple[float, ...]]:
    """The splits ``candidates`` (shares adding up to 1) with layer 1 at most ``base_bytes``.

    Layer 1's share is clipped to ``base_bytes / (1 + JP2K_RATE_TOLERANCE) /
    target_bytes``, so that its codestream, rate-checked within the tolerance,
    cannot pass ``base_bytes``; what is taken off goes to the other layers in
    proportion to their shares (all to layer 2 when they had none).  Clipped
    splits that coincide are kept once, in the order first seen.  Raises
    :class:`CodecError` for ``base_bytes < 1``.
    """
    if base_bytes < 1:
        raise CodecError(f"the base layer's cap must be >= 1 byte, got {base_bytes}")
    cap = base_bytes / (1.0 + JP2K_RATE_TOLERANCE) / target_bytes
    out: dict[tuple[float, ...], None] = {}
    for shares in candidates:
        shares = tuple(float(x) for x in shares)
        if shares[0] > cap and len(shares) > 1:
            rest = np.asarray(shares[1:])
            if rest.sum() > 0:
                rest = rest * (1.0 - cap) / rest.sum()
            else:
                rest = np.eye(len(rest))[0] * (1.0 - cap)
            shares = (cap, *(float(x) for x in rest))
        out.setdefault(tuple(round(x, 9) for x in shares), None)
    return list(out)


def split_objective(
    objective: str, reference: np.ndarray, vertices: np.ndarray, faces: np.ndarray
) -> float:
    """The figure the split search minimizes (unit-cube units; lower is better).

    ``reference, vertices : (n, 3) float64`` on the shared ``faces``; ``objective``
    one of :data:`OBJECTIVES`: d_H (integrated), d_r, the point-to-surface RMS of
    :func:`sgi.codec.metrics.surface_distance` (``OBJECTIVE_SAMPLES`` a side,
    seed 0), or the RMS normal angle in radians between corresponding faces
    (:func:`sgi.codec.metrics.corresponding_normal_rms`).

    Corresponding faces rank the candidates as the angle at closest points
    (``surface_distance``'s, 5,000 samples, the "normal" of before) does, at
    1/16 to 1/180 of its cost (``python -m bench.objective``: ``sgi encode``'s
    defaults, 8 splits, the six shared meshes, 2026-12-21 on 2 cores at a load
    average of 15-37): the same plain split on 6 of 6, the same progressive one
    on 5 (scorpion: 0.875 / 0.125 against 0.75 / 0.25, where the sampled
    measure has layer 2 worsen layer 1 by 1.8 %, near its own sampling
    error), Kendall's tau 0.93-1.0; 0.04-0.79 s an evaluation against 4.4-18.9 s
    sampled and 0.15-1.52 s for d_H.  An encode with "normal" takes 0.95-0.99x
    the time of one with d_H; with the sampled angle it took 1.34-2.33x, with
    1,000 samples 1.15-1.49x (and another split on koala).
    """
    if objective == "d_H":
        return mean_curvature_error(reference, vertices, faces)
    if objective == "d_r":
        return rms_error(reference, vertices)
    if objective == "normal":
        return corresponding_normal_rms(reference, vertices, faces)
    if objective == "p2s":
        distance = surface_distance(
            reference, faces, vertices, faces, np.random.default_rng(0), OBJECTIVE_SAMPLES
        )
        return distance["p2s_rms"]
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
    progressive: bool = False,
    base_bytes: int | None = None,
) -> EncodedModel:
    """Code every layer to its share of ``target_bytes`` and pick the split of least ``objective``.

    ``objective`` one of :data:`OBJECTIVES` (:func:`split_objective`); ties go
    to the smaller d_r.

    ``progressive``: a stream's split.  Only splits that give every layer bytes
    and whose decodes of layers 1..k improve ``objective`` strictly with every
    k are candidates (a client then sees one better refinement per layer);
    the least final ``objective`` among them wins.  When no split of the
    search qualifies the plain best is kept and ``search.progressive_met`` is
    False.

    ``base_bytes``: the most bytes layer 1's codestream may have (a stream's
    first preview waits for all of it; issue 14 asks for <= 4 KB, see
    :data:`sgi.codec.constants.DEFAULT_BASE_BYTES`).  Every searched split
    whose layer 1 would get more is clipped (:func:`cap_base_share`); a fixed
    ``split`` is taken as given.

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
        if base_bytes is not None:
            candidates = cap_base_share(candidates, base_bytes, target_bytes)
    if objective not in OBJECTIVES:
        raise CodecError(f"objective must be one of {OBJECTIVES}, not {objective!r}")
    search = SplitSearch(steps, objective, progressive=progressive)
    sample = _split_sample(prepared.mesh.faces, prepared.mesh.n_vertices)
    if sample is None:
        V, faces = prepared.mesh.unit_vertices, prepared.mesh.faces

        def decode(encs):
            return _decoded_vertices(prepared, encs)

        def figures(vertices):
            d_h = mean_curvature_error(V, vertices, faces)
            value = d_h if objective == "d_H" else split_objective(objective, V, vertices, faces)
            return value, d_h, rms_error(V, vertices)

    else:
        patch, faces, rows = sample
        V = prepared.mesh.unit_vertices[patch]
        reference_laplacian = laplacian_coordinates(V, faces)[rows]

        def decode(encs):
            return _decoded_vertices(prepared, encs, patch)

        def figures(vertices):
            d_h = rms_error(reference_laplacian, laplacian_coordinates(vertices, faces)[rows])
            d_r = rms_error(V[rows], vertices[rows])
            if objective in ("d_H", "d_r"):
                return (d_h if objective == "d_H" else d_r), d_h, d_r
            return split_objective(objective, V, vertices, faces), d_h, d_r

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

    prefix_values: dict[tuple, float] = {}

    def refines(shares, encs, final: float) -> bool:
        """Every layer has bytes and each prefix decode beats the one below it."""
        if any(share == 0 for share in shares):
            return False
        values = []
        for k in range(1, n_layers):
            key = tuple(round(x, 9) for x in shares[:k])
            if key not in prefix_values:
                prefix = decode([*encs[:k], *([None] * (n_layers - k))])
                prefix_values[key] = figures(prefix)[0]
            values.append(prefix_values[key])
        values.append(final)
        return all(a > b for a, b in zip(values, values[1:], strict=False))

    best = None
    best_progressive = None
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
        vertices = decode(encs)
        value, d_h, d_r = figures(vertices)
        total = sum(len(e.codestream) for e in encs if e is not None)
        search.tried.append(
            {"split": list(shares), "d_H": d_h, "d_r": d_r, objective: value, "bytes": total}
        )
        if best is None or (value, d_r) < (best[0], best[1]):
            best = (value, d_r, list(shares), encs, vertices)
        if (
            progressive
            and (best_progressive is None or (value, d_r) < best_progressive[:2])
            and refines(shares, encs, value)
        ):
            best_progressive = (value, d_r, list(shares), encs, vertices)
    if progressive:
        search.progressive_met = best_progressive is not None
        if best_progressive is not None:
            best = best_progressive
    if best is None:
        first = search.failed[0]["reason"] if search.failed else "no split"
        raise CodecError(f"no split of {target_bytes} bytes between the layers codes: {first}")
    _, _, shares, encs, vertices = best
    if sample is not None:
        vertices = _decoded_vertices(prepared, encs)
    total = sum(len(e.codestream) for e in encs if e is not None)
    if abs(total / target_bytes - 1.0) > JP2K_RATE_TOLERANCE:
        raise CodecError(
            f"layers total {total} bytes, more than {JP2K_RATE_TOLERANCE:.0%} off {target_bytes}"
        )
    return EncodedModel(prepared, int(target_bytes), tile_size, shares, encs, vertices, search)


def _decoded_vertices(prepared: PreparedModel, encs, which: np.ndarray | None = None) -> np.ndarray:
    """``(n, 3)``: the input vertices the layers ``encs`` decode to (``which``: only those,
    ``(k,)`` ascending input indices, ``(k, 3)``)."""
    images = [
        None if e is None else q.image(e.decoded)
        for q, e in zip(prepared.quantized, encs, strict=True)
    ]
    removed = [q.removed_values() for q in prepared.quantized]
    if which is None:
        vertices, _ = reconstruct_vertices(prepared.layout, images, removed)
        return vertices
    layout = prepared.layout
    image = compose(images)
    out = np.empty((len(which), 3))
    rank = np.searchsorted(layout.kept, which)
    is_kept = layout.kept[np.minimum(rank, len(layout.kept) - 1)] == which
    out[is_kept] = sample_bilinear(image, layout.vertex_uv[rank[is_kept]])
    present = sum(r for r, im in zip(removed, images, strict=True) if im is not None)
    out[~is_kept] = present[np.searchsorted(layout.removed, which[~is_kept])]
    return out


def _split_sample(faces: np.ndarray, n: int):
    """The split search's sample of a mesh above :data:`SPLIT_SAMPLE_ABOVE` vertices (else None).

    Returns ``(patch (p,), patch_faces (f, 3), rows (s,))``: the input indices
    of the sampled vertices' star vertices (ascending), the star faces
    indexing ``patch``, and the sampled vertices' positions in ``patch``.
    """
    if n <= SPLIT_SAMPLE_ABOVE:
        return None
    chosen = np.zeros(n, bool)
    chosen[np.random.default_rng(0).choice(n, SPLIT_SAMPLE_VERTICES, replace=False)] = True
    star_faces = faces[chosen[faces].any(axis=1)]
    patch = np.unique(star_faces)
    rows = np.flatnonzero(chosen[patch])
    return patch, np.searchsorted(patch, star_faces), rows


# --------------------------------------------------------------------------- #
# The container


def to_container(
    encoded: EncodedModel, grid_only: bool = False, compact: bool | None = None
) -> Container:
    """The ``.sgi`` container of an encoding (header and sections, see the module doc).

    ``grid_only``: leave out the connectivity, image coordinates and cut-disk
    values (a file that decodes to the grid mesh).  ``compact`` (default:
    whether the model's side information is Draco-coded, :func:`compact_side`):
    a version-3 file whose layer codestreams lose OpenJPEG's COM marker and
    share their main headers in one ``main_headers`` section; False keeps
    every codestream whole (versions 1 and 2, what the streaming manifest reads).
    """
    return _container(
        encoded.prepared,
        encoded.tile_size,
        encoded.target_bytes,
        encoded.split,
        [
            None if e is None else (e.codestream, e.target_bytes, float(e.psnr_db))
            for e in encoded.encodings
        ],
        grid_only,
        compact,
        encoded.budget,
    )


def _container(
    p: PreparedModel,
    tile_size: int | None,
    target_bytes: int,
    split: Sequence[float],
    layers: Sequence[tuple[bytes, int, float] | None],
    grid_only: bool,
    compact: bool | None,
    budget: dict | None = None,
) -> Container:
    mesh, layout = p.mesh, p.layout
    if compact is None:
        compact = p.side is not None
    if p.side is not None and not compact and not grid_only:
        raise CodecError("Draco-coded side information needs a compact (version 3) file")
    sections: dict[str, bytes] = {}
    side_coding = None
    if not grid_only:
        if p.side is None:
            side_coding = "raw"
            sections = {
                "faces": pack_array(layout.faces, "<i4"),
                "removed": pack_array(layout.removed, "<i4"),
                "vertex_uv": pack_array(quantize_uv(p.param.vertex_uv), "<u4"),
                "removed_values": pack_array(np.stack([q.removed for q in p.quantized]), "<u2"),
            }
        else:
            side_coding = "draco"
            rows = p.side.removed_rows
            sections = {
                "mesh_draco": p.side.data,
                "removed_values": pack_array(
                    np.stack([q.removed[rows] for q in p.quantized]), "<u2"
                ),
            }
    entries, bodies, headers = [], [], []
    for q, layer, (w, h) in zip(p.quantized, layers, p.resolutions, strict=True):
        entry = {"width": w, "height": h, "min": q.low.tolist(), "max": q.high.tolist()}
        if layer is None:
            entry.update(bytes=0, target_bytes=0, psnr_db=None)
            bodies.append(b"")
        else:
            codestream, target, psnr = layer
            entry.update(target_bytes=target, psnr_db=psnr)
            if compact and not codestream:
                # file_overhead's placeholder: no bytes, the widest entry.
                head, body = b"", b""
                entry.update(bytes=target, main_header_bytes=target)
                headers.append(head)
                bodies.append(body)
            elif compact:
                head, body = _split_main_header(codestream)
                headers.append(head)
                entry.update(bytes=len(body), main_header_bytes=len(head))
                bodies.append(body)
            else:
                entry["bytes"] = len(codestream) or target  # or file_overhead's placeholder
                bodies.append(codestream)
        entries.append(entry)
    if compact:
        sections["main_headers"] = zlib.compress(b"".join(headers), 9)
    for k, body in enumerate(bodies):
        sections[f"layer{k + 1}"] = body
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
        "tile_size": tile_size,
        "budget": {
            "target_bytes": target_bytes,
            "pixels": p.top_pixels,
            "layer_bytes": sum(len(x[0]) for x in layers if x is not None),
            "bpp": 8.0 * sum(len(x[0]) for x in layers if x is not None) / p.top_pixels,
            **(budget or {}),
        },
        "split": [float(s) for s in split],
        "layers": entries,
    }
    if side_coding == "draco":
        header["side"] = {
            "coding": "draco",
            "uv_bits": p.side.bits,
            "compression_level": connectivity.COMPRESSION_LEVEL,
        }
    if grid_only:
        header["grid_only"] = True
    if compact:
        # What only the encoder's report needs stays out of a compact file
        # (spot, GI grid-only at 0.4 bpp: 673 header bytes of a 3.3 kB file
        # before, 550 without the per-layer report, about 400 after the rest).
        for entry in entries:
            entry.pop("target_bytes", None)
            entry.pop("psnr_db", None)
        for key in ("layer_bytes", "bpp", "target_bytes"):
            header["budget"].pop(key)
        header["mesh"]["hash"] = header["mesh"]["hash"][:COMPACT_HASH_CHARS]
        if grid_only:
            del header["param"]  # the cut's counts serve only the original connectivity
        else:
            header["param"] = {k: header["param"][k] for k in COMPACT_PARAM_KEYS}
        if p.kind == "gi":
            del header["spectrum"]  # no layers by tolerance
        header["compact"] = True
        return Container(header, sections, COMPACT_VERSION)
    return Container(header, sections, GRID_ONLY_VERSION if grid_only else FORMAT_VERSION_RAW)


def _split_main_header(codestream: bytes) -> tuple[bytes, bytes]:
    """``(main header without COM, tile-parts)`` of a codestream (its EOC dropped)."""
    parsed = jp2k.Codestream.parse(codestream)
    if bytes(parsed) != codestream:
        raise CodecError("a layer codestream does not split into its tile-parts")
    head = jp2k.strip_markers(parsed.main_header, (jp2k.COM,))
    return head, b"".join(part.data for part in parsed.tile_parts)


def format_version(header: Mapping) -> int:
    """The format version a container with this header is written as.

    For whoever rebuilds a container from a header and sections (the
    streaming client): 3 for compact files, 2 for grid-only ones, else 1.
    """
    if header.get("compact") is True:
        return COMPACT_VERSION
    return GRID_ONLY_VERSION if header.get("grid_only") is True else FORMAT_VERSION_RAW


def layer_codestreams(container: Container) -> list[bytes]:
    """Every layer's whole codestream (b"" for a layer not sent), as OpenJPEG decodes it.

    A compact file's layers are rebuilt from the shared main headers and
    their tile-parts (without COM: the same pixels, fewer bytes); other
    files' sections are their codestreams.
    """
    entries = header_get(container.header, "layers", list)
    return [_layer_entry(container, k, entry)[3] for k, entry in enumerate(entries)]


def _main_headers(container: Container, entries: list) -> list[bytes | None]:
    """Each layer's main header of a compact file (None for a layer not sent)."""
    if not is_compact(container):
        return [None] * len(entries)
    sizes = []
    for k, entry in enumerate(entries):
        where = f"layers[{k}]"
        if not isinstance(entry, dict):
            raise ContainerError(f"{where} must be a map")
        sent = header_get(entry, "bytes", int, where) > 0
        size = header_get(entry, "main_header_bytes", int, where) if sent else 0
        if sent and not 0 < size <= 1 << 16:
            raise ContainerError(f"{where}: main header of {size} bytes")
        sizes.append(size if sent else None)
    need = sum(s for s in sizes if s)
    try:
        inflater = zlib.decompressobj()
        raw = inflater.decompress(container.section("main_headers"), need + 1)
        complete = inflater.eof and not inflater.unused_data
    except zlib.error as exc:
        raise ContainerError(f"section 'main_headers' does not decompress: {exc}") from None
    if len(raw) != need or not complete:
        raise ContainerError(f"section 'main_headers' holds {len(raw)} bytes, the layers {need}")
    out, offset = [], 0
    for size in sizes:
        if size is None:
            out.append(None)
            continue
        out.append(raw[offset : offset + size])
        offset += size
    return out


def is_compact(container: Container) -> bool:
    """Whether the file is a compact one (version 3: shared main headers, no COM)."""
    flag = container.header.get("compact", False)
    if not isinstance(flag, bool):
        raise ContainerError(f"header['compact'] must be a bool, not {type(flag).__name__}")
    if flag and container.version < COMPACT_VERSION:
        raise ContainerError(
            f"compact files are format version {COMPACT_VERSION}, this one says {container.version}"
        )
    return flag


def side_coding(container: Container) -> str | None:
    """How the side information is coded: "raw", "draco", or None for a grid-only file."""
    if is_grid_only(container):
        return None
    side = container.header.get("side")
    if side is None:
        return "raw"
    coding = header_get(side, "coding", str, "side") if isinstance(side, dict) else None
    if coding != "draco":
        raise ContainerError(f"unknown side-information coding {coding!r}")
    if not is_compact(container):
        raise ContainerError("Draco-coded side information needs a compact (version 3) file")
    return coding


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
        """Bytes of the layer codestreams (a compact file's main headers included, no COM)."""
        return sum(
            layer["bytes"] + (layer.get("main_header_bytes", 0) if layer["bytes"] else 0)
            for layer in self.header["layers"]
        )

    @property
    def grid_only(self) -> bool:
        """Decoded from a grid-only file: ``vertices``, ``faces`` are the grid mesh."""
        return self.header.get("grid_only") is True

    @property
    def vertex_order(self) -> str:
        """ "input" (the input's vertex order), "draco" (Draco's, see
        :func:`sgi.codec.connectivity.draco_order`) or "grid" (the grid mesh)."""
        if self.grid_only:
            return "grid"
        side = self.header.get("side")
        return "draco" if isinstance(side, dict) and side.get("coding") == "draco" else "input"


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
    norm = Normalization(tuple(float(c) for c in center), float(scale))
    if side_coding(container) == "draco":
        faces, removed, uv = connectivity.decode_side(container.section("mesh_draco"), n, f)
        if len(removed) != r:
            raise ContainerError(
                f"the Draco section flags {len(removed)} cut-disk vertices, header {r}"
            )
        kept = np.setdiff1d(np.arange(n), removed)
        return Layout(n, faces, removed, kept, uv), norm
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
    return Layout(n, faces, removed, kept, dequantize_uv(uv)), norm


def check_layer_resolution(width: int, height: int, where: str) -> None:
    """Refuse a layer of more than :data:`MAX_LAYER_SIDE` a side or :data:`MAX_LAYER_PIXELS`.

    Raises :class:`ContainerError`, before anything of that size is allocated.
    """
    if not (2 <= width <= MAX_LAYER_SIDE and 2 <= height <= MAX_LAYER_SIDE):
        raise ContainerError(f"{where}: resolution {width} x {height} out of range")
    if width * height > MAX_LAYER_PIXELS:
        raise ContainerError(
            f"{where}: {width} x {height} is {width * height} pixels, more than the "
            f"{MAX_LAYER_PIXELS} a layer may have (sgi encode --res writes at most 1024 x 1024)"
        )


def _layer_entry(
    container: Container, k: int, entry, main_header: bytes | None = None
) -> tuple[int, int, dict, bytes]:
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
    check_layer_resolution(w, hh, where)
    ranges = {
        "min": _float_list(header_get(entry, "min", list, where), 3, f"{where}.min"),
        "max": _float_list(header_get(entry, "max", list, where), 3, f"{where}.max"),
    }
    if np.any(ranges["max"] < ranges["min"]):
        raise ContainerError(f"{where}: range max below min")
    codestream = container.section(f"layer{k + 1}")
    if len(codestream) != nbytes:
        raise ContainerError(f"{where}: {len(codestream)} codestream bytes, header {nbytes}")
    if codestream and is_compact(container):
        if main_header is None:
            main_header = _main_headers(container, header_get(container.header, "layers", list))[k]
        codestream = main_header + codestream + b"\xff\xd9"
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
    heads = _main_headers(container, entries)
    layers = [_layer_entry(container, k, e, heads[k]) for k, e in enumerate(entries)]
    if layout is not None:
        r = len(layout.removed)
        removed_q = unpack_array(
            container.section("removed_values"), "<u2", (n_layers, r, 3), "removed_values"
        )
    present = [k for k, layer in enumerate(layers[:upto_layer]) if layer[3]]
    if not present or present[0] != 0:
        raise ContainerError("the first layer is empty")
    top_w, top_h = layers[present[-1]][:2]
    # One layer decoded at a time, summed into the top image (Fig. 8) in row
    # chunks, as layers.compose sums them (the same values, bit for bit).
    if layout is None:
        # Composed straight into the grid mesh's vertex array: no copy of it.
        vertices = np.zeros((top_h * top_w + 2, 3))
        image = vertices[: top_h * top_w].reshape(top_h, top_w, 3)
    else:
        image = np.zeros((top_h, top_w, 3))
    for k in present:
        w, hh, ranges, codestream = layers[k]
        add_layer(image, jp2k.decode(codestream, shape=(hh, w)), ranges)
    if layout is None:
        vertices[top_h * top_w] = image[0].mean(axis=0)
        vertices[top_h * top_w + 1] = image[-1].mean(axis=0)
        return DecodedModel(kind, vertices, grid_faces(top_w, top_h), image, norm, upto_layer, h)
    removed = sum(
        dequantize(removed_q[k][None], layers[k][2])[0] for k in range(n_layers) if k in present
    )
    vertices = vertices_from_image(layout, image, removed)
    return DecodedModel(kind, vertices, layout.faces, image, norm, upto_layer, h)


def add_layer(total: np.ndarray, quantized: np.ndarray, ranges: Mapping) -> None:
    """``total += upsample(dequantize(quantized, ranges))``, a few rows at a time.

    ``total : (H, W, 3) float64`` is the composed image so far, ``quantized :
    (h, w, 3) uint16`` one layer as decoded, ``ranges`` its checked
    ``{"min", "max"}``.  The same sums as :func:`sgi.codec.layers.compose`
    (each pixel's value is computed the same way), without its whole-image
    temporaries: dequantizing and upsampling a layer took about 150 bytes a
    pixel of the top image.
    """
    H, W = total.shape[:2]
    h, w = quantized.shape[:2]
    low = np.asarray(ranges["min"], dtype=np.float64)
    high = np.asarray(ranges["max"], dtype=np.float64)
    rows = max(1, COMPOSE_CHUNK_PIXELS // W)
    if (h, w) == (H, W):
        for r0 in range(0, H, rows):
            total[r0 : r0 + rows] += dequantize_values(quantized[r0 : r0 + rows], low, high)
        return
    layer = dequantize_values(quantized, low, high)
    j = np.arange(W)
    for r0 in range(0, H, rows):
        # layers.grid_uv's (u, v) of these rows: u = j / W, v = i / (H - 1).
        i, jj = np.meshgrid(np.arange(r0, min(r0 + rows, H)), j, indexing="ij")
        uv = np.stack([jj.ravel() / W, i.ravel() / (H - 1)], axis=1)
        total[r0 : r0 + rows] += sample_bilinear(layer, uv).reshape(-1, W, 3)


def vertices_from_image(layout: Layout, image: np.ndarray, removed: np.ndarray) -> np.ndarray:
    """Every input vertex ``(n, 3)`` from the composed ``image`` and the cut-disk ``removed``.

    The cylinder's vertices are sampled bilinearly at their (u, v), a chunk
    of vertices at a time (the samples' temporaries are about 150 bytes a
    vertex); as :func:`reconstruct_vertices` does, value for value.
    """
    out = np.empty((layout.n_vertices, 3))
    kept, uv = layout.kept, layout.vertex_uv
    for a in range(0, len(kept), COMPOSE_CHUNK_PIXELS):
        b = a + COMPOSE_CHUNK_PIXELS
        out[kept[a:b]] = sample_bilinear(image, uv[a:b])
    out[layout.removed] = removed
    return out


def evaluate(original: Mesh, decoded: DecodedModel) -> dict:
    """d_r, d_H, PSNR and 10 log10(1/d_H) of a decode against the mesh it came from.

    Both in the original's unit cube (the decode's vertices are mapped through
    the stored normalization first, so a model decoded from another file's
    normalization is still compared fairly).  Raises :class:`ContainerError`
    if the connectivity differs.
    """
    reference, faces = original.unit_vertices, original.faces
    if decoded.vertex_order == "draco" and original.n_vertices == len(decoded.vertices):
        # The decode is in Draco's order: put the original in it too.
        order, faces = connectivity.draco_order(reference, faces)
        reference = reference[order]
    if original.n_vertices != len(decoded.vertices) or not np.array_equal(faces, decoded.faces):
        raise ContainerError(
            "the model was not encoded from this mesh (vertex count or faces differ)"
        )
    mine = original.normalization.to_unit(decoded.normalization.from_unit(decoded.vertices))
    return compare(reference, mine, faces)
