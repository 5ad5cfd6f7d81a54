"""``sgi study table1 MESH --out DIR``: loss and protection, the paper's Table 1.

GI 256 x 256 against a 3-layer SGI 128/128/256, at total budgets Q (source and
parity together) of 0.40-0.55 bits per pixel over 65,536 pixels, through
Gilbert-Elliott loss of 2-20 % (mean burst ``--burst``), with equal (EEP) and
unequal (UEP) Reed-Solomon protection.  Per cell:

1. *Source rate.*  Every codec is encoded once at each source rate of a grid
   (``--source-bpp``) by :func:`sgi.codec.model.encode_model` (the SGI's split
   search, in the table's measure: the normal angle, or d_H; the GI with
   ``--gi-quality-layers`` JPEG 2000 quality layers, one tile-part each) and
   cut into units by the stream's packetizer
   (:class:`sgi.transport.streaming.StreamableModel`: main headers and
   tile-parts, COM markers stripped), whose manifest the study decodes from.
   The units are gathered into *groups*, the classes protected unequally
   (:func:`protection_groups`): the SGI layers, or with ``--sgi-quality-layers``
   above 1 their quality layers; the GI's quality layers.
2. *R_i.*  The distortion reductions are measured, not modelled: ``D_i`` is
   the distortion (the RMS normal angle, or d_H) of the decode of groups 1..i,
   ``D_0`` that of nothing at all (d_H: every Laplacian vector zero, d_H =
   rms |K v|), ``R_i = D_{i-1} - D_i``.  UEP keeps the base layer
   (:data:`sgi.transport.uep.DEFAULT_MAX_BASE_LOSS`).
3. *Protection.*  The block is ``N = Q // M`` packets of ``M = --packet-size``
   bytes.  For every source rate that fits, UEP is
   :func:`sgi.transport.uep.allocate_unequal_protection` and EEP
   :func:`sgi.transport.uep.allocate_equal_protection` at the cell's channel;
   the source rate of the largest expected reduction (least expected d_H, the
   paper's objective) is kept, separately for each scheme.  Every unit gets its
   group's ``w`` and the block is laid out as the stream lays out its blocks
   (:func:`sgi.transport.streaming.block_layout`).
4. *Simulation.*  ``--runs`` seeded loss patterns of the N packets (the same
   patterns for both codecs and schemes of a cell: common random numbers);
   each gives the surviving units (:func:`sgi.transport.streaming.surviving_units`:
   those of runs with ``w`` packets, and those whose rows all arrived), decoded
   with concealment by the client's decoder
   (:func:`sgi.transport.streaming.decode_units`) and measured.  A decode
   depends only on the set of surviving units, so decodes are memoized by it.

The cell is the mean quality over the runs in ``--measure``, with its
standard deviation and the fraction of runs that lost layer 1 (nothing
shown).  The default measure is the normal angle, 20 log10(pi / RMS angle
between the normals at closest points) of
:func:`sgi.codec.metrics.surface_distance` (4,000 samples a side, seed 0),
the one measure that passed every check of ``python -m bench.quality``;
nothing shown scores the angle to a random direction
(:data:`NOTHING_NORMAL_RMS`, 5.3 dB).  Every cell also reports the paper's
10 log10(1/d_H) (nothing shown: d_H of nothing) and PSNR (20 log10(1/d_r)),
so the table can be read in the paper's own measure.  The allocation's
``R_i`` (step 2) are differences of the figure the table averages (the
measure in dB), so that the allocation maximizes the expected table figure,
unless ``--objective`` says otherwise (``--objective d_H`` is the paper's
section 6.1).  Packets
are small because the budgets are: 0.40 bpp is 3,277 bytes in all, so the
default ``M = 64`` bytes gives N = 51..70 packets (N must be 2..255), enough
packets for the loss rate to mean something.

Writes ``table1.csv`` (one row per cell), ``table1.md`` (the paper's layout:
EEP and UEP blocks, a row per budget and codec, a column per loss rate) and
``table1.png`` (quality against loss rate, one panel per budget).
"""

from __future__ import annotations

import csv
import io
import math
import time

import numpy as np

from sgi.codec import jp2k
from sgi.codec import model as codec
from sgi.codec.conceal import METHODS as CONCEAL_METHODS
from sgi.codec.constants import JP2K_DEFAULT_TILE_SIZE
from sgi.codec.metrics import (
    cotangent_laplacian_vectors,
    curvature_db,
    mean_curvature_error,
    psnr,
    rms_error,
    surface_distance,
)
from sgi.errors import CodecError, SGIError
from sgi.files import check_output_dir, staged_output
from sgi.progress import Progress
from sgi.transport import streaming, uep
from sgi.transport.channel import GilbertElliott

DEFAULT_BPP = (0.40, 0.45, 0.50, 0.55)
DEFAULT_LOSS = (0.02, 0.05, 0.12, 0.20)
#: Tolerances of the SGI's layers, reachable with 1000 eigenfunctions on all three
#: meshes (m = 268 / 671 on spot, 259 / 960 on armadillo, 255 / 760 on nefertiti).
#: Measured on spot (SGI 128/128/256, 128-pixel tiles, no loss), 10 log10(1/d_H)
#: at 2048 / 3277 source bytes: 22.71 / 23.50 dB, against 22.05 / 22.66 with
#: (0.04, 0.015) and 22.19 / 22.82 with (0.03, 0.012); GI 256: 21.47 / 23.27.
DEFAULT_TOLERANCES = (0.02, 0.012)
DEFAULT_PACKET_SIZE = 64
DEFAULT_SOURCE_BPP = tuple(round(0.15 + 0.025 * k, 3) for k in range(17))  # 0.15 .. 0.55
SCHEMES = ("EEP", "UEP")
#: The quality measures a cell is reported in (``--measure`` picks the table's and
#: the allocation's): "normal", 20 log10(pi / RMS normal angle) at closest points
#: (:func:`sgi.codec.metrics.surface_distance`), the one measure that passed every
#: check of ``python -m bench.quality``; "d_H", the paper's 10 log10(1 / d_H).
MEASURES = ("normal", "d_H")
DEFAULT_MEASURE = "normal"
#: Surface samples a side for the normal angle, drawn with seed 0 for every decode.
NORMAL_SAMPLES = 4000
#: RMS angle (radians) between a normal and a uniformly random direction,
#: sqrt((pi^2 - 4) / 2): the normal error of "nothing shown" (layer 1 lost).
NOTHING_NORMAL_RMS = math.sqrt((math.pi**2 - 4.0) / 2.0)
CSV_FIELDS = (
    "mesh",
    "codec",
    "scheme",
    "bpp",
    "loss",
    "burst",
    "budget_bytes",
    "n_packets",
    "packet_size",
    "source_bpp",
    "source_bytes",
    "group_bytes",
    "source_rows",
    "used_bytes",
    "lossless_db",
    "expected_cost",
    "mean_db",
    "std_db",
    "min_db",
    "mean_psnr_db",
    "std_psnr_db",
    "measure",
    "mean_normal_db",
    "std_normal_db",
    "mean_dh_db",
    "std_dh_db",
    "layer1_lost",
    "layer1_loss_probability",
    "concealed",
    "runs",
    "distinct_decodes",
)


