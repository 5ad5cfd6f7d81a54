"""``sgi encode MESH -o MODEL.sgi``: a spectral geometry image (or a GI) in one file."""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

from sgi.codec import model as codec
from sgi.codec.constants import DEFAULT_BASE_BYTES, DEFAULT_BPP, FILE_TILE_SIZE
from sgi.codec.container import Container
from sgi.codec.laplacian import MASS_KINDS
from sgi.codec.lowpass import low_pass_layers
from sgi.codec.metrics import compare
from sgi.codec.spectrum import DENSE_LIMIT, harmonics_for_tolerances
from sgi.errors import SGIError, SpectrumError
from sgi.files import write_atomic
from sgi.progress import Progress
from sgi.tools import catalog
from sgi.tools.arguments import add_cache_argument, parse_size, print_report, size_tokens
from sgi.tools.param import add_cut_arguments, parameterize_from_args
from sgi.tools.ticker import ticking

#: How the layers' low-pass reconstructions M_i are computed.  "exact": the
#: manifold-harmonic basis truncated at m_i (the paper's definition);
#: "filter": a Chebyshev filter of the Laplacian at each eps, no basis
#: (:mod:`sgi.codec.lowpass`); "auto": exact up to DENSE_LIMIT vertices or
#: when --m-max is a number, the filter above.  Measured (``python -m
#: bench.lowpass``, see its docstring): nefertiti-35k at eps 0.04 / 0.01 the
#: filter takes seconds where the banded basis takes minutes; spot (2,930
#: vertices) the filter is faster too, but there the dense solve costs
#: seconds and gives the paper's own layers, which the reproduction studies
#: and the tests' counts (spot at 0.04 / 0.01: m = 72 / 1109) are about.
LOWPASS_METHODS = ("auto", "filter", "exact")
#: Tolerances by layer count when --eps is not given (the paper's Fig. 4 and Fig. 8).
DEFAULT_EPS = {1: [], 2: [0.0075], 3: [0.04, 0.01]}
#: Layers when neither --layers, --eps nor --res say.  Measured on spot (untiled,
#: d_H at 0.2 / 0.4 / 0.8 bpp of a 256 x 256 top layer, split search of 8 steps):
#: 2 layers eps 0.0075 at 128/256: 5.13 / 3.27 / 2.44e-3; 3 layers 0.04, 0.01 at
#: 128/128/256: 6.43 / 4.82 / 2.95e-3; 2 layers at eps 0.005, 0.01, 0.04: 3.23,
#: 3.42, 4.33e-3 at 0.4 bpp; 3 layers 0.02, 0.0075: 4.21e-3; GI 256: 4.99 / 2.95
#: / 2.33e-3.  Every extra layer is one more codestream (141 header bytes) and
#: one more share the split search must guess; the best SGI still trails GI.
DEFAULT_LAYERS = 2


