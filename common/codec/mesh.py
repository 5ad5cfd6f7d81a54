"""Mesh input: loading, validation at the boundary, safe repair, normalization.

SGI needs a closed, connected, orientable 2-manifold of genus 0 (the paper,
section 3.2).  Everything downstream trusts the arrays that :func:`load_mesh`
returns, so every check happens here, once.
"""

from __future__ import annotations

import dataclasses
import os
import stat
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from sgi.codec import constants
from sgi.errors import MeshError
from sgi.files import MESH_SUFFIXES, write_atomic

#: File extensions trimesh reads for us, without reordering vertices.

#: The bundled default model (public domain, see data/README.md).
DEFAULT_MESH = Path(__file__).resolve().parents[1] / "data" / "spot.ply"


#: Most a float32 centre may move the normalized box, as a share of its size.
CENTER_SHIFT = 2.0**-20


@dataclass(frozen=True)
class Normalization:
    """The similarity that takes input units to the unit cube and back.

    ``unit = (x - center) * scale + 0.5``: the bounding box is centred in
    [0, 1]^3 and its longest side becomes 1, so the paper's tolerances
    (given "for a model normalized to a unit cube") apply as they are.
    """

    center: tuple[float, float, float]
    scale: float

    @classmethod
    def of(cls, vertices: np.ndarray) -> Normalization:
        lo, hi = vertices.min(axis=0), vertices.max(axis=0)
        extent = float((hi - lo).max())
        if not extent > 0:
            raise MeshError("mesh has zero extent: all vertices coincide")
        center = (lo + hi) / 2
        # As float32 values, which the header stores in 4 bytes each
        # (sgi.records.pack_map_compact): the centre the nearest, unless that moves
        # the box by more than CENTER_SHIFT of its size (a small mesh far from the
        # origin keeps float64); the scale the largest float32 that keeps the box
        # inside the unit cube about that centre.
        with np.errstate(over="ignore", invalid="ignore"):
            center32 = center.astype(np.float32).astype(np.float64)
            if np.all(np.abs(center32 - center) <= CENTER_SHIFT * extent):
                center = center32
            half = float(np.maximum(hi - center, center - lo).max())
            scale = 0.5 / half
            scale32 = np.float32(scale)
            if np.isfinite(scale32) and float(scale32) > scale:
                scale32 = np.nextafter(scale32, np.float32(0))
        # A scale beyond float32's range (a mesh of extent 1e-90 or 1e154), or a
        # subnormal one that float32 holds only roughly, keeps its float64 value.
        close = abs(float(scale32) - scale) <= CENTER_SHIFT * scale
        if np.isfinite(scale32) and scale32 > 0 and close:
            scale = float(scale32)
        return cls(tuple(float(c) for c in center), float(scale))

    def to_unit(self, points: np.ndarray) -> np.ndarray:
        """Input units -> unit cube. ``points : (..., 3) float64``."""
        return (np.asarray(points, float) - np.asarray(self.center)) * self.scale + 0.5

    def from_unit(self, points: np.ndarray) -> np.ndarray:
        """Unit cube -> input units. ``points : (..., 3) float64``."""
        return (np.asarray(points, float) - 0.5) / self.scale + np.asarray(self.center)

    def lengths_from_unit(self, lengths):
        """A distance in unit-cube units, in input units."""
        return np.asarray(lengths, float) / self.scale


@dataclass(frozen=True)
class Mesh:
    """A validated closed genus-0 triangle mesh.

    Attributes
    ----------
    vertices : (n, 3) float64, in the input's units, in the input's order.
    faces : (m, 3) int64, counter-clockwise seen from outside when the input
        was oriented that way.
    normalization : maps ``vertices`` to the unit cube and back.
    source : where it was loaded from, if anywhere.
    repairs : what ``repair=True`` changed, one sentence each.
    """

    vertices: np.ndarray
    faces: np.ndarray
    normalization: Normalization
    source: str | None = None
    repairs: tuple[str, ...] = ()

    @property
    def unit_vertices(self) -> np.ndarray:
        """``(n, 3) float64``: the vertices in unit-cube units."""
        return self.normalization.to_unit(self.vertices)

    @property
    def n_vertices(self) -> int:
        return len(self.vertices)

    def content_hash(self) -> str:
        """A digest of the geometry and connectivity, for caches."""
        import hashlib

        h = hashlib.sha256()
        h.update(np.ascontiguousarray(self.vertices, "<f8").tobytes())
        h.update(np.ascontiguousarray(self.faces, "<i8").tobytes())
        return h.hexdigest()