def register(studies) -> None:
    """Add ``table1`` to the ``sgi study`` subcommands."""
    from sgi.tools.arguments import add_cache_argument
    from sgi.tools.param import add_cut_arguments

    p = studies.add_parser(
        "table1",
        help="loss and protection: GI against SGI under EEP and UEP (the paper's Table 1)",
        description=(
            "Encode MESH as GI 256x256 and as a 3-layer SGI 128/128/256, protect each with "
            "equal and unequal Reed-Solomon protection at every total budget (source and FEC "
            "bits per pixel of the top layer), send the block through seeded Gilbert-Elliott "
            "loss and measure 10 log10(1/d_H) of the decodes, concealing lost slices. Writes "
            "table1.csv, table1.md and table1.png into --out."
        ),
    )
    add_cut_arguments(p)
    p.add_argument("--out", required=True, metavar="DIR", help="directory for CSV, table, plot")
    p.add_argument(
        "--bpp",
        type=float,
        nargs="+",
        default=list(DEFAULT_BPP),
        help="total budgets, source and FEC, in bits per pixel (default 0.40 0.45 0.50 0.55)",
    )
    p.add_argument(
        "--loss",
        type=float,
        nargs="+",
        default=list(DEFAULT_LOSS),
        help="packet loss rates, fractions (default 0.02 0.05 0.12 0.20)",
    )
    p.add_argument("--burst", type=float, default=2.0, help="mean loss burst length (default 2)")
    p.add_argument("--runs", type=int, default=200, help="loss realizations per cell (default 200)")
    p.add_argument("--seed", type=int, default=0, help="seed of the loss patterns (default 0)")
    p.add_argument(
        "--packet-size",
        type=int,
        default=DEFAULT_PACKET_SIZE,
        help=f"payload bytes per packet M; N = budget // M (default {DEFAULT_PACKET_SIZE})",
    )
    p.add_argument(
        "--tolerances",
        type=float,
        nargs=2,
        default=list(DEFAULT_TOLERANCES),
        metavar=("EPS1", "EPS2"),
        help="the SGI's layer tolerances, unit-cube units (default 0.02 0.012)",
    )
    p.add_argument("--gi-size", type=int, default=256, help="GI resolution N x N (default 256)")
    p.add_argument(
        "--sgi-sizes",
        type=int,
        nargs=3,
        default=[128, 128, 256],
        metavar=("R1", "R2", "R3"),
        help="the SGI layers' resolutions (default 128 128 256)",
    )
    p.add_argument(
        "--gi-quality-layers",
        type=int,
        default=3,
        help="JPEG 2000 quality layers of the GI, its UEP groups (default 3)",
    )
    p.add_argument(
        "--sgi-quality-layers",
        type=int,
        default=1,
        help="JPEG 2000 quality layers of every SGI layer; above 1 each is a UEP group of its "
        "own (default 1: the groups are the SGI layers, as in the paper)",
    )
    p.add_argument(
        "--source-bpp",
        type=float,
        nargs="+",
        default=list(DEFAULT_SOURCE_BPP),
        help="source rates tried, bits per pixel (default 0.15 to 0.55 in steps of 0.025)",
    )
    p.add_argument("--tile-size", type=int, default=JP2K_DEFAULT_TILE_SIZE, help="JPEG 2000 tiles")
    p.add_argument("--split-steps", type=int, default=4, help="SGI split search steps (default 4)")
    p.add_argument(
        "--conceal",
        choices=("default", *CONCEAL_METHODS),
        default="default",
        help="concealment of lost slices (default: harmonic on every layer)",
    )
    p.add_argument(
        "--measure",
        choices=MEASURES,
        default=DEFAULT_MEASURE,
        help="the quality the table and the plot show: normal = 20 log10(pi / RMS normal "
        "angle at closest points, 4,000 samples a side; default), d_H = the paper's "
        "10 log10(1/d_H); every cell reports both",
    )
    p.add_argument(
        "--objective",
        choices=("measure", "d_H", "db", "d_r", "normal", "normal_db"),
        default="measure",
        help="what the allocation minimizes in expectation: measure = minus the figure the "
        "table averages, in dB (default: normal_db, or db with --measure d_H), d_H (the paper's "
        "section 6.1), db = -10 log10(1/d_H), d_r, normal = the RMS normal angle, normal_db = "
        "-20 log10(pi / angle)",
    )
    p.add_argument("--m-max", type=int, help="eigenfunctions to compute (default as `sgi encode`)")
    add_cache_argument(p)
    p.set_defaults(func=run)


def _objective(args) -> str:
    """The allocation's cost: ``--objective``, with "measure" the table's own dB figure."""
    if args.objective == "measure":
        return "normal_db" if args.measure == "normal" else "db"
    return args.objective


def _check_args(args) -> None:
    bad = []
    if any(not (math.isfinite(b) and 0 < b <= 8) for b in args.bpp):
        bad.append(f"--bpp must be in (0, 8], got {args.bpp}")
    if any(not 0 < x < 1 for x in args.loss):
        bad.append(f"--loss must be fractions in (0, 1), got {args.loss}")
    if not (math.isfinite(args.burst) and args.burst >= 1):
        bad.append(f"--burst must be >= 1, got {args.burst}")
    if not 1 <= args.runs <= 1_000_000:
        bad.append(f"--runs must be 1..1000000, got {args.runs}")
    for flag, value in (("gi", args.gi_quality_layers), ("sgi", args.sgi_quality_layers)):
        if not 1 <= value <= 8:
            bad.append(f"--{flag}-quality-layers must be 1..8, got {value}")
    if any(not (math.isfinite(b) and b > 0) for b in args.source_bpp):
        bad.append(f"--source-bpp must be positive, got {args.source_bpp}")
    if not 1 <= args.split_steps <= 16:
        bad.append(f"--split-steps must be 1..16, got {args.split_steps}")
    sizes = [args.gi_size, *args.sgi_sizes]
    if any(not 8 <= s <= 4096 for s in sizes):
        bad.append(f"resolutions must be 8..4096, got {sizes}")
    if args.tile_size < 0:
        bad.append(f"--tile-size must be >= 0, got {args.tile_size}")
    if bad:
        raise SGIError("; ".join(bad))
    pixels = max(args.gi_size**2, max(args.sgi_sizes) ** 2)
    for bpp in args.bpp:
        streaming.choose_block(_budget(bpp, pixels), packet_size=args.packet_size)
    for loss in args.loss:
        GilbertElliott.from_loss_and_burst(loss, args.burst)


def _budget(bpp: float, pixels: int) -> int:
    return int(round(bpp * pixels / 8.0))


