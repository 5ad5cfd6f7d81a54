"""Does a cheap normal-angle estimate rank the split search's candidates as the full one?

    python -m bench.objective                     # every shared mesh, JSON on stdout
    python -m bench.objective --meshes spot koala # some of them (stem prefixes)

The split search of ``sgi encode`` (:func:`sgi.codec.model.encode_model`)
decodes every candidate split at the input's vertices, on the input's faces,
and keeps the one of least objective.  For every shared mesh this takes
``sgi encode``'s defaults (the default map, 2 layers at eps 0.0075, 128 /
256, a whole-file budget of 0.4 bpp, grid-only compact file, one tile per
layer, :data:`~sgi.codec.model.DEFAULT_SPLIT_STEPS` steps), codes each split
once, and measures the decode in every candidate objective, each timed on
its own:

- ``d_H``: :func:`sgi.codec.metrics.mean_curvature_error` (the old default);
- ``normal_full``: the RMS normal angle of
  :func:`sgi.codec.metrics.surface_distance` at
  :data:`~sgi.codec.model.OBJECTIVE_SAMPLES` samples a side (seed 0), the
  objective "normal" of the split search before this bench (its cost made
  ``sgi encode --objective normal`` 3x slower on spot);
- ``normal_1000``: the same at 1,000 samples a side;
- ``normal_faces``: :func:`sgi.codec.metrics.corresponding_normal_rms`, the
  angle between corresponding faces, area weighted, no closest points.

Reported per mesh: each measure's value at every split, the split each one
picks (plain, and progressive: both layers with bytes and the layer-1 decode
worse than both), Kendall's tau of each ranking against ``normal_full``, the
seconds of every evaluation, and the split search's time with each objective
(the layer encodes, timed, plus that objective's evaluations), beside the
preparation (parameterization, low-pass layers, images) that an encode adds.

Measured: see the docstring of :func:`sgi.codec.model.split_objective` and
the closing note of issue 13.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "meshes"
TOLERANCES = [0.0075]
RESOLUTIONS = [(128, 128), (256, 256)]
BPP = 0.4
MEASURES = ("d_H", "normal_full", "normal_1000", "normal_faces")


def measure(name: str, V: np.ndarray, W: np.ndarray, F: np.ndarray) -> float:
    """One objective of the decode ``W`` against ``V`` on the shared faces ``F`` (lower is
    better; d_H in unit-cube units, the normal angles in radians)."""
    from sgi.codec import metrics
    from sgi.codec.model import OBJECTIVE_SAMPLES

    if name == "d_H":
        return metrics.mean_curvature_error(V, W, F)
    if name in ("normal_full", "normal_1000"):
        samples = OBJECTIVE_SAMPLES if name == "normal_full" else 1000
        rng = np.random.default_rng(0)
        return metrics.surface_distance(V, F, W, F, rng, samples)["normal_rms"]
    if name == "normal_faces":
        return metrics.corresponding_normal_rms(V, W, F)
    raise ValueError(name)


def kendall_tau(a: list[float], b: list[float]) -> float:
    """Kendall's tau-a of two rankings (1: the same order of every pair)."""
    n, s = len(a), 0
    for i in range(n):
        for j in range(i + 1, n):
            s += int(np.sign(a[i] - a[j]) * np.sign(b[i] - b[j]))
    return 2.0 * s / (n * (n - 1)) if n > 1 else 1.0


def prepare(path: Path):
    """``sgi encode``'s defaults up to the layer images: (prepared, layer bytes, seconds)."""
    from sgi.codec import constants
    from sgi.codec import model as codec
    from sgi.codec.constants import FILE_TILE_SIZE
    from sgi.codec.lowpass import low_pass_layers
    from sgi.codec.spectrum import harmonics_for_tolerances
    from sgi.tools.encode import lowpass_method
    from sgi.tools.param import parameterize_from_args

    start = time.perf_counter()
    args = argparse.Namespace(
        mesh=str(path),
        repair=False,
        cut_vertices=None,
        cut_area=None,
        cut_axis=constants.DEFAULT_CUT_AXIS,
        map=constants.DEFAULT_MAP,
    )
    mesh, param = parameterize_from_args(args, quiet=True)
    if lowpass_method("auto", mesh.n_vertices, None) == "exact":
        basis = harmonics_for_tolerances(mesh, TOLERANCES)
    else:
        basis = low_pass_layers(mesh, TOLERANCES)
    prepared = codec.prepare_model(mesh, param, RESOLUTIONS, basis, TOLERANCES)
    total = codec.budget_bytes(prepared, bpp=BPP)
    layers = total - codec.file_overhead(prepared, True, total, FILE_TILE_SIZE or None, True)
    return prepared, layers, time.perf_counter() - start


