"""``sgi info MESH``: topology, bounding box and the validation verdict; ``sgi info MODEL.sgi``:
what the file holds and where its bytes go."""

from __future__ import annotations

import sys
from pathlib import Path

from sgi.codec import model as codec
from sgi.codec.container import read_container
from sgi.codec.mesh import analyze, read_mesh_arrays, repair
from sgi.tools.arguments import add_mesh_arguments


def register(sub) -> None:
    p = sub.add_parser(
        "info",
        help="report a mesh's topology and whether SGI can use it",
        description=(
            "Print vertices, faces, genus, connected components, boundary loops, bounding "
            "box and every validation problem of MESH. Exits 0 when SGI can use the mesh "
            "and 2 when it cannot (the report is still printed). Given a .sgi file: its format "
            "version, kind, layers, how the connectivity travels, and its bytes by part (header, "
            "side information, layers) with bits per input vertex and per top-layer pixel."
        ),
    )
    add_mesh_arguments(p)
    p.add_argument("--json", action="store_true", help="print the report as JSON on stdout")
    p.set_defaults(func=run)


def model_report(path: str) -> dict:
    """What a ``.sgi`` file holds and where its bytes go (the file is checked, not decoded)."""
    from sgi.tools.encode import file_breakdown

    container = read_container(path)
    header = container.header
    total = Path(path).stat().st_size
    entries = header.get("layers", [])
    codestreams = codec.layer_codestreams(container)
    # As `sgi eval` counts them: the sections, a compact file's main headers inflated.
    layer_bytes = sum(
        e["bytes"] + (e.get("main_header_bytes", 0) if e["bytes"] else 0) for e in entries
    )
    mesh = header.get("mesh", {})
    n = mesh.get("vertices") if isinstance(mesh, dict) else None
    budget = header.get("budget", {})
    pixels = budget.get("pixels") if isinstance(budget, dict) else None
    per_pixel = isinstance(pixels, int) and pixels > 0
    return {
        "model": path,
        "format_version": container.version,
        "kind": header.get("kind"),
        "grid_only": codec.is_grid_only(container),
        "connectivity": codec.side_coding(container),
        "compact": codec.is_compact(container),
        "vertices": n,
        "layers": [
            {"width": e.get("width"), "height": e.get("height"), "bytes": len(c)}
            for e, c in zip(entries, codestreams, strict=True)
        ],
        "budget_scope": budget.get("scope", "layers") if isinstance(budget, dict) else None,
        "total_bytes": total,
        "layer_bytes": layer_bytes,
        "bytes_by_part": file_breakdown(container),
        "bits_per_vertex": 8.0 * total / n if isinstance(n, int) and n > 0 else None,
        "bpp": 8.0 * layer_bytes / pixels if per_pixel else None,
        "total_bpp": 8.0 * total / pixels if per_pixel else None,
    }


def run(args):
    if Path(args.mesh).suffix.lower() == ".sgi":
        result = model_report(args.mesh)
        if not args.json:
            parts = ", ".join(f"{k} {v}" for k, v in result["bytes_by_part"].items())
            layers = ", ".join(
                f"{x['width']}x{x['height']} {x['bytes']} B" for x in result["layers"]
            )
            print(
                f"{args.mesh}: format {result['format_version']}, {result['kind']}, "
                + ("grid-only" if result["grid_only"] else f"{result['connectivity']} connectivity")
                + f", {result['vertices']} input vertices\n  layers [{layers}]\n"
                f"  {result['total_bytes']} bytes ({parts}); "
                f"{result['bits_per_vertex']:.2f} bits per input vertex"
                + (
                    f", {result['total_bpp']:.3f} bpp in all, {result['bpp']:.3f} of layers"
                    if result["bpp"] is not None
                    else ""
                ),
            )
        return result
    vertices, faces = read_mesh_arrays(args.mesh)
    actions: list[str] = []
    if args.repair:
        vertices, faces, actions = repair(vertices, faces)
    report = analyze(vertices, faces)
    result = {"mesh": args.mesh, **report.to_dict(), "repairs": actions}
    if not args.json:
        lines = [
            f"{args.mesh}: {report.vertices} vertices, {report.faces} faces, {report.edges} edges",
            f"  components {report.components}, boundary loops {report.boundary_loops}, "
            f"genus {report.genus if report.genus is not None else 'undefined'}",
            f"  bounding box {report.bbox_min} .. {report.bbox_max}",
        ]
        lines += [f"  repaired: {a}" for a in actions]
        lines.append("  valid for SGI" if report.ok else "  NOT valid for SGI:")
        lines += [f"    - {p}" for p in report.problems]
        print("\n".join(lines))  # the report: stdout (issue 16: `sgi info > report.txt`)
    if not report.ok:
        print(f"sgi info: error: {args.mesh}: {report.problems[0]}", file=sys.stderr)
    return result, (0 if report.ok else 2)