# --------------------------------------------------------------------------- #
# Encodings, their units and groups


def protection_groups(
    container: codec.Container, manifest: streaming.Manifest, by_quality_layer: bool
) -> tuple[np.ndarray, ...]:
    """The classes the study protects unequally, as unit ids of ``manifest``.

    ``by_quality_layer=False``: one group per sent layer (its main header and
    tile-parts).  True: one group per (layer, JPEG 2000 quality layer), group
    ``q`` holding tile-part ``q`` of every tile, the first also the main header;
    this needs codestreams coded with one tile-part per quality layer
    (``layer_tile_parts``), else :class:`CodecError`.  Order: layer by layer,
    quality layer by quality layer, tiles ascending within a group.
    """
    groups = []
    parts = manifest.unit_parts
    for k in manifest.sent_layers:
        ids = manifest.layer_units(k)
        if not by_quality_layer:
            groups.append(ids)
            continue
        tiles = manifest.unit_tiles[ids]
        layers = jp2k.Codestream.parse(container.section(f"layer{k + 1}")).quality_layers
        per_tile = np.bincount(tiles[tiles >= 0])
        if layers > 1 and np.any(per_tile[per_tile > 0] != layers):
            raise CodecError(
                f"layer {k + 1} has {layers} quality layers but not one tile-part per "
                "layer in every tile; encode it with layer_tile_parts"
            )
        for q in range(int(parts[ids].max()) + 1):
            members = ids[(tiles >= 0) & (parts[ids] == q)]
            members = members[np.argsort(manifest.unit_tiles[members], kind="stable")]
            groups.append(np.concatenate([ids[:1], members]) if q == 0 else members)
    return tuple(groups)


class Source:
    """One encoding of one codec at one source rate, cut into units, with memoized decodes."""

    def __init__(
        self,
        mesh,
        container: codec.Container,
        by_quality: bool,
        d_nothing: float,
        conceal,
        objective: str = "d_H",
        model: streaming.StreamableModel | None = None,
    ):
        """``model``: the units as a server streams them (default: cut from ``container``)."""
        self.mesh = mesh
        if model is None:
            model = streaming.StreamableModel.from_container("table1", container, side_units=False)
        self.payloads = tuple(u.data for u in model.units)
        self.manifest = streaming.Manifest.parse(model.manifest)
        self.groups = protection_groups(container, self.manifest, by_quality)
        self.d_nothing = d_nothing
        self.conceal = conceal
        self.memo: dict[frozenset, tuple[float, float, float, bool, bool]] = {}
        # D_i: decode of groups 1..i, whole (i = 0: nothing).
        prefixes = [
            self.decode(frozenset(int(u) for g in self.groups[:i] for u in g))
            for i in range(len(self.groups) + 1)
        ]
        self.levels = [d[0] for d in prefixes]
        self.levels_r = [d[1] for d in prefixes]
        self.levels_normal = [d[2] for d in prefixes]
        # What the allocation minimizes in expectation: d_H (the paper), -10 log10(1/d_H),
        # d_r or the RMS normal angle.
        levels = np.asarray(self.levels)
        self.costs = {
            "d_H": levels,
            "db": np.log10(levels) * 10.0,
            "d_r": np.asarray(self.levels_r),
            "normal": np.asarray(self.levels_normal),
            "normal_db": np.log10(np.asarray(self.levels_normal)) * 20.0,
        }[objective]
        # R_i = cost_{i-1} - cost_i.  A group that alone makes things worse (a coarse
        # decode can have a larger d_H than nothing at all) gets R_i = 0 here; the
        # source rate is still chosen by the exact expected cost (expected_cost).
        self.gains = np.clip(-np.diff(self.costs), 0.0, None)

    def expected_cost(self, decodable) -> float:
        """``sum_i P(exactly groups 1..i decodable) cost_i`` for P(groups 1..i) = ``decodable``."""
        p = np.concatenate([[1.0], np.asarray(decodable, dtype=np.float64), [0.0]])
        return float(np.dot(p[:-1] - p[1:], self.costs))

    @property
    def sizes(self) -> tuple[int, ...]:
        """Bytes per group."""
        return tuple(int(self.manifest.unit_sizes[g].sum()) for g in self.groups)

    @property
    def lossless_d_h(self) -> float:
        return self.levels[-1]

    def block(self, source_rows, n: int, size: int) -> tuple[np.ndarray, streaming.BlockLayout]:
        """The sent units in block order and their layout, every unit at its group's ``w``."""
        order = [g for g, w in zip(self.groups, source_rows, strict=True) if w]
        rows = [w for g, w in zip(self.groups, source_rows, strict=True) if w for _ in g]
        ids = np.concatenate(order)
        return ids, streaming.block_layout(self.manifest.unit_sizes[ids], rows, n, size)

    def decode(self, key: frozenset) -> tuple[float, float, float, bool, bool]:
        """``(d_H, d_r, normal RMS angle, layer 1 lost, anything concealed)`` of these units.

        With layer 1 lost nothing is shown: every vertex at the centroid, so the
        Laplacian vectors are zero (d_H = rms |K v|), d_r is the RMS radius and the
        normal angle that of a random direction (:data:`NOTHING_NORMAL_RMS`).
        """
        if key not in self.memo:
            units = {u: self.payloads[u] for u in key}
            partial = streaming.decode_units(self.manifest, units, self.conceal)
            V = self.mesh.unit_vertices
            if partial.decoded is None:
                radius = rms_error(V, np.broadcast_to(V.mean(axis=0), V.shape))
                self.memo[key] = (self.d_nothing, radius, NOTHING_NORMAL_RMS, True, False)
            else:
                d_h, d_r, normal = self.measure(partial)
                self.memo[key] = (d_h, d_r, normal, False, partial.pixels_concealed > 0)
        return self.memo[key]

    def measure(self, partial: streaming.PartialDecode) -> tuple[float, float, float]:
        """``(d_H, d_r, normal RMS angle)`` of a decode that has layer 1 (unit-cube units)."""
        decoded, V = partial.decoded, self.mesh.unit_vertices
        d_h = mean_curvature_error(V, decoded.vertices, self.mesh.faces)
        d_r = rms_error(V, decoded.vertices)
        normal = surface_distance(
            V,
            self.mesh.faces,
            decoded.vertices,
            decoded.faces,
            np.random.default_rng(0),
            samples=NORMAL_SAMPLES,
        )["normal_rms"]
        return d_h, d_r, normal


def _fractions(quality_layers: int) -> list[float]:
    """Cumulative byte shares of equal-sized JPEG 2000 quality layers."""
    return [(k + 1) / quality_layers for k in range(quality_layers)]


# --------------------------------------------------------------------------- #
# The study