def register(sub) -> None:
    p = sub.add_parser(
        "encode",
        help="encode a mesh as a spectral geometry image (or a geometry image) in a .sgi file",
        description=(
            "Parameterize MESH, split its geometry into spectral layers by the tolerance rule "
            "(SGI_1 = M_1, SGI_i = M_i - M_{i-1}, SGI_l = M - M_{l-1}; the paper, section 3.3), "
            "resample each layer at its own resolution, quantize it to 16 bits per channel and "
            "code it as one rate-controlled JPEG 2000 codestream. The budget (--bpp: bits per "
            "pixel of the highest-resolution layer, or --bytes) counts every byte of the file "
            "(--budget-scope total, the default) or the layers alone (layers, the paper's bpp); "
            "the layers' share is split between them by searching the split of least "
            f"--objective ({codec.DEFAULT_OBJECTIVE} by default). The file holds the layers "
            "alone and decodes to the grid mesh unless --connectivity keeps the input's mesh. "
            "With --gi, the conventional geometry image instead (one layer, no eigen-solve). "
            "Every encode is checked to be within 5% of its byte target and to decode at a "
            "plausible PSNR."
        ),
    )
    add_cut_arguments(p)
    p.add_argument(
        "-o",
        "--output",
        required=True,
        metavar="MODEL.sgi",
        help="file to write, - for stdout (MESH a directory: the directory of one <stem>.sgi "
        "per mesh)",
    )
    p.add_argument("--gi", action="store_true", help="the conventional geometry image baseline")
    p.add_argument(
        "--layers",
        type=int,
        help=f"number of SGI layers l (default: one more than --eps, else one per --res, else "
        f"{DEFAULT_LAYERS}; not with --gi)",
    )
    p.add_argument(
        "--eps",
        type=float,
        nargs="+",
        metavar="EPS",
        help="the l-1 tolerances eps_1 > ... in unit-cube units (default 0.0075 for 2 layers "
        "as in the paper's Fig. 8, 0.04 0.01 for 3 as in its Fig. 4)",
    )
    p.add_argument(
        "--res",
        nargs="+",
        metavar="N|WxH",
        help="SGI: one resolution per layer, N (square) or WxH (default 128 256 for 2 layers, "
        "128 128 256 for 3); "
        "--gi: W H, N or WxH (default 256 256)",
    )
    budget = p.add_mutually_exclusive_group()
    budget.add_argument(
        "--bpp",
        type=float,
        default=DEFAULT_BPP,
        help=f"bits per pixel of the highest-resolution layer (default {DEFAULT_BPP:g}, every "
        "command's): of the whole file with --budget-scope total, of the layer codestreams "
        "with --budget-scope layers",
    )
    budget.add_argument(
        "--bytes", type=int, help="byte budget: the whole file, or the layers (--budget-scope)"
    )
    p.add_argument(
        "--budget-scope",
        choices=codec.BUDGET_SCOPES,
        default="total",
        help="what --bpp / --bytes count: total (default: every byte a decoder needs, the "
        "container's prefix and header, side information and all layers) or layers (the "
        "layer codestreams only, the paper's bpp)",
    )
    p.add_argument(
        "--tile-size",
        type=int,
        default=FILE_TILE_SIZE,
        help=f"JPEG 2000 tile side, 0 for one tile per layer (default {FILE_TILE_SIZE}: a file "
        "loses nothing in transit; tiles cost rate, see common/constants.py)",
    )
    p.add_argument(
        "--split",
        type=float,
        nargs="+",
        metavar="SHARE",
        help="fix each layer's share of the budget (adding up to 1; 0 drops a layer) "
        "instead of searching",
    )
    p.add_argument(
        "--split-steps",
        type=int,
        default=codec.DEFAULT_SPLIT_STEPS,
        help="the split search tries shares in multiples of 1/STEPS "
        f"(default {codec.DEFAULT_SPLIT_STEPS})",
    )
    p.add_argument(
        "--objective",
        choices=codec.OBJECTIVES,
        default=codec.DEFAULT_OBJECTIVE,
        help="what the split search minimizes: d_H (integrated mean-curvature error, the "
        "paper's), d_r (RMS vertex error), p2s (point-to-surface RMS) or normal (RMS angle "
        f"between corresponding face normals); default {codec.DEFAULT_OBJECTIVE}",
    )
    p.add_argument(
        "--progressive",
        action="store_true",
        help="search only splits that refine in every layer: each layer gets bytes and the "
        "decode of layers 1..k improves --objective with every k (a stream's split; falls back "
        "to the plain best, and says so, when none does)",
    )
    p.add_argument(
        "--base-bytes",
        type=int,
        default=None,
        metavar="N",
        help="the most bytes layer 1 may take: the search clips layer 1's share to fit "
        f"(sgi-server passes {DEFAULT_BASE_BYTES}, so a stream's first preview waits for at "
        "most that; default: no cap)",
    )
    p.add_argument(
        "--lowpass",
        choices=LOWPASS_METHODS,
        default="auto",
        help="how each layer's low-pass reconstruction M_i is computed: exact (the "
        "manifold-harmonic basis, the paper's definition), filter (a polynomial filter of the "
        f"Laplacian, no eigenvectors: large meshes) or auto (default: exact up to {DENSE_LIMIT} "
        "vertices or with a numeric --m-max, the filter above)",
    )
    p.add_argument(
        "--m-max",
        type=_m_max,
        default=None,
        metavar="auto|N",
        help=f"eigenfunctions of the exact basis: auto (default: all up to {DENSE_LIMIT} "
        "vertices, above it predicted from the tolerances and grown until every one is met, "
        "reusing cached pairs; refused at once when over the memory bound) or a number",
    )
    p.add_argument(
        "--connectivity",
        nargs="?",
        const="draco",
        choices=codec.SIDE_CODINGS,
        default=None,
        metavar="CODING",
        help="keep the input's connectivity: the file also carries its faces, every vertex's "
        "image coordinates and the cut-disk values, and decodes to the input's mesh. draco (the "
        "default CODING): Draco's edgebreaker and quantized, predicted image coordinates (a "
        "compact version-3 file; decodes in Draco's vertex order); raw: zlib'd int32 faces and "
        "32-bit coordinates in the input's vertex order (version 1, whole codestreams). Without "
        "it the file holds only the layers and decodes to the grid mesh of the top layer's image",
    )
    p.add_argument(
        "--uv-bits",
        type=int,
        choices=codec.UV_BITS,
        metavar="B",
        help="--connectivity draco: image-coordinate bits (default: the fewest of "
        f"{codec.UV_BITS[0]}..{codec.UV_BITS[-1]} within "
        f"{codec.UV_BITS_TOLERANCE * 100:.0f}%% of the 32-bit lossless d_r)",
    )
    p.add_argument(
        "--grid-only",
        action="store_true",
        help="the default now (a file of the layers alone); kept so older scripts run",
    )
    p.add_argument("--mass", choices=MASS_KINDS, default="barycentric", help="lumped mass matrix")
    add_cache_argument(p)
    p.add_argument(
        "--quiet", action="store_true", help="no progress (stderr) and no report (stdout)"
    )
    catalog.add_arguments(p)
    p.set_defaults(func=run)