@dataclass
class MeshReport:
    """Topology and validity facts of a triangle soup, for ``sgi info``."""

    vertices: int
    faces: int
    edges: int = 0
    components: int = 0
    boundary_loops: int = 0
    boundary_edges: int = 0
    euler_characteristic: int | None = None
    genus: int | None = None
    nonfinite_vertices: int = 0
    unreferenced_vertices: int = 0
    duplicate_vertices: int = 0
    degenerate_faces: int = 0
    non_manifold_edges: int = 0
    non_manifold_vertices: int = 0
    inconsistent_edges: int = 0
    bbox_min: list[float] = field(default_factory=list)
    bbox_max: list[float] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["valid"] = self.ok
        return d


# --------------------------------------------------------------------------- #
# Reading


def read_mesh_arrays(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read vertices and faces from OBJ, PLY, OFF, STL or GLB, keeping order.

    Returns ``V : (n, 3) float64`` and ``F : (m, 3) int64``.  Raises
    :class:`MeshError` if the file is missing, unreadable or holds no triangles.
    """
    path = Path(path)
    _check_regular_file(path)
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise MeshError(
            f"{path}: unsupported format {suffix or '(none)'!r}; "
            f"use one of {', '.join(MESH_SUFFIXES)}"
        )
    try:
        import trimesh

        # process=False keeps the file's vertex order and count: SGI layers,
        # cut vertices and error measures are all indexed by input vertex.
        loaded = trimesh.load(path, process=False, force="mesh")
    except ImportError as exc:  # a module trimesh needs for this file is not installed
        raise MeshError(
            f"{path}: cannot read mesh: trimesh needs the Python module {exc.name!r}, "
            "which is not installed"
        ) from None
    except Exception as exc:  # trimesh raises many kinds; all mean "unreadable"
        raise MeshError(f"{path}: cannot read mesh ({type(exc).__name__}: {exc})") from None
    vertices = np.asarray(getattr(loaded, "vertices", np.empty((0, 3))), dtype=np.float64)
    faces = np.asarray(getattr(loaded, "faces", np.empty((0, 3))), dtype=np.int64)
    if vertices.size == 0 or faces.size == 0:
        raise MeshError(f"{path}: mesh is empty ({len(vertices)} vertices, {len(faces)} faces)")
    if vertices.ndim != 2 or vertices.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3:
        raise MeshError(f"{path}: expected triangles in 3D, got faces of shape {faces.shape}")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise MeshError(f"{path}: face indices outside 0..{len(vertices) - 1}")
    return vertices, faces


# --------------------------------------------------------------------------- #
# Analysis


def _check_regular_file(path: Path) -> None:
    """:class:`MeshError` naming what ``path`` is when it is not a readable regular file."""
    try:
        mode = path.stat().st_mode  # follows symlinks; a loop raises ELOOP
    except FileNotFoundError:
        kind = "a broken symbolic link" if path.is_symlink() else "no such file"
        raise MeshError(f"{path}: {kind}") from None
    except OSError as exc:
        raise MeshError(f"{path}: cannot read: {exc.strerror or exc}") from None
    kinds = ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO"), (stat.S_ISSOCK, "a socket"))
    for test, kind in kinds:
        if test(mode):
            raise MeshError(f"{path}: {kind}, not a mesh file")
    if not stat.S_ISREG(mode):
        raise MeshError(f"{path}: not a regular file")


def obj_vertex_lines(path: Path) -> int:
    """The ``v`` lines of an OBJ file: trimesh drops vertices no face uses, even unprocessed."""
    count = 0
    with open(path, "rb") as f:
        for line in f:
            if line.startswith((b"v ", b"v\t")):
                count += 1
    return count


def unit_scaled(vertices: np.ndarray) -> np.ndarray:
    """``(n, 3)``: the vertices in their bounding box's units (longest side 1).

    Validation works on these, so that a sphere scaled by 1e154 (whose squared
    lengths overflow) or 1e-90 (whose areas underflow) is judged as the sphere.
    """
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    extent = float((hi - lo).max())
    if not (np.isfinite(extent) and extent > 0):
        return vertices
    return (vertices - (lo + hi) / 2) / extent


def _half_edges(faces: np.ndarray) -> np.ndarray:
    """``(3m, 2) int64`` directed edges (a, b) of every face, face-major."""
    return faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)


def _edge_table(faces: np.ndarray):
    """Undirected edges, with each half-edge's edge id and each edge's face count."""
    half = _half_edges(faces)
    key = np.sort(half, axis=1)
    edges, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    return half, edges, inverse.ravel(), counts


def _face_areas2(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Twice the area of every face, ``(m,) float64``."""
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    return np.linalg.norm(np.cross(b - a, c - a), axis=1)


def duplicate_vertex_groups(vertices: np.ndarray) -> np.ndarray:
    """For every vertex, the index of the first vertex at the same position."""
    vertices = unit_scaled(vertices)
    lo = vertices.min(axis=0)
    diag = float(np.linalg.norm(vertices.max(axis=0) - lo)) or 1.0
    grid = np.round((vertices - lo) / (diag * constants.DUPLICATE_VERTEX_TOL))
    _, first, inverse = np.unique(grid, axis=0, return_index=True, return_inverse=True)
    return first[inverse.ravel()]


def _degenerate_mask(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    vertices = unit_scaled(vertices)
    diag = float(np.linalg.norm(vertices.max(axis=0) - vertices.min(axis=0))) or 1.0
    repeated = (
        (faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2]) | (faces[:, 0] == faces[:, 2])
    )
    return repeated | (_face_areas2(vertices, faces) <= 2 * constants.DEGENERATE_AREA_TOL * diag**2)


def _non_manifold_vertex_count(n: int, faces: np.ndarray, half, inverse, counts) -> int:
    """Vertices whose incident faces do not form one edge-connected fan."""
    # Corner id 3*f + i is vertex faces[f, i] in face f.  Two corners of the
    # same vertex are joined when their faces share a (manifold) edge at it.
    order = np.argsort(inverse, kind="stable")
    ids = inverse[order]
    pair = np.flatnonzero((ids[:-1] == ids[1:]) & (counts[ids[:-1]] == 2))
    h1, h2 = order[pair], order[pair + 1]  # half-edge ids; face = id // 3
    f1, f2 = h1 // 3, h2 // 3
    rows, cols = [], []
    for end in (0, 1):
        v = half[h1, end]
        c1 = 3 * f1 + np.argmax(faces[f1] == v[:, None], axis=1)
        c2 = 3 * f2 + np.argmax(faces[f2] == v[:, None], axis=1)
        rows.append(c1)
        cols.append(c2)
    rows, cols = np.concatenate(rows), np.concatenate(cols)
    nc = 3 * len(faces)
    graph = sp.coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(nc, nc))
    _, label = connected_components(graph, directed=False)
    corner_vertex = faces.ravel()
    fans = np.unique(np.stack([corner_vertex, label], axis=1), axis=0)[:, 0]
    return int((np.bincount(fans, minlength=n) > 1).sum())