def run(args):
    from sgi.codec.spectrum import DENSE_LIMIT, manifold_harmonics
    from sgi.tools.param import parameterize_from_args

    _check_args(args)
    check_output_dir(args.out)
    tile = args.tile_size or None
    gi_res = [(args.gi_size, args.gi_size)]
    sgi_res = [(s, s) for s in args.sgi_sizes]
    pixels = max(args.gi_size**2, max(args.sgi_sizes) ** 2)
    budgets = sorted(set(args.bpp))
    losses = sorted(set(args.loss))
    started = time.perf_counter()
    with staged_output(args.out) as scratch:
        mesh, param = parameterize_from_args(args)
        m = args.m_max or (mesh.n_vertices if mesh.n_vertices <= DENSE_LIMIT else 1000)
        progress = Progress("eigen-solve")
        basis = manifold_harmonics(
            mesh, min(m, mesh.n_vertices), cache_dir=args.cache_dir, progress=progress
        )
        progress.done(f"{basis.size} eigenpairs" + (" (cached)" if basis.cached else ""))
        prepared = {
            "GI": codec.prepare_model(mesh, param, gi_res),
            "SGI": codec.prepare_model(mesh, param, sgi_res, basis, args.tolerances),
        }
        V, F = mesh.unit_vertices, mesh.faces
        d_nothing = rms_error(cotangent_laplacian_vectors(V, F), np.zeros_like(V))
        conceal = None if args.conceal == "default" else args.conceal

        # 1-2. Every codec at every source rate that can fit the largest budget.
        top = max(_budget(b, pixels) for b in budgets)
        rates = sorted({r for r in args.source_bpp if _budget(r, pixels) <= top})
        sources: dict[str, list[tuple[float, Source]]] = {"GI": [], "SGI": []}
        failures = []
        progress = Progress("encode")
        for ci, name in enumerate(("GI", "SGI")):
            for ri, rate in enumerate(rates):
                target = _budget(rate, pixels)
                quality = args.gi_quality_layers if name == "GI" else args.sgi_quality_layers
                try:
                    enc = codec.encode_model(
                        prepared[name],
                        target,
                        tile,
                        split_steps=args.split_steps,
                        layer_fractions=_fractions(quality),
                        # The split that is best in the table's own measure.
                        objective="normal" if args.measure == "normal" else "d_H",
                    )
                    src = Source(
                        mesh,
                        codec.to_container(enc),
                        quality > 1,
                        d_nothing,
                        conceal,
                        _objective(args),
                    )
                except SGIError as exc:
                    failures.append({"codec": name, "source_bpp": rate, "error": str(exc)})
                else:
                    sources[name].append((rate, src))
                progress(ci * len(rates) + ri + 1, 2 * len(rates), f"{name} at {rate:g} bpp source")
        progress.done(f"{sum(len(s) for s in sources.values())} encodings")
        if not sources["GI"] or not sources["SGI"]:
            raise SGIError(f"no source rate could be encoded: {failures[:2]}")

        # 3-4. Allocation and simulation, cell by cell.
        rows = []
        progress = Progress("simulate")
        cells = len(budgets) * len(losses)
        for bi, bpp in enumerate(budgets):
            budget = _budget(bpp, pixels)
            n, size = streaming.choose_block(budget, packet_size=args.packet_size)
            for li, loss in enumerate(losses):
                channel = GilbertElliott.from_loss_and_burst(loss, args.burst)
                pmf = channel.loss_pmf(n)
                rng = np.random.default_rng([args.seed, bi, li])
                patterns = channel.sample_losses(rng, n, blocks=args.runs)
                for name in ("SGI", "GI"):
                    for scheme in SCHEMES:
                        row = _cell(sources[name], scheme, n, size, pmf, patterns, args.measure)
                        row.update(
                            mesh=args.mesh,
                            codec=name,
                            bpp=bpp,
                            loss=loss,
                            burst=args.burst,
                            budget_bytes=budget,
                        )
                        rows.append(row)
                progress(bi * len(losses) + li + 1, cells, f"{bpp:g} bpp, {loss:.0%} loss")
        progress.done(f"{len(rows)} cells")
        # Per codec and source rate: 10 log10(1/D_i) of the decodes of groups 1..i, i = 0..l.
        group_levels = {
            name: {
                f"{r:g}": {
                    "bytes": list(s.sizes),
                    "db": [curvature_db(d) for d in s.levels],
                    "normal_db": [normal_db(a) for a in s.levels_normal],
                }
                for r, s in sources[name]
            }
            for name in sources
        }
        bounds = drop_bounds(
            rows, group_levels, budgets, losses, args.burst, pixels, args.packet_size
        )
        _write_csv(scratch / "table1.csv", rows)
        table = _markdown(rows, budgets, losses, args) + _bounds_markdown(bounds)
        (scratch / "table1.md").write_text(table)
        _plot(scratch / "table1.png", rows, budgets, losses, str(args.mesh), args.measure, bounds)
    findings = _findings(rows, budgets, losses)
    by_measure = {m: _findings(in_measure(rows, m), budgets, losses) for m in MEASURES}
    if not args.json:  # the report: stdout (issue 16); the JSON is one with --json
        print(table)
    return {
        "mesh": args.mesh,
        "out": str(args.out),
        "files": ["table1.csv", "table1.md", "table1.png"],
        "runs": args.runs,
        "seed": args.seed,
        "burst": args.burst,
        "packet_size": args.packet_size,
        "measure": args.measure,
        "objective": _objective(args),
        "tolerances": list(args.tolerances),
        "quality_layers": {"GI": args.gi_quality_layers, "SGI": args.sgi_quality_layers},
        "d_H_nothing": d_nothing,
        "normal_nothing_rad": NOTHING_NORMAL_RMS,
        "group_levels_db": group_levels,
        "encode_failures": failures,
        "seconds": time.perf_counter() - started,
        "findings": findings,
        # The same counts read in each measure from the same cells (the split and
        # the allocation were chosen in --measure / --objective).
        "findings_by_measure": by_measure,
        # The drop target against what any protection of the same sources allows.
        "drop_bounds": bounds,
        "cells": rows,
    }


def normal_db(angle: float) -> float:
    """20 log10(pi / angle): the normal measure in dB (0 dB: every normal reversed)."""
    return 20.0 * math.log10(math.pi / angle)


def _meets_cap(alloc: uep.Allocation) -> bool:
    """Whether the base layer is lost with probability at most the UEP cap."""
    return 1.0 - alloc.decodable[0] <= uep.DEFAULT_MAX_BASE_LOSS + 1e-12