def _m_max(token: str) -> int | None:
    """``--m-max``: "auto" (None) or a positive count."""
    if token.lower() == "auto":
        return None
    try:
        value = int(token)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{token!r} is neither auto nor a number") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be auto or at least 1, not {value}")
    return value


def lowpass_method(requested: str, n_vertices: int, m_max: int | None) -> str:
    """ "exact" or "filter" for ``--lowpass requested`` on an n-vertex mesh."""
    if requested == "filter" and m_max is not None:
        raise SGIError("--m-max: the filter computes no eigenfunctions (use --lowpass exact)")
    if requested != "auto":
        return requested
    return "exact" if n_vertices <= DENSE_LIMIT or m_max is not None else "filter"


def parse_resolutions(tokens: list[str] | None, layers: int, gi: bool) -> list[tuple[int, int]]:
    """``--res`` tokens to one ``(width, height)`` per layer; :class:`SGIError` if malformed."""
    if tokens is None:
        tokens = ["256", "256"] if gi else ["128", "128", "256"][-layers:] if layers <= 3 else None
        if tokens is None:
            raise SGIError(f"give --res for {layers} layers")
    if gi:
        tokens = size_tokens(tokens)
    out = []
    for token in tokens:
        w, h = parse_size(token, 8, codec.MAX_LAYER_SIDE)
        if w * h > codec.MAX_LAYER_PIXELS:
            # What a decode holds in 256 MB (sgi.codec.model.MAX_LAYER_PIXELS).
            raise SGIError(f"--res: {token} is more than the 1024 x 1024 pixels a layer may have")
        out.append((w, h))
    want = 1 if gi else layers
    if len(out) != want:
        raise SGIError(f"--res needs {want} resolution{'s' * (want > 1)}, got {len(out)}")
    return out


def check_output_file(path: str, suffix: str | None = None) -> Path:
    """Refuse (before any work) an output that is a directory or has no parent directory."""
    out = Path(path)
    if out.is_dir():
        raise SGIError(f"{path}: is a directory")
    if not out.resolve().parent.is_dir():
        raise SGIError(f"{path}: directory {out.resolve().parent} does not exist")
    if suffix is not None and out.suffix.lower() != suffix:
        raise SGIError(f"{path}: expected a {suffix} file name")
    return out