def mesh_row(path: Path) -> dict:
    from sgi.codec import model as codec
    from sgi.codec.constants import FILE_TILE_SIZE
    from sgi.errors import SGIError

    prepared, layer_bytes, prep_seconds = prepare(path)
    V, F = prepared.mesh.unit_vertices, prepared.mesh.faces
    steps = codec.DEFAULT_SPLIT_STEPS
    splits, encode_seconds, layer1 = [], [], {}
    values = {m: [] for m in MEASURES}
    seconds = {m: [] for m in MEASURES}
    for parts in codec._splits(len(RESOLUTIONS), steps):
        shares = [p / steps for p in parts]
        t = time.perf_counter()
        try:
            enc = codec.encode_model(prepared, layer_bytes, FILE_TILE_SIZE or None, split=shares)
        except SGIError:
            continue
        encode_seconds.append(time.perf_counter() - t)
        splits.append(shares)
        for m in MEASURES:
            t = time.perf_counter()
            values[m].append(measure(m, V, enc.vertices, F))
            seconds[m].append(time.perf_counter() - t)
        if shares[1] > 0:  # layer 1 alone: the progressive rule's first step
            alone = codec._decoded_vertices(prepared, [enc.encodings[0], None])
            layer1[f"{shares[0]:g}"] = {m: measure(m, V, alone, F) for m in MEASURES}

    def pick(m: str, progressive: bool):
        best = None
        for shares, value in zip(splits, values[m], strict=True):
            if progressive and (shares[1] == 0 or not layer1[f"{shares[0]:g}"][m] > value):
                continue
            if best is None or value < best[1]:
                best = (shares, value)
        return None if best is None else best[0]

    search = sum(encode_seconds)
    return {
        "mesh": path.name,
        "vertices": prepared.mesh.n_vertices,
        "layer_bytes": layer_bytes,
        "splits": splits,
        "values": values,
        "layer1_alone": layer1,
        "chosen": {m: pick(m, False) for m in MEASURES},
        "chosen_progressive": {m: pick(m, True) for m in MEASURES},
        "kendall_tau_vs_full": {m: kendall_tau(values[m], values["normal_full"]) for m in MEASURES},
        "seconds_per_evaluation": {m: float(np.median(seconds[m])) for m in MEASURES},
        "layer_encode_seconds": search,
        "preparation_seconds": prep_seconds,
        # The split search (encodes and evaluations) with each objective, and its
        # ratio to d_H's; the whole encode adds the preparation to each.
        "search_seconds": {m: search + sum(seconds[m]) for m in MEASURES},
        "search_ratio_to_d_H": {
            m: (search + sum(seconds[m])) / (search + sum(seconds["d_H"])) for m in MEASURES
        },
        "encode_ratio_to_d_H": {
            m: (prep_seconds + search + sum(seconds[m]))
            / (prep_seconds + search + sum(seconds["d_H"]))
            for m in MEASURES
        },
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.objective", description=__doc__)
    parser.add_argument("--meshes", nargs="+", help="stem prefixes of the shared meshes")
    args = parser.parse_args(argv)
    paths = sorted(SHARED.glob("*.ply"))
    if args.meshes:
        paths = [p for p in paths if any(p.stem.startswith(m) for m in args.meshes)]
    if not paths:
        print(f"bench.objective: no shared mesh matches in {SHARED}", file=sys.stderr)
        return 2
    rows = []
    for path in paths:
        print(f"bench.objective: {path.name}", file=sys.stderr, flush=True)
        rows.append(mesh_row(path))
        print(
            json.dumps({k: rows[-1][k] for k in ("chosen", "kendall_tau_vs_full")}),
            file=sys.stderr,
            flush=True,
        )
    result = {
        "setup": {"tolerances": TOLERANCES, "resolutions": RESOLUTIONS, "bpp": BPP},
        "rows": rows,
        "same_choice_as_full": {
            m: sum(r["chosen"][m] == r["chosen"]["normal_full"] for r in rows) for m in MEASURES
        },
        "same_progressive_choice_as_full": {
            m: sum(
                r["chosen_progressive"][m] == r["chosen_progressive"]["normal_full"] for r in rows
            )
            for m in MEASURES
        },
        "meshes": len(rows),
    }
    json.dump(result, sys.stdout, indent=2)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