def _candidates(src: Source, scheme: str, n: int, size: int, pmf) -> list[uep.Allocation]:
    """The allocations of one source rate a cell chooses among by exact expected cost.

    EEP: the one equal allocation.  UEP: the section 6.1 optimum and, when it
    keeps the base layer within the cap, EEP's allocation too.  The optimum
    maximizes the expected gain with negative ``R_i`` clipped to 0 (a group
    that makes the decode worse), so its exact expected cost can exceed EEP's;
    with EEP's allocation among the candidates, UEP's expected cost is never
    above EEP's wherever EEP meets the cap (UEP's space holds every equal,
    capped allocation).  An empty list when the source does not fit the block.
    """
    out = []
    allocators = [uep.allocate_equal_protection]
    if scheme == "UEP":
        allocators.insert(0, uep.allocate_unequal_protection)
    for allocate in allocators:
        try:
            alloc = allocate(src.sizes, src.gains, n, packet_size=size, loss_pmf=pmf)
        except SGIError:
            continue  # this source rate does not fit the block
        if not any(alloc.source_rows):
            continue
        if scheme == "UEP" and allocate is uep.allocate_equal_protection and not _meets_cap(alloc):
            continue
        out.append(alloc)
    return out


def _cell(sources, scheme, n, size, pmf, patterns, measure: str = DEFAULT_MEASURE) -> dict:
    """Choose the source rate and protection of a cell, then simulate its runs."""
    best = None
    for rate, src in sources:
        for alloc in _candidates(src, scheme, n, size, pmf):
            cost = src.expected_cost(alloc.decodable)
            # UEP keeps the base layer: a source rate whose allocation meets the cap
            # beats any that cannot (uep drops the cap for a source where no safe w_1
            # fits; scorpion's one-group SGI then lost its base in 4.5 % of blocks).
            meets = scheme != "UEP" or _meets_cap(alloc)
            if best is None or (not meets, cost) < best[0]:
                best = ((not meets, cost), rate, src, alloc)
    if best is None:
        return {"scheme": scheme, "n_packets": n, "packet_size": size, "runs": 0}
    (_, cost), rate, src, alloc = best
    sim = simulate(src, [src.block(alloc.source_rows, n, size)], patterns)
    dh_db, normal, psnr_db = sim["dh_db"], sim["normal_db"], sim["psnr_db"]
    lost, concealed = int(sim["layer1_lost"].sum()), int(sim["concealed"].sum())
    quality = normal if measure == "normal" else dh_db
    runs = len(patterns)

    def std(x):
        return float(x.std(ddof=1)) if runs > 1 else 0.0

    lossless = src.levels_normal[-1] if measure == "normal" else src.lossless_d_h
    return {
        "scheme": scheme,
        "n_packets": n,
        "packet_size": size,
        "source_bpp": rate,
        "source_bytes": int(sum(src.sizes)),
        "group_bytes": "/".join(str(s) for s in src.sizes),
        "source_rows": "/".join(str(w) for w in alloc.source_rows),
        "used_bytes": alloc.used_bytes,
        "lossless_db": normal_db(lossless) if measure == "normal" else curvature_db(lossless),
        "expected_cost": cost,
        "measure": measure,
        "mean_db": float(quality.mean()),
        "std_db": std(quality),
        "min_db": float(quality.min()),
        "mean_psnr_db": float(psnr_db.mean()),
        "std_psnr_db": std(psnr_db),
        "mean_normal_db": float(normal.mean()),
        "std_normal_db": std(normal),
        "mean_dh_db": float(dh_db.mean()),
        "std_dh_db": std(dh_db),
        "layer1_lost": lost / runs,
        # Exactly, from the Gilbert-Elliott law (the runs above are its sample).
        "layer1_loss_probability": 1.0 - alloc.decodable[0],
        "concealed": concealed / runs,
        "runs": runs,
        "distinct_decodes": len(src.memo),
        # Run by run (the same loss patterns for every codec and scheme of a cell:
        # the paired differences of the findings).
        "run_normal_db": normal.tolist(),
        "run_dh_db": dh_db.tolist(),
    }


def simulate(src: Source, blocks, patterns: np.ndarray) -> dict[str, np.ndarray]:
    """Every loss pattern's decode, measured: a cell's simulation, over any blocks.

    ``blocks`` are ``(unit ids, BlockLayout)`` in send order (a cell has one;
    ``sgi sweep --simulate`` passes a server's first pass), ``patterns`` a
    ``(runs, packets) bool`` array, True where a packet is lost, the blocks'
    packets one after another.  Each run's surviving units
    (:func:`sgi.transport.streaming.surviving_units`) are decoded with
    concealment and measured by :meth:`Source.decode`.  Returns ``(runs,)``
    arrays: ``dh_db`` (10 log10(1/d_H)), ``normal_db``, ``psnr_db`` (layer 1
    lost: the figures of nothing shown), ``layer1_lost`` and ``concealed``.
    """
    patterns = np.asarray(patterns, dtype=bool)
    total = sum(layout.n_packets for _, layout in blocks)
    if patterns.ndim != 2 or patterns.shape[1] != total:
        raise SGIError(f"loss patterns of shape {patterns.shape} for blocks of {total} packets")
    out: dict[str, list] = {k: [] for k in ("dh_db", "normal_db", "psnr_db")}
    out |= {"layer1_lost": [], "concealed": []}
    for pattern in patterns:
        alive, start = [], 0
        for ids, layout in blocks:
            got = ~pattern[start : start + layout.n_packets]
            alive += np.asarray(ids)[streaming.surviving_units(layout, got)].tolist()
            start += layout.n_packets
        d_h, d_r, angle, first_lost, hidden = src.decode(frozenset(alive))
        out["dh_db"].append(curvature_db(d_h))
        out["normal_db"].append(normal_db(angle))
        out["psnr_db"].append(psnr(d_r))
        out["layer1_lost"].append(first_lost)
        out["concealed"].append(hidden)
    return {k: np.asarray(v) for k, v in out.items()}


# --------------------------------------------------------------------------- #
# What any protection could give: the drop target's bound


def rd_points(levels: dict, key: str) -> np.ndarray:
    """A codec's operational rate-distortion points from the study's ``group_levels_db``.

    ``levels`` maps a source rate to ``{"bytes": (l,) group bytes, key: (l + 1,)
    dB of the decodes of groups 1..i}``; every prefix of every source is a
    source of its own (send only those groups).  Returns ``(k, 2) float64``
    rows ``(source bytes, dB)``, ``(0, dB of nothing shown)`` among them.
    """
    out = []
    for level in levels.values():
        cum = np.concatenate([[0], np.cumsum(level["bytes"])])
        out += [(float(b), float(q)) for b, q in zip(cum, level[key], strict=True)]
    return np.asarray(out, dtype=np.float64)