def _boundary_successors(half: np.ndarray, inverse: np.ndarray, counts: np.ndarray):
    """Directed boundary half-edges (a -> b) as arrays, in face order."""
    boundary = counts[inverse] == 1
    return half[boundary, 0], half[boundary, 1]


def analyze(vertices: np.ndarray, faces: np.ndarray) -> MeshReport:
    """Everything ``sgi info`` reports about a triangle soup, problems included.

    ``vertices : (n, 3) float64``, ``faces : (m, 3) int64``.  Never raises on
    bad geometry: a problem becomes a sentence in ``report.problems``, in the
    order :func:`validate` checks them.
    """
    n, m = len(vertices), len(faces)
    report = MeshReport(vertices=n, faces=m)
    finite = np.isfinite(vertices).all(axis=1)
    report.nonfinite_vertices = int((~finite).sum())
    if finite.any():
        report.bbox_min = vertices[finite].min(axis=0).tolist()
        report.bbox_max = vertices[finite].max(axis=0).tolist()
    problems = report.problems
    if report.nonfinite_vertices:
        problems.append(
            f"mesh has {report.nonfinite_vertices} vertices with non-finite coordinates"
        )
        return report

    referenced = np.zeros(n, bool)
    referenced[faces.ravel()] = True
    report.unreferenced_vertices = int(n - referenced.sum())
    report.duplicate_vertices = int((duplicate_vertex_groups(vertices) != np.arange(n)).sum())
    report.degenerate_faces = int(_degenerate_mask(vertices, faces).sum())

    half, edges, inverse, counts = _edge_table(faces)
    report.edges = len(edges)
    report.non_manifold_edges = int((counts > 2).sum())
    report.boundary_edges = int((counts == 1).sum())
    # A manifold edge seen twice in the same direction means the two faces
    # disagree about orientation (or the surface is non-orientable).
    _, dcounts = np.unique(half, axis=0, return_counts=True)
    report.inconsistent_edges = int((dcounts > 1).sum())
    report.non_manifold_vertices = _non_manifold_vertex_count(n, faces, half, inverse, counts)

    graph = sp.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    report.components = len(np.unique(label[referenced]))
    b = np.flatnonzero(counts == 1)
    if len(b):
        bgraph = sp.coo_matrix((np.ones(len(b)), (edges[b, 0], edges[b, 1])), shape=(n, n))
        _, blabel = connected_components(bgraph, directed=False)
        report.boundary_loops = len(np.unique(blabel[np.unique(edges[b])]))
    chi = int(referenced.sum()) - len(edges) + m
    report.euler_characteristic = chi
    manifold = not (report.non_manifold_edges or report.non_manifold_vertices)
    if manifold and report.components == 1:
        report.genus = (2 - chi - report.boundary_loops) // 2

    if report.unreferenced_vertices:
        problems.append(f"mesh has {report.unreferenced_vertices} vertices used by no face")
    if report.duplicate_vertices:
        problems.append(
            f"mesh has {report.duplicate_vertices} duplicate vertices "
            "(same position as another vertex); --repair merges them"
        )
    if report.degenerate_faces:
        problems.append(
            f"mesh has {report.degenerate_faces} degenerate (zero-area) faces; --repair drops them"
        )
    if report.non_manifold_edges:
        problems.append(
            f"mesh has {report.non_manifold_edges} non-manifold edges "
            "(shared by more than two faces)"
        )
    if report.non_manifold_vertices:
        problems.append(
            f"mesh has {report.non_manifold_vertices} non-manifold vertices "
            "(faces around them form more than one fan)"
        )
    if report.inconsistent_edges:
        problems.append(
            f"mesh has {report.inconsistent_edges} edges whose two faces disagree about "
            "orientation; SGI needs an orientable, consistently oriented surface"
        )
    if report.boundary_loops:
        problems.append(
            f"mesh has {report.boundary_loops} boundary loops "
            f"({report.boundary_edges} open edges); SGI needs a closed surface"
            + (f"; --repair fills holes of up to {constants.MAX_REPAIR_HOLE_EDGES} edges")
        )
    if report.components > 1:
        problems.append(f"mesh has {report.components} connected components; SGI needs exactly one")
    if report.genus is not None and report.genus != 0 and not report.boundary_loops:
        problems.append(f"mesh has genus {report.genus}; SGI needs genus 0 (a topological sphere)")
    return report