def _check_args(args) -> None:
    if args.layers is None:
        if args.gi:
            args.layers = 1
        elif args.eps:
            args.layers = len(args.eps) + 1
        elif args.res:
            args.layers = len(args.res)
        else:
            args.layers = DEFAULT_LAYERS
    if args.gi:
        args.layers = 1
        if args.eps:
            raise SGIError("--eps: a GI has no spectral layers")
        if args.split is not None and len(args.split) != 1:
            raise SGIError("--split: a GI has one layer")
    else:
        if not 1 <= args.layers <= 8:
            raise SGIError(f"--layers must be 1..8, not {args.layers}")
        if args.eps is None:
            args.eps = DEFAULT_EPS.get(args.layers)
            if args.eps is None:
                raise SGIError(f"give --eps: {args.layers - 1} tolerances for {args.layers} layers")
        if len(args.eps) != args.layers - 1:
            raise SGIError(
                f"--layers {args.layers} needs {args.layers - 1} tolerances, got {len(args.eps)}"
            )
        if any(not (math.isfinite(e) and e > 0) for e in args.eps):
            raise SGIError(f"--eps must be positive and finite, got {args.eps}")
    if args.tile_size < 0:
        raise SGIError(f"--tile-size must be >= 0, not {args.tile_size}")
    if args.split_steps < 1 or args.split_steps > 32:
        raise SGIError(f"--split-steps must be 1..32, not {args.split_steps}")
    if args.base_bytes is not None and args.base_bytes < 1:
        raise SGIError(f"--base-bytes must be positive, not {args.base_bytes}")
    if args.bytes is not None and args.bytes < 1:
        raise SGIError(f"--bytes must be positive, not {args.bytes}")
    if args.bpp is not None and not (math.isfinite(args.bpp) and args.bpp > 0):
        raise SGIError(f"--bpp must be positive and finite, not {args.bpp}")
    if args.grid_only and args.connectivity is not None:
        raise SGIError("--grid-only and --connectivity contradict each other")
    if args.uv_bits is not None and args.connectivity != "draco":
        raise SGIError("--uv-bits needs --connectivity draco")


def _check_catalog_args(args) -> None:
    """The options of a catalog's encodes, checked before any cluster starts."""
    _check_args(args)
    parse_resolutions(args.res, args.layers, args.gi)
    lowpass_method(args.lowpass, 0, args.m_max)


