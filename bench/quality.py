"""Validation of the quality measures (issue 13): which ones can the system trust?

    python -m bench.quality                       # every shared mesh, JSON on stdout
    python -m bench.quality --meshes spot koala   # some of them (stem prefixes)
    python -m bench.quality --table A.json B.json # the validation table of earlier runs
    python -m bench.quality --measures ssim_render normal   # only these measures

Measures, each as a figure in dB where higher is better:

- ``dH_integrated``, ``dH_pointwise``, ``dH_uniform``: 10 log10(1 / d_H) with
  d_H of :func:`sgi.codec.metrics.mean_curvature_error` in each of its
  :data:`~sgi.codec.metrics.DH_FORMS` (K v; the paper's M^-1 K v; the
  uniform differential coordinates), on the original's faces.
- ``psnr``: 20 log10(1 / d_r), vertex to vertex.
- ``p2s``: 20 log10(1 / p2s_rms), the connectivity-free point-to-surface RMS
  of :func:`sgi.codec.metrics.surface_distance` (20,000 samples a side).
- ``normal``: 20 log10(pi / normal_rms), the RMS angle between face normals
  at each sample and at its nearest point on the other surface.
- ``ssim_render``: -10 log10(1 - SSIM), the SSIM of :mod:`sgi.image_quality`
  (Wang et al. 2004, on BT.601 luminance) averaged over :data:`VIEWS`, the
  eight cube-corner directions, each a :data:`RENDER_SIZE` render by
  :func:`sgi.render.render_mesh` (its smooth shading and lights) of the
  original and of the candidate under the same camera, framed on the
  original; identical renders score 100 dB, nothing shown renders as
  background.

All in the original's unit cube.  For every shared mesh: its parameterization
(the default map), a 3-layer SGI (eps 0.04 / 0.01 at 128 / 128 / 256, the
layers by the low-pass filter, 1 bpp with the split fixed at 0.4 / 0.3 / 0.3
so that every layer has bytes, one tile per layer) decoded up to layer 1, 2
and 3 (:func:`sgi.codec.model.decode_container` with ``upto_layer``), and the
lossless GI-512 (the 512 x 512 geometry image read back at the vertices, no
JPEG 2000).

Checks (each measure gets a verdict per check and per mesh):

- ``nothing_worst``: "nothing shown" (every vertex within 1e-6 of the
  centroid: the mesh scaled by 1e-6 about it, so that its surface has an
  area to sample) scores strictly below every decode.
- ``layers_monotone``: layer 1..k+1 never scores below layer 1..k.
- ``density_within_0.5dB``: the layer-1 decode against the original, and
  the same two meshes each midpoint-subdivided once
  (``trimesh.remesh.subdivide``: the same surfaces, four times the
  triangles), score within 0.5 dB of each other.
- ``folded_below_smooth``: two displacements of the original along its
  vertex normals, each scaled to the layer-1 decode's d_r: a smooth one
  (``sin(6 pi x) cos(4 pi y)`` of the unit-cube coordinates, all over) and
  a folded one (the ``FOLD_SHARE`` of the vertices nearest a seeded vertex,
  each pushed in or out by a seeded random sign: spikes and flipped
  triangles in one patch).  At equal d_r the folded one scores strictly
  lower (d_r itself cannot pass: it ties by construction).

``paper_scale`` reports, for each d_H form, the lossless GI-512 figure of
every mesh: the paper's Table 1 puts its Bimba (a bust) at about 35 dB.

Measured (2026-12-15, every shared mesh, ``python -m bench.quality``; 45 s (koala)
to 458 s (nefertiti) a mesh on 2 busy cores): only ``normal`` passes all four checks on
all six meshes (its least margins: nothing 3.6 dB below the worst decode and
the fold 0.01 dB below the smooth displacement, both on scorpion).
``dH_integrated`` ranks nothing shown above a decode on 4 of 6 and moves by
3.8-4.4 dB under subdivision (K v ~ vertex area); ``dH_pointwise`` fails the
density check (1.5-2.5 dB), the fold check everywhere, a layer on nefertiti and puts a lossless
GI-512 at -2 to -16 dB; ``dH_uniform`` fails nothing shown on 2, a layer on armadillo, and moves
3.7-4.5 dB; ``psnr`` ties the fold by construction; ``p2s`` misses the fold
on spot (+0.38 dB).  The paper's scale (about 35 dB for a lossless GI of its
Bimba) is that of ``dH_uniform``: lossless GI-512 35.0 (armadillo) to 39.0
(hand), 27.3 on scorpion; ``dH_integrated`` gives 25.7 to 37.5, 31 at the median.

Measured (2026-12-21, every shared mesh, ``nice -n 10 python -m bench.quality
--measures ssim_render normal``; 25.5 min for the six on 2 busy cores, 105 s
(spot) to 504 s (nefertiti) a mesh): ``ssim_render`` passes three checks on
all six and fails the fold on all six.  Nothing shown scores lowest, but
only 0.5 (scorpion, hand) to 3.0 dB (spot) below the layer-1 decode (the
background, drawn alike in both, holds most windows); every layer scores
higher (steps +0.46 to +5.85 dB); subdivision moves it -0.33 to -0.02 dB.
The folded displacement scores 6.0 (scorpion) to 9.8 dB (spot) *above* the
smooth one of the same d_r, though the fold is plain to see in the renders
and the smooth ripple hardly: SSIM pools by the mean, and the ripple moves
every silhouette by about a pixel (on koala at d_r 0.004, 80 % of the
ripple's SSIM deficit lies within 5 px of a silhouette; even the worst 1 %
of windows rank the ripple below the fold).  ``normal`` passes all four
again, with the same figures as on 2026-12-15.  Lossless GI-512 in
``ssim_render``: 15.9 (scorpion) to 26.5 dB (hand).

Progress on stderr; one JSON object on stdout.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "meshes"
MEASURES = ("dH_integrated", "dH_pointwise", "dH_uniform", "psnr", "p2s", "normal", "ssim_render")
#: The measures of the meshes alone (``ssim_render`` renders them: seconds a mesh).
GEOMETRIC = MEASURES[:-1]
CHECKS = ("nothing_worst", "layers_monotone", "density_within_0.5dB", "folded_below_smooth")
TOLERANCES = (0.04, 0.01)
RESOLUTIONS = ((128, 128), (128, 128), (256, 256))
SPLIT = (0.4, 0.3, 0.3)
BPP = 1.0
SAMPLES = 20000
NOTHING_SCALE = 1e-6
FOLD_SHARE = 0.02
#: (azimuth, elevation) in degrees of the ``ssim_render`` views: the eight
#: corners of a cube around the model, every side seen from two of them.
VIEWS = tuple(
    (azimuth, elevation)
    for elevation in (np.degrees(np.arctan(1 / np.sqrt(2))), -np.degrees(np.arctan(1 / np.sqrt(2))))
    for azimuth in (45.0, 135.0, 225.0, 315.0)
)
#: (width, height) of each ``ssim_render`` view, pixels.
RENDER_SIZE = (256, 256)


def scores(
    reference: np.ndarray,
    faces: np.ndarray,
    other: np.ndarray,
    seed: int = 0,
    samples: int = SAMPLES,
    measures: tuple[str, ...] = MEASURES,
    views: list[np.ndarray] | None = None,
) -> dict:
    """The ``measures`` in dB of ``other`` against ``reference``, both ``(n, 3)`` on ``faces``.

    ``views``: the reference's :func:`render_views`, when already rendered.
    """
    from sgi.codec.metrics import (
        DH_FORMS,
        curvature_db,
        mean_curvature_error,
        normal_db,
        psnr,
        rms_error,
        surface_distance,
    )

    out = {
        f"dH_{form}": curvature_db(mean_curvature_error(reference, other, faces, form))
        for form in DH_FORMS
        if f"dH_{form}" in measures
    }
    if "psnr" in measures:
        out["psnr"] = psnr(rms_error(reference, other))
    if "p2s" in measures or "normal" in measures:
        distance = surface_distance(
            reference, faces, other, faces, np.random.default_rng(seed), samples=samples
        )
        if "p2s" in measures:
            out["p2s"] = psnr(distance["p2s_rms"])
        if "normal" in measures:
            out["normal"] = normal_db(distance["normal_rms"])
    if "ssim_render" in measures:
        if views is None:
            views = render_views(reference, faces, reference)
        out["ssim_render"] = ssim_render_db(views, render_views(other, faces, reference))
    return {m: out[m] for m in measures}


def render_views(vertices: np.ndarray, faces: np.ndarray, frame: np.ndarray) -> list[np.ndarray]:
    """:data:`VIEWS` renders of the mesh, ``(h, w) float64`` luminance 0..255 each.

    Parameters
    ----------
    vertices : (n, 3) float64, faces : (m, 3) int64: the mesh drawn.
    frame : (k, 3) float64, the points each view's camera frames (the
        original's vertices, so that an original and its decode are seen by
        the same camera under the same lights).
    """
    from sgi.image_quality import luminance
    from sgi.render import render_mesh, view_direction

    return [
        luminance(
            render_mesh(
                vertices,
                faces,
                size=RENDER_SIZE,
                view_direction=view_direction(azimuth, elevation),
                frame=frame,
            )
        )
        for azimuth, elevation in VIEWS
    ]


def ssim_render_db(reference_views: list[np.ndarray], views: list[np.ndarray]) -> float:
    """``-10 log10(1 - mean SSIM)`` over the views, dB: 100 for identical renders."""
    from sgi.image_quality import ssim, ssim_db

    values = [ssim(a, b) for a, b in zip(reference_views, views, strict=True)]
    return ssim_db(float(np.mean(values)))


def _decodes(mesh, param) -> dict:
    """Unit-cube vertices of the 3-layer SGI decoded up to layer 1, 2, 3."""
    from sgi.codec import model as codec
    from sgi.codec.container import Container
    from sgi.codec.lowpass import low_pass_layers

    basis = low_pass_layers(mesh, TOLERANCES)
    prepared = codec.prepare_model(mesh, param, RESOLUTIONS, basis, TOLERANCES)
    target = codec.budget_bytes(prepared, bpp=BPP)
    encoded = codec.encode_model(prepared, target, tile_size=None, split=SPLIT)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "model.sgi"
        path.write_bytes(bytes(codec.to_container(encoded)))
        container = Container.parse(path.read_bytes())
    out = {}
    for k in (1, 2, 3):
        decoded = codec.decode_container(container, upto_layer=k)
        out[f"sgi_upto_{k}"] = mesh.normalization.to_unit(
            decoded.normalization.from_unit(decoded.vertices)
        )
    return out


def displacements(vertices: np.ndarray, faces: np.ndarray, d_r: float, seed: int = 0) -> dict:
    """``{"smooth": (n, 3), "folded": (n, 3)}``: the original displaced to RMS ``d_r``."""
    import trimesh
    from scipy.spatial import cKDTree

    V = np.asarray(vertices, dtype=np.float64)
    normals = np.asarray(trimesh.Trimesh(V, faces, process=False).vertex_normals)
    rng = np.random.default_rng(seed)
    smooth = np.sin(6 * np.pi * V[:, 0]) * np.cos(4 * np.pi * V[:, 1])
    folded = np.zeros(len(V))
    count = max(3, int(round(FOLD_SHARE * len(V))))
    _, patch = cKDTree(V).query(V[rng.integers(len(V))], k=count)
    folded[patch] = rng.choice([-1.0, 1.0], size=count)
    return {
        name: V + (d_r / np.sqrt(np.mean(field**2))) * field[:, None] * normals
        for name, field in (("smooth", smooth), ("folded", folded))
    }


def _measures(rows: list[dict]) -> list[str]:
    """The measures every row scored, in :data:`MEASURES` order."""
    return [m for m in MEASURES if all(m in r["verdicts"] for r in rows)]


def _verdicts(table: dict, sub: dict) -> dict:
    verdicts = {}
    decodes = [k for k in table if k not in ("nothing", "smooth", "folded")]
    for measure in table["nothing"]:
        nothing = table["nothing"][measure]
        layers = [table[f"sgi_upto_{k}"][measure] for k in (1, 2, 3)]
        steps = np.diff(layers)
        gap = sub["sgi_upto_1"][measure] - table["sgi_upto_1"][measure]
        verdicts[measure] = {
            "nothing_worst": bool(all(nothing < table[k][measure] for k in decodes)),
            "nothing_margin_dB": float(min(table[k][measure] for k in decodes) - nothing),
            "layers_monotone": bool(np.all(steps >= 0)),
            "layer_steps_dB": [float(s) for s in steps],
            "density_within_0.5dB": bool(abs(gap) <= 0.5),
            "density_gap_dB": float(gap),
            "folded_below_smooth": bool(table["folded"][measure] < table["smooth"][measure]),
            "folded_minus_smooth_dB": float(table["folded"][measure] - table["smooth"][measure]),
        }
    return verdicts


def mesh_row(path: Path, measures: tuple[str, ...] = MEASURES) -> dict:
    import trimesh

    from sgi.codec.geometry_image import geometry_image
    from sgi.codec.mesh import load_mesh
    from sgi.codec.param import parameterize

    start = time.perf_counter()
    mesh = load_mesh(path)
    V, F = mesh.unit_vertices, mesh.faces
    param = parameterize(V, F)
    candidates = _decodes(mesh, param)
    candidates["gi512_lossless"] = geometry_image(param, V, 512, 512).reconstruction
    centroid = V.mean(axis=0)
    candidates["nothing"] = centroid + NOTHING_SCALE * (V - centroid)
    d_r = float(np.sqrt(np.mean(np.sum((candidates["sgi_upto_1"] - V) ** 2, axis=1))))
    candidates.update(displacements(V, F, d_r))
    views = render_views(V, F, V) if "ssim_render" in measures else None
    table = {
        name: scores(V, F, W, measures=measures, views=views) for name, W in candidates.items()
    }
    V2, F2 = (np.asarray(a) for a in trimesh.remesh.subdivide(V, F))
    W2, _ = trimesh.remesh.subdivide(candidates["sgi_upto_1"], F)
    subdivided = {"sgi_upto_1": scores(V2, F2, np.asarray(W2), measures=measures)}
    return {
        "mesh": path.name,
        "vertices": len(V),
        "scores_dB": table,
        "subdivided_scores_dB": subdivided,
        "verdicts": _verdicts(table, subdivided),
        "seconds": time.perf_counter() - start,
    }


def summarize(rows: list[dict]) -> dict:
    """Per measure: the checks it passed on every mesh, and the failures by mesh."""
    out = {}
    for measure in _measures(rows):
        out[measure] = {
            check: {
                "passed_on": sum(r["verdicts"][measure][check] for r in rows),
                "of": len(rows),
                "failed": [r["mesh"] for r in rows if not r["verdicts"][measure][check]],
            }
            for check in CHECKS
        }
        out[measure]["passes_all"] = all(out[measure][c]["passed_on"] == len(rows) for c in CHECKS)
    return out


def markdown(rows: list[dict]) -> str:
    """The validation table (measure by check, passes over meshes) and the paper-scale table."""
    summary = summarize(rows)
    lines = ["| measure | " + " | ".join(CHECKS) + " | all |", "|---" * (len(CHECKS) + 2) + "|"]
    for measure in _measures(rows):
        cells = []
        for check in CHECKS:
            c = summary[measure][check]
            failed = ", ".join(Path(m).stem for m in c["failed"])
            cells.append(f"{c['passed_on']}/{c['of']}" + (f" (fails: {failed})" if failed else ""))
        verdict = "yes" if summary[measure]["passes_all"] else "no"
        lines.append(f"| {measure} | " + " | ".join(cells) + f" | {verdict} |")
    lines += [
        "",
        "| lossless GI-512, dB | " + " | ".join(Path(r["mesh"]).stem for r in rows) + " |",
    ]
    lines.append("|---" * (len(rows) + 1) + "|")
    for measure in _measures(rows):
        figures = [r["scores_dB"]["gi512_lossless"][measure] for r in rows]
        lines.append(f"| {measure} | " + " | ".join(f"{x:.1f}" for x in figures) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.quality", description=__doc__)
    parser.add_argument("--meshes", nargs="+", help="stem prefixes of the shared meshes")
    parser.add_argument("--table", nargs="+", metavar="JSON", help="print earlier runs' table")
    parser.add_argument(
        "--measures",
        nargs="+",
        choices=MEASURES,
        default=list(MEASURES),
        help="compute only these measures (default: all)",
    )
    args = parser.parse_args(argv)
    measures = tuple(m for m in MEASURES if m in args.measures)
    if args.table:
        rows = [row for name in args.table for row in json.loads(Path(name).read_text())["rows"]]
        print(markdown(rows))
        return 0
    paths = sorted(SHARED.glob("*.ply"))
    if args.meshes:
        paths = [p for p in paths if any(p.stem.startswith(m) for m in args.meshes)]
    if not paths:
        print(f"bench.quality: no shared mesh matches in {SHARED}", file=sys.stderr)
        return 2
    rows = []
    for path in paths:
        print(f"bench.quality: {path.name}", file=sys.stderr, flush=True)
        rows.append(mesh_row(path, measures))
    result = {
        "setup": {
            "tolerances": TOLERANCES,
            "resolutions": RESOLUTIONS,
            "split": SPLIT,
            "bpp": BPP,
            "samples": SAMPLES,
            "nothing_scale": NOTHING_SCALE,
            "fold_share": FOLD_SHARE,
            "measures": measures,
            "views": VIEWS,
            "render_size": RENDER_SIZE,
        },
        "rows": rows,
        "summary": summarize(rows),
        "paper_scale": {
            f"dH_{form}": {r["mesh"]: r["scores_dB"]["gi512_lossless"][f"dH_{form}"] for r in rows}
            for form in ("integrated", "pointwise", "uniform")
            if f"dH_{form}" in measures
        },
        "paper_bimba_gi_dB": 35.0,
    }
    json.dump(result, sys.stdout, indent=2)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
