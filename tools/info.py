"""``sgi info MESH``: topology, bounding box and the validation verdict."""

from __future__ import annotations

import sys

from sgi.codec.mesh import analyze, read_mesh_arrays, repair
from sgi.tools.arguments import add_mesh_arguments


def register(sub) -> None:
    p = sub.add_parser(
        "info",
        help="report a mesh's topology and whether SGI can use it",
        description=(
            "Print vertices, faces, genus, connected components, boundary loops, bounding "
            "box and every validation problem of MESH. Exits 0 when SGI can use the mesh "
            "and 2 when it cannot (the report is still printed)."
        ),
    )
    add_mesh_arguments(p)
    p.add_argument("--json", action="store_true", help="print the report as JSON on stdout")
    p.set_defaults(func=run)


def run(args):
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
        print("\n".join(lines), file=sys.stderr)
    if not report.ok:
        print(f"sgi info: error: {args.mesh}: {report.problems[0]}", file=sys.stderr)
    return result, (0 if report.ok else 2)