def run(args):
    if Path(args.mesh).is_dir():  # a catalog: one task per mesh, each this function
        return catalog.run(args, check=_check_catalog_args, encode=run)
    catalog.refuse_catalog_options(args)
    _check_args(args)
    to_stdout = args.output == "-"
    if to_stdout and getattr(args, "json", False):
        raise SGIError("-o - writes the model to stdout: not with --json")
    out = Path("-") if to_stdout else check_output_file(args.output)
    resolutions = parse_resolutions(args.res, args.layers, args.gi)
    quiet = args.quiet
    stages = {}
    start = time.perf_counter()
    mesh, param = parameterize_from_args(args, quiet)
    stages["parameterization"] = time.perf_counter() - start
    basis, tolerances, method = None, [], None
    if not args.gi and args.layers > 1:
        method = lowpass_method(args.lowpass, mesh.n_vertices, args.m_max)
        if args.m_max is not None and args.m_max > mesh.n_vertices:
            raise SGIError(f"--m-max must be 1..{mesh.n_vertices}, not {args.m_max}")
        t = time.perf_counter()
        tolerances = args.eps
        if method == "exact":
            with ticking("eigen-solve", enabled=not quiet) as progress:
                basis = harmonics_for_tolerances(
                    mesh,
                    tolerances,
                    m_max=args.m_max,
                    mass=args.mass,
                    cache_dir=args.cache_dir,
                    progress=progress,
                )
                cached = " (cached)" if basis.cached else ""
                progress.done(f"{basis.size} eigenpairs{cached}")
            stages["eigen_solve"] = time.perf_counter() - t
        else:
            progress = Progress("low-pass filter", enabled=not quiet)
            basis = low_pass_layers(mesh, tolerances, mass=args.mass, progress=progress)
            progress.done(f"cutoffs {[f'{c:.4g}' for c in basis.cutoffs]}, m {basis.counts}")
            stages["low_pass"] = time.perf_counter() - t
    t = time.perf_counter()
    try:
        prepared = codec.prepare_model(mesh, param, resolutions, basis, tolerances, mass=args.mass)
    except SpectrumError as exc:
        if method != "exact" or basis.size >= mesh.n_vertices:
            raise
        raise SpectrumError(f"{exc} (--m-max; computed {basis.size})") from None
    stages["layers"] = time.perf_counter() - t
    grid_only = args.connectivity is None
    if args.connectivity == "draco":
        t = time.perf_counter()
        prepared = codec.compact_side(prepared, args.uv_bits)
        stages["side_information"] = time.perf_counter() - t
    compact = args.connectivity != "raw"
    target = codec.budget_bytes(prepared, bpp=None if args.bytes else args.bpp, nbytes=args.bytes)
    t = time.perf_counter()
    progress = Progress("jpeg 2000", enabled=not quiet)
    options = {
        "tile_size": args.tile_size or None,
        "split": args.split,
        "split_steps": args.split_steps,
        "progress": progress,
        "objective": args.objective,
        "progressive": args.progressive,
        "base_bytes": args.base_bytes,
    }
    if args.budget_scope == "total":
        encoded = codec.encode_total(prepared, target, grid_only, compact, **options)
    else:
        encoded = codec.encode_model(prepared, target, **options)
        encoded.budget = {"scope": "layers"}
    split = [round(float(x), 3) for x in encoded.split]
    progress.done(f"{encoded.search.encodes} layer encodes, split {split}")
    stages["jpeg2000"] = time.perf_counter() - t
    t = time.perf_counter()
    container = codec.to_container(encoded, grid_only=grid_only, compact=compact)
    data = bytes(container)
    if not to_stdout:
        write_atomic(out, data)
    stages["container"] = time.perf_counter() - t
    # What the decoder will produce is what the encoder measured: check it.
    decoded = codec.decode_container(Container.parse(data))
    if grid_only:
        # The grid mesh shares no connectivity with the input: d_r and d_H are
        # those of the layers decoded at the input's vertices, the surface
        # distance that of the grid mesh the file decodes to.
        figures = compare(mesh.unit_vertices, encoded.vertices, mesh.faces)
        figures.update(grid_surface_figures(mesh, decoded))
    else:
        figures = codec.evaluate(mesh, decoded)
    result = summary(args.mesh, str(out), encoded, len(data), figures)
    # A compact file's layers lose COM and share main headers: its layer bytes.
    result["codestream_bytes"] = encoded.layer_bytes
    result["layer_bytes"] = decoded.layer_bytes
    result["bpp"] = 8.0 * decoded.layer_bytes / prepared.top_pixels
    result["side_info_bytes"] = len(data) - decoded.layer_bytes
    result["grid_only"] = grid_only
    result["connectivity"] = args.connectivity
    result["format_version"] = container.version
    result["bytes_by_part"] = file_breakdown(container)
    result["lowpass"] = lowpass_summary(method, basis)
    result["seconds"] = stages
    if not quiet and not getattr(args, "json", False):
        print_report(describe(result), stdout_has_data=to_stdout)
    if to_stdout:  # only once the file has decoded and been measured
        sys.stdout.buffer.write(data)
        sys.stdout.flush()
    return result


def lowpass_summary(method: str | None, basis) -> dict | None:
    """How the layers' M_i were computed (None for a GI)."""
    if method is None:
        return None
    if method == "exact":
        return {"method": "exact", "eigenfunctions": basis.size, "cached": basis.cached}
    return {
        "method": "filter",
        "cutoffs": basis.cutoffs.tolist(),
        "degrees": basis.degrees,
        "max_residuals": basis.max_residuals.tolist(),
        "lambda_max": basis.lambda_max,
        "coarse_vertices": basis.coarse_vertices,  # per layer (None: on the mesh itself)
    }


def grid_surface_figures(mesh, decoded: codec.DecodedModel, samples: int = 20000) -> dict:
    """Surface distance (unit cube, seed 0) of a grid-only decode to the input mesh."""
    import numpy as np

    from sgi.codec.metrics import surface_distance

    V = mesh.normalization.to_unit(decoded.normalization.from_unit(decoded.vertices))
    d = surface_distance(
        mesh.unit_vertices, mesh.faces, V, decoded.faces, np.random.default_rng(0), samples
    )
    return {"p2s_rms": d["p2s_rms"], "hausdorff": d["hausdorff"]}