# --------------------------------------------------------------------------- #
# Repair


def repair(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Fix what can be fixed without guessing; say what was done.

    Merges duplicate vertices, drops degenerate and repeated faces and unused
    vertices, and fills boundary loops of up to
    ``constants.MAX_REPAIR_HOLE_EDGES`` edges with a fan around a new centroid
    vertex.  Vertex order is kept apart from removed vertices (later ones
    shift down) and appended fan centres.
    """
    actions: list[str] = []
    if not np.isfinite(vertices).all():
        return vertices, faces, actions  # nothing safe to do; validation says why

    rep = duplicate_vertex_groups(vertices)
    merged = int((rep != np.arange(len(vertices))).sum())
    if merged:
        faces = rep[faces]
        actions.append(f"merged {merged} duplicate vertices")

    bad = _degenerate_mask(vertices, faces)
    if bad.any():
        faces = faces[~bad]
        actions.append(f"dropped {int(bad.sum())} degenerate faces")

    _, first = np.unique(np.sort(faces, axis=1), axis=0, return_index=True)
    if len(first) < len(faces):
        actions.append(f"dropped {len(faces) - len(first)} repeated faces")
        faces = faces[np.sort(first)]

    used = np.zeros(len(vertices), bool)
    used[faces.ravel()] = True
    if not used.all():
        remap = np.cumsum(used) - 1
        faces = remap[faces]
        vertices = vertices[used]
        actions.append(f"removed {int((~used).sum())} vertices used by no face")

    vertices, faces, filled = _fill_small_holes(vertices, faces)
    if filled:
        actions.append(
            f"filled {len(filled)} holes of {', '.join(map(str, filled))} edges with fans"
        )
    return vertices, faces, actions


def _fill_small_holes(vertices, faces):
    half, _, inverse, counts = _edge_table(faces)
    tails, heads = _boundary_successors(half, inverse, counts)
    if len(tails) == 0 or len(np.unique(tails)) != len(tails):
        return vertices, faces, []  # none, or a non-manifold boundary we leave alone
    successor = dict(zip(tails.tolist(), heads.tolist(), strict=True))
    seen: set[int] = set()
    new_vertices, new_faces, sizes = [], [], []
    for start in tails.tolist():
        if start in seen:
            continue
        loop = [start]
        seen.add(start)
        nxt = successor.get(start)
        while nxt is not None and nxt != start and nxt not in seen and len(loop) <= len(tails):
            loop.append(nxt)
            seen.add(nxt)
            nxt = successor.get(nxt)
        if nxt != start or len(loop) > constants.MAX_REPAIR_HOLE_EDGES:
            continue
        loop_arr = np.array(loop)
        centre = len(vertices) + len(new_vertices)
        new_vertices.append(vertices[loop_arr].mean(axis=0))
        # The hole's faces run against the boundary's direction.
        new_faces.append(np.stack([np.roll(loop_arr, -1), loop_arr, np.full(len(loop), centre)], 1))
        sizes.append(len(loop))
    if not sizes:
        return vertices, faces, []
    return (
        np.vstack([vertices, np.array(new_vertices)]),
        np.vstack([faces] + new_faces),
        sizes,
    )


# --------------------------------------------------------------------------- #
# Entry points


def validate(vertices: np.ndarray, faces: np.ndarray, name: str = "mesh") -> MeshReport:
    """Raise :class:`MeshError` with the first problem, or return the report."""
    report = analyze(vertices, faces)
    if report.problems:
        raise MeshError(f"{name}: {report.problems[0]}")
    return report


def mesh_from_arrays(
    vertices, faces, *, repair_mesh: bool = False, name: str = "mesh", source=None
) -> Mesh:
    """Validate (optionally repair) arrays and wrap them as a :class:`Mesh`."""
    vertices = np.ascontiguousarray(vertices, dtype=np.float64)
    faces = np.ascontiguousarray(faces, dtype=np.int64)
    actions: list[str] = []
    if repair_mesh:
        vertices, faces, actions = repair(vertices, faces)
    validate(vertices, faces, name)
    return Mesh(vertices, faces, Normalization.of(vertices), source, tuple(actions))


def load_mesh(path: str | os.PathLike | None = None, *, repair_mesh: bool = False) -> Mesh:
    """Load and validate a closed genus-0 mesh; ``None`` loads the bundled Spot."""
    path = Path(path) if path is not None else DEFAULT_MESH
    vertices, faces = read_mesh_arrays(path)
    dropped = obj_vertex_lines(path) - len(vertices) if path.suffix.lower() == ".obj" else 0
    if dropped > 0 and not repair_mesh:
        # The rule of every other format (see analyze): unused vertices are refused.
        raise MeshError(f"{path}: mesh has {dropped} vertices used by no face")
    mesh = mesh_from_arrays(
        vertices, faces, repair_mesh=repair_mesh, name=str(path), source=str(path)
    )
    if dropped > 0:
        repairs = (*mesh.repairs, f"removed {dropped} vertices used by no face")
        mesh = dataclasses.replace(mesh, repairs=repairs)
    return mesh


def save_mesh(path: str | os.PathLike, vertices: np.ndarray, faces: np.ndarray) -> None:
    """Write a mesh (format from the suffix) atomically: all of it or nothing.

    PLY is written here (:func:`ply_bytes`); other formats by trimesh.
    """
    path = Path(path)
    kind = path.suffix.lower().lstrip(".")
    if kind == "ply":
        write_atomic(path, ply_bytes(vertices, faces))
        return
    import trimesh

    data = trimesh.Trimesh(vertices, faces, process=False).export(file_type=kind)
    write_atomic(path, data.encode() if isinstance(data, str) else data)


def ply_bytes(vertices: np.ndarray, faces: np.ndarray, chunk: int = 1 << 16) -> bytearray:
    """A binary little-endian PLY of ``vertices (n, 3)`` (as float32) and ``faces (m, 3)`` (int32).

    The layout trimesh writes, filled in one buffer a chunk at a time: 12
    bytes a vertex and 13 a face, where trimesh's export (and its import,
    about 40 MB) took some 110 MB more for a 1024 x 1024 grid mesh (issue 15).
    """
    vertices, faces = np.asarray(vertices), np.asarray(faces)
    n, m = len(vertices), len(faces)
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment sgi\n"
        f"element vertex {n}\nproperty float x\nproperty float y\nproperty float z\n"
        f"element face {m}\nproperty list uchar int vertex_indices\nend_header\n"
    ).encode()
    out = bytearray(len(header) + 12 * n + 13 * m)
    out[: len(header)] = header
    at = len(header)
    v = np.frombuffer(out, dtype="<f4", count=3 * n, offset=at).reshape(n, 3)
    f = np.frombuffer(
        out, dtype=np.dtype([("count", "u1"), ("index", "<i4", (3,))]), count=m, offset=at + 12 * n
    )
    for a in range(0, n, chunk):
        v[a : a + chunk] = vertices[a : a + chunk]
    f["count"] = 3
    for a in range(0, m, chunk):
        f["index"][a : a + chunk] = faces[a : a + chunk]
    return out