def rd_upper_hull(points) -> np.ndarray:
    """The least concave majorant of ``q(b) = max {dB_j : bytes_j <= b}``, as its vertices.

    ``points`` : ``(k, 2)`` rows ``(bytes, dB)``, one of them at 0 bytes.  A
    source may always send fewer bytes, so the best quality is non-decreasing
    in bytes; its concave majorant is the upper hull of the points up to the
    best one, flat after it.  Returns ``(h, 2)`` vertices, bytes increasing,
    dB non-decreasing; evaluate with ``np.interp`` (flat beyond the last).
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2 or not np.any(pts[:, 0] == 0):
        raise SGIError(f"rate-distortion points must be (k, 2) with one at 0 bytes, got {pts}")
    pts = pts[np.lexsort((-pts[:, 1], pts[:, 0]))]
    best = int(np.argmax(pts[:, 1]))  # the first (fewest bytes) of the best quality
    hull: list[tuple[float, float]] = []
    for x, y in pts[: best + 1]:
        if hull and x == hull[-1][0]:
            continue  # equal bytes: the first kept is the best (sorted by -dB)
        while len(hull) >= 2:
            (x0, y0), (x1, y1) = hull[-2], hull[-1]
            if (y1 - y0) * (x - x0) <= (y - y0) * (x1 - x0):
                hull.pop()  # (x1, y1) on or below the chord
            else:
                break
        hull.append((float(x), float(y)))
    return np.asarray(hull)


def loss_bound(
    points, budget_bytes: float, loss: float, loss_pmf=None, packet_size: int | None = None
) -> dict:
    """The best mean quality any protection of this source could give at ``loss``.

    *Capacity bound* (``capacity_db``): an ideal erasure code with no loss at
    all of what it sends, carrying at most the channel's capacity ``(1 - loss)
    x budget`` source bytes: the concave majorant of the source's own
    rate-distortion curve (:func:`rd_upper_hull`) there.  *Block bound*
    (``block_db``, with ``loss_pmf`` over ``0..N`` lost and ``packet_size``
    ``M``): an ideal embedded source in one block, where the ``N - m``
    packets that arrive carry ``(N - m) M`` source bytes, ``sum_m p(m)
    hull((N - m) M)``.  Both bound the mean dB of every scheme whose decode
    from ``K`` received packets is at most the source's best at ``K M``
    bytes; the block bound is the tighter (Jensen, the hull being concave,
    and ``E[N - m] M = (1 - loss) N M <= (1 - loss) x budget`` for a
    stationary start).  dB in the points' measure.
    """
    hull = rd_upper_hull(points)
    capacity = (1.0 - loss) * budget_bytes
    out = {"capacity_bytes": capacity, "capacity_db": float(np.interp(capacity, *hull.T))}
    if loss_pmf is not None:
        pmf = np.asarray(loss_pmf, dtype=np.float64)
        received = (pmf.size - 1 - np.arange(pmf.size)) * packet_size
        out["block_db"] = float(pmf @ np.interp(received, *hull.T))
    return out


def pet_bound(points, loss_pmf, packet_size: int, max_base_loss: float | None = None) -> float:
    """The best mean quality of unequal protection of an ideal embedded source in one block.

    Priority encoding in one block of ``N`` packets of ``M = packet_size``
    bytes: column ``c`` (one byte of every packet) carries ``w_c`` source
    bytes that decode once ``K >= w_c`` packets arrive, whatever ``K`` turns
    out to be.  With the columns in order of ``w_c`` (non-decreasing: more
    protected first), ``K`` packets decode the first ``D(K) = sum_{w_c <= K}
    w_c`` bytes of an embedded source whose quality at ``b`` bytes is the
    rate-distortion hull (:func:`rd_upper_hull`), and the mean quality is
    ``h(0) + sum_c (h(B_c) - h(B_{c-1})) P(K >= w_c)`` for ``B_c`` the bytes
    of columns ``1..c``.  Maximized exactly by dynamic programming over
    columns with state ``(w_c, B_c)``; at most ``M`` columns.  No scheme that
    decodes its first ``b_k`` bytes from any ``k`` packets does better (such a
    scheme obeys the priority-encoding bound, ``sum_k (b_k - b_{k-1}) N / k
    <= N M``, which these columns meet with equality).  ``max_base_loss``:
    the bytes of the smallest real decode (the fewest bytes of any point but
    nothing) go in columns lost with probability at most this, when any level is
    (the unequal allocation's cap).  ``loss_pmf``: ``(N + 1,)`` law of lost
    packets.  dB in the points' measure.
    """
    hull = rd_upper_hull(points)
    pts = np.asarray(points, dtype=np.float64)
    pmf = np.asarray(loss_pmf, dtype=np.float64)
    n = pmf.size - 1
    levels = np.arange(1, n + 1)
    p_decode = np.cumsum(pmf)[n - levels]  # P(K >= w)
    top = packet_size * n
    h = np.interp(np.arange(top + 1), *hull.T)
    safe = np.ones(n, dtype=bool)
    positive = pts[pts[:, 0] > 0, 0]
    base = positive.min() if positive.size else 0.0
    if max_base_loss is not None and np.any(1.0 - p_decode <= max_base_loss + 1e-12):
        safe = 1.0 - p_decode <= max_base_loss + 1e-12
    below_base = np.arange(top + 1) < base
    # run[w - 1, B]: the best value with the last column at level <= w and B bytes.
    run = np.full((n, top + 1), -np.inf)
    run[:, 0] = h[0]
    best = h[0]
    for _ in range(packet_size):
        value = np.full((n, top + 1), -np.inf)
        for i, w in enumerate(levels):
            v = run[i, : top + 1 - w] + (h[w:] - h[:-w]) * p_decode[i]
            if not safe[i]:
                v = np.where(below_base[: top + 1 - w], -np.inf, v)
            value[i, w:] = v
        best = max(best, float(value.max()))
        run = np.maximum.accumulate(value, axis=0)
    return best


#: The paper's drop target: UEP-SGI loses less than this from the first loss rate to the last.
DROP_TARGET_DB = 0.2


def drop_bounds(rows, levels: dict, budgets, losses, burst: float, pixels: int, size: int):
    """Per codec, budget and measure: the measured UEP drop against what any protection allows.

    ``levels`` is the study's ``group_levels_db``.  ``bound_drop_db`` is the
    measured UEP figure at the first loss rate minus the capacity bound at the
    last (:func:`loss_bound`): when it exceeds :data:`DROP_TARGET_DB`, no
    protection of this source at this budget keeps the first rate's measured
    figure within the target at the last rate (``target_feasible`` False).
    ``allocator_gap_db`` is how far the measured figure at the last rate is
    below the block bound there; ``pet_*`` the same against :func:`pet_bound`
    (the best unequal protection of an ideal embedded source in the cell's
    block), which no forward-only priority encoding of the block can beat.
    ``nothing_is_best``: the measure scores nothing shown at least as well as
    every decode (d_H can), so the bounds are nothing's figure.
    """
    lo, hi = losses[0], losses[-1]
    out = []
    for measure in MEASURES:
        key = "normal_db" if measure == "normal" else "db"
        cells = in_measure(rows, measure)
        for name in ("SGI", "GI"):
            points = rd_points(levels[name], key)
            for bpp in budgets:
                budget = _budget(bpp, pixels)
                n, m = streaming.choose_block(budget, packet_size=size)
                a, b = (_lookup(cells, name, "UEP", bpp, x) for x in (lo, hi))
                if not (a and b and a.get("runs") and b.get("runs")):
                    continue
                law = {x: GilbertElliott.from_loss_and_burst(x, burst).loss_pmf(n) for x in losses}
                at_lo, at_hi = (loss_bound(points, budget, x, law[x], m) for x in (lo, hi))
                bound_drop = a["mean_db"] - at_hi["capacity_db"]
                pet = {x: pet_bound(points, law[x], m, uep.DEFAULT_MAX_BASE_LOSS) for x in (lo, hi)}
                out.append(
                    {
                        "codec": name,
                        "bpp": bpp,
                        "measure": measure,
                        "budget_bytes": budget,
                        "loss_first": lo,
                        "loss_last": hi,
                        "measured_first_db": a["mean_db"],
                        "measured_last_db": b["mean_db"],
                        "measured_drop_db": a["mean_db"] - b["mean_db"],
                        "capacity_bound_first_db": at_lo["capacity_db"],
                        "capacity_bound_last_db": at_hi["capacity_db"],
                        "block_bound_first_db": at_lo["block_db"],
                        "block_bound_last_db": at_hi["block_db"],
                        "capacity_bytes_last": at_hi["capacity_bytes"],
                        "bound_drop_db": bound_drop,
                        "target_feasible": bound_drop < DROP_TARGET_DB,
                        "allocator_gap_db": at_hi["block_db"] - b["mean_db"],
                        # Unequal protection of an ideal embedded source, the cap kept.
                        "pet_bound_first_db": pet[lo],
                        "pet_bound_last_db": pet[hi],
                        "pet_bound_drop_db": a["mean_db"] - pet[hi],
                        "target_feasible_pet": a["mean_db"] - pet[hi] < DROP_TARGET_DB,
                        "pet_gap_db": pet[hi] - b["mean_db"],
                        # d_H can score nothing shown above every decode: then every
                        # bound is nothing's figure, and says nothing about protection.
                        "nothing_is_best": bool(points[:, 1].max() <= points[0, 1]),
                    }
                )
    return out


def _write_csv(path, rows) -> None:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=CSV_FIELDS, extrasaction="ignore")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: row.get(k, "") for k in CSV_FIELDS})
    path.write_text(buf.getvalue())


def _lookup(rows, name, scheme, bpp, loss):
    for r in rows:
        if (r["codec"], r["scheme"], r["bpp"], r["loss"]) == (name, scheme, bpp, loss):
            return r
    return None


def _markdown(rows, budgets, losses, args) -> str:
    head = "| {} bpp | " + " | ".join(f"{x:.0%}" for x in losses) + " |"
    rule = "|---|" + "---|" * len(losses)
    out = [
        f"Table 1 on {args.mesh}: mean {MEASURE_LABELS[args.measure]} over {args.runs} runs "
        f"(± std; lost: runs that lost layer 1), Gilbert-Elliott mean burst {args.burst:g}, "
        f"packets of {args.packet_size} bytes, seed {args.seed}.",
        "",
    ]
    other = "d_H" if args.measure == "normal" else "normal"
    other_mean, other_std = (
        ("mean_dh_db", "std_dh_db")
        if other == "d_H"
        else (
            "mean_normal_db",
            "std_normal_db",
        )
    )
    blocks = [(s, "mean_db", "std_db", True) for s in SCHEMES]
    blocks += [(f"{s} {other}", other_mean, other_std, False) for s in SCHEMES]
    blocks += [(f"{s} PSNR", "mean_psnr_db", "std_psnr_db", False) for s in SCHEMES]
    for title, mean, std, with_lost in blocks:
        if title == f"{SCHEMES[0]} {other}":
            out += [f"The same runs in {MEASURE_LABELS[other]}:", ""]
        if title == f"{SCHEMES[0]} PSNR":
            out += [
                "The same runs in PSNR = 20 log10(1/d_r) (nothing shown: every vertex at "
                "the centroid):",
                "",
            ]
        scheme = title.split()[0]
        out += [head.format(title), rule]
        for bpp in budgets:
            for name in ("SGI", "GI"):
                cells = []
                for loss in losses:
                    r = _lookup(rows, name, scheme, bpp, loss)
                    if r is None or not r.get("runs"):
                        cells.append("n/a")
                        continue
                    text = f"{r[mean]:.3f} ± {r[std]:.3f}"
                    cells.append(text + (f" (lost {r['layer1_lost']:.1%})" if with_lost else ""))
                out.append(f"| {bpp:.2f} ({name}) | " + " | ".join(cells) + " |")
        out.append("")
    return "\n".join(out)


def _bounds_markdown(bounds) -> str:
    """The drop target's bounds (:func:`drop_bounds`) as a table: measure, codec, budget."""
    if not bounds:
        return ""
    lo, hi = bounds[0]["loss_first"], bounds[0]["loss_last"]
    out = [
        f"Drop {lo:.0%} -> {hi:.0%} under UEP against what protection could give at {hi:.0%} "
        f"(target < {DROP_TARGET_DB} dB): capacity = the rate-distortion hull at (1 - loss) x "
        "budget, no loss of what is sent; ideal UEP = the best unequal protection of an ideal "
        "embedded source in the same block, base cap kept. Bound drop = measured at "
        f"{lo:.0%} - bound at {hi:.0%}.",
        "",
        f"| measure | codec | bpp | measured {lo:.0%} | measured {hi:.0%} | drop | capacity "
        f"{hi:.0%} | bound drop | ideal UEP {lo:.0%} | ideal UEP {hi:.0%} | bound drop |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for b in bounds:
        out.append(
            f"| {b['measure']} | {b['codec']} | {b['bpp']:.2f} | {b['measured_first_db']:.2f} | "
            f"{b['measured_last_db']:.2f} | {b['measured_drop_db']:.2f} | "
            f"{b['capacity_bound_last_db']:.2f} | {b['bound_drop_db']:.2f} | "
            f"{b['pet_bound_first_db']:.2f} | {b['pet_bound_last_db']:.2f} | "
            f"{b['pet_bound_drop_db']:.2f} |"
        )
    return "\n".join(out) + "\n"


MEASURE_LABELS = {
    "normal": "20 log10(pi / normal angle)",
    "d_H": "10 log10(1/d_H)",
}


def _plot(
    path, rows, budgets, losses, mesh_name, measure: str = DEFAULT_MEASURE, bounds=()
) -> None:
    """Mean quality against loss, one panel per budget, standard-error bars.

    ``bounds`` (:func:`drop_bounds`): the SGI's best unequal protection of an
    ideal embedded source at the first and last loss rate, dotted.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(
        1, len(budgets), figsize=(3.2 * len(budgets), 3.4), sharey=True, constrained_layout=True
    )
    axes = np.atleast_1d(axes)
    styles = {
        ("SGI", "UEP"): "o-",
        ("SGI", "EEP"): "o--",
        ("GI", "UEP"): "s-",
        ("GI", "EEP"): "s--",
    }
    for ax, bpp in zip(axes, budgets, strict=True):
        for (name, scheme), style in styles.items():
            pts = [_lookup(rows, name, scheme, bpp, x) for x in losses]
            xs = [100 * x for x, r in zip(losses, pts, strict=True) if r and r.get("runs")]
            ok = [r for r in pts if r and r.get("runs")]
            ys = [r["mean_db"] for r in ok]
            se = [r["std_db"] / math.sqrt(r["runs"]) for r in ok]
            runs = ok[0]["runs"] if ok else 0
            ax.errorbar(
                xs, ys, yerr=se, fmt=style, capsize=2, label=f"{name} {scheme} ({runs} runs)"
            )
        for b in bounds:
            if b["codec"] == "SGI" and b["bpp"] == bpp and b["measure"] == measure:
                ax.plot(
                    [100 * b["loss_first"], 100 * b["loss_last"]],
                    [b["pet_bound_first_db"], b["pet_bound_last_db"]],
                    ":",
                    color="0.4",
                    label="SGI bound: ideal UEP, same block",
                )
        ax.set(title=f"{bpp:.2f} bpp", xlabel="packet loss (%)")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel(f"mean {MEASURE_LABELS[measure]} (dB)")
    axes[-1].legend(fontsize=8)
    fig.suptitle(mesh_name, fontsize=9)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def in_measure(rows, measure: str) -> list[dict]:
    """The cells with ``mean_db`` / ``std_db`` those of ``measure`` (one of :data:`MEASURES`)."""
    key = "normal" if measure == "normal" else "dh"
    return [
        {
            **r,
            "mean_db": r[f"mean_{key}_db"],
            "std_db": r[f"std_{key}_db"],
            **({"run_db": r[f"run_{key}_db"]} if f"run_{key}_db" in r else {}),
        }
        if r.get("runs")
        else r
        for r in rows
    ]


def paired_difference(a: dict, b: dict) -> tuple[float, float]:
    """``(mean, standard error)`` of ``a - b`` over the runs of two cells of one cell's patterns.

    With the runs' values (``run_db``, in the table's measure) of both and
    equally many runs, the differences are paired run by run (the cells share
    their loss patterns: common random numbers) and the standard error is that
    of the paired differences, ``std(a_k - b_k) / sqrt(runs)``; otherwise the
    two means are treated as independent, ``hypot(se_a, se_b)``.
    """
    ra, rb = a.get("run_db"), b.get("run_db")
    if ra is not None and rb is not None and len(ra) == len(rb) >= 2:
        d = np.asarray(ra, float) - np.asarray(rb, float)
        return float(d.mean()), float(d.std(ddof=1) / math.sqrt(d.size))
    se = math.hypot(a["std_db"] / math.sqrt(a["runs"]), b["std_db"] / math.sqrt(b["runs"]))
    return a["mean_db"] - b["mean_db"], se


def _findings(rows, budgets, losses) -> dict:
    """The paper's three claims, cell by cell."""
    sgi_above, uep_ge, uep_within_2se, total_codec, total_scheme = [], [], [], 0, 0
    total_capped = capped_within_2se = expected_ge = 0
    for scheme in SCHEMES:
        for bpp in budgets:
            for loss in losses:
                s, g = (_lookup(rows, c, scheme, bpp, loss) for c in ("SGI", "GI"))
                if s and g and s.get("runs") and g.get("runs"):
                    total_codec += 1
                    if s["mean_db"] > g["mean_db"]:
                        sgi_above.append([scheme, bpp, loss])
    violations = []
    for name in ("SGI", "GI"):
        for bpp in budgets:
            for loss in losses:
                e, u = (_lookup(rows, name, sch, bpp, loss) for sch in SCHEMES)
                if e and u and e.get("runs") and u.get("runs"):
                    total_scheme += 1
                    diff, se = paired_difference(u, e)
                    eep_meets = e["layer1_loss_probability"] <= uep.DEFAULT_MAX_BASE_LOSS + 1e-12
                    total_capped += eep_meets
                    if diff >= -2 * se:
                        uep_within_2se.append([name, bpp, loss])
                        capped_within_2se += eep_meets
                    # Exactly, in the allocation's objective (the cell's measure in dB by
                    # default): rare losses 100 runs may not sample still count here.
                    expected_ge += u["expected_cost"] <= e["expected_cost"] + 1e-9
                    if u["mean_db"] >= e["mean_db"]:
                        uep_ge.append([name, bpp, loss])
                    else:
                        violations.append(
                            {
                                "codec": name,
                                "bpp": bpp,
                                "loss": loss,
                                "uep_minus_eep_db": diff,
                                "paired_se_db": se,
                                "within_2se": diff >= -2 * se,
                                # Exactly, from the Gilbert-Elliott law: the risk EEP took.
                                "eep_layer1_loss_probability": e["layer1_loss_probability"],
                                "uep_layer1_loss_probability": u["layer1_loss_probability"],
                                "eep_meets_cap": eep_meets,
                                "expected_cost_uep_minus_eep": u["expected_cost"]
                                - e["expected_cost"],
                            }
                        )
    drops = []
    for name in ("SGI", "GI"):
        for bpp in budgets:
            lo, hi = (_lookup(rows, name, "UEP", bpp, x) for x in (losses[0], losses[-1]))
            if lo and hi and lo.get("runs") and hi.get("runs"):
                drop = lo["mean_db"] - hi["mean_db"]
                drops.append({"codec": name, "bpp": bpp, "drop_db": drop, "below_0.2": drop < 0.2})
    return {
        "sgi_above_gi_cells": f"{len(sgi_above)}/{total_codec}",
        "uep_at_least_eep_cells": f"{len(uep_ge)}/{total_scheme}",
        "uep_at_least_eep_within_2se_cells": f"{len(uep_within_2se)}/{total_scheme}",
        # The same among the cells where EEP keeps the base layer within UEP's cap
        # (elsewhere EEP takes a risk the cap forbids UEP).
        "uep_at_least_eep_within_2se_where_eep_meets_cap": f"{capped_within_2se}/{total_capped}",
        # UEP's exact expected cost at most EEP's, from the Gilbert-Elliott law.
        "uep_expected_at_least_eep_cells": f"{expected_ge}/{total_scheme}",
        "layer1_loss_probability_max": {
            f"{name} {scheme}": max(
                (
                    r["layer1_loss_probability"]
                    for r in rows
                    if r["codec"] == name and r["scheme"] == scheme and r.get("runs")
                ),
                default=None,
            )
            for name in ("SGI", "GI")
            for scheme in SCHEMES
        },
        "layer1_lost_max": {
            f"{name} {scheme}": max(
                (
                    r["layer1_lost"]
                    for r in rows
                    if r["codec"] == name and r["scheme"] == scheme and r.get("runs")
                ),
                default=None,
            )
            for name in ("SGI", "GI")
            for scheme in SCHEMES
        },
        "uep_below_eep": violations,
        "uep_drop_first_to_last_loss": drops,
    }