def summary(mesh_name: str, path: str, encoded: codec.EncodedModel, file_bytes: int, figures):
    """The JSON report of an encode."""
    p = encoded.prepared
    layers = []
    for k, (e, (w, h)) in enumerate(zip(encoded.encodings, p.resolutions, strict=True)):
        layers.append(
            {
                "layer": k + 1,
                "width": w,
                "height": h,
                "eps": p.tolerances[k] if k < len(p.tolerances) else None,
                "m": p.counts[k] if k < len(p.counts) else None,
                "share": encoded.split[k],
                "bytes": 0 if e is None else len(e.codestream),
                "target_bytes": 0 if e is None else e.target_bytes,
                "psnr_db": None if e is None else e.psnr_db,
                "allocation": None if e is None else e.allocation,
            }
        )
    return {
        "mesh": mesh_name,
        "output": path,
        "kind": p.kind,
        "vertices": p.mesh.n_vertices,
        "eigenfunctions": p.counts,
        "tolerances": p.tolerances,
        "tile_size": encoded.tile_size,
        "target_bytes": encoded.target_bytes,
        "layer_bytes": encoded.layer_bytes,
        "size_error": encoded.layer_bytes / encoded.target_bytes - 1.0,
        "pixels": p.top_pixels,
        "bpp": encoded.bpp,
        "budget_scope": (encoded.budget or {}).get("scope", "layers"),
        "budget_bytes": (encoded.budget or {}).get("total_bytes", encoded.target_bytes),
        "file_bytes": file_bytes,
        "total_bytes": file_bytes,
        "bits_per_vertex": 8.0 * file_bytes / p.mesh.n_vertices,
        "total_bpp": 8.0 * file_bytes / p.top_pixels,
        "side_info_bytes": file_bytes - encoded.layer_bytes,
        "split": encoded.split,
        "split_search": {
            "objective": encoded.search.objective,
            "progressive": encoded.search.progressive,
            "progressive_met": encoded.search.progressive_met,
            "steps": encoded.search.steps,
            "encodes": encoded.search.encodes,
            "tried": encoded.search.tried,
            "failed": len(encoded.search.failed),
        },
        "layers": layers,
        **figures,
    }


def file_breakdown(container: Container) -> dict:
    """Bytes of a file by part: prefix and header, side sections, layer sections."""
    sections = container.sections
    layer_names = {f"layer{k + 1}" for k in range(len(container.header.get("layers", [])))}
    side = sum(len(b) for n, b in sections.items() if n not in layer_names and n != "main_headers")
    layers = sum(len(b) for n, b in sections.items() if n in layer_names)
    total = len(bytes(container))
    return {
        "header": total - sum(len(b) for b in sections.values()),
        "side_information": side,
        "main_headers": len(sections.get("main_headers", b"")),
        "layers": layers,
    }


def describe(result: dict) -> str:
    layers = ", ".join(
        f"{x['width']}x{x['height']}"
        + (f" m={x['m']}" if x["m"] is not None else "")
        + f" {x['bytes']} B"
        for x in result["layers"]
    )
    return (
        f"{result['output']}: {result['kind'].upper()} [{layers}], {result['layer_bytes']} layer "
        f"bytes of {result['target_bytes']} ({result['bpp']:.3f} bpp, split "
        f"{[round(float(s), 3) for s in result['split']]}), file {result['file_bytes']} bytes "
        f"({result['total_bpp']:.3f} bpp, {result['bits_per_vertex']:.2f} bits per vertex; "
        f"budget scope {result['budget_scope']}); "
        f"d_r {result['d_r']:.3e} ({result['psnr_db']:.2f} dB), d_H {result['d_H']:.3e} "
        f"({result['curvature_db']:.2f} dB)"
        + (
            f"; grid-only: grid mesh p2s RMS {result['p2s_rms']:.3e}, Hausdorff "
            f"{result['hausdorff']:.3e}"
            if result.get("grid_only")
            else ""
        )
    )
