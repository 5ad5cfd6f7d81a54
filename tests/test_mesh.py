"""Mesh input: formats, vertex order, every validation error, repair, normalization."""

from __future__ import annotations

import json
import re
import subprocess
import sys

import numpy as np
import pytest
import trimesh

from sgi.codec.mesh import Normalization, analyze, load_mesh, mesh_from_arrays, read_mesh_arrays
from sgi.errors import MeshError

OCTA_V = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)
OCTA_F = np.array(
    [[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]]
)
TETRA_V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
TETRA_F = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])


def run_sgi(*args, cwd=None):
    return subprocess.run(
        [sys.executable, "-m", "sgi.tools.cli", *map(str, args)],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=300,
    )


def write_off(path, vertices, faces):
    lines = ["OFF", f"{len(vertices)} {len(faces)} 0"]
    lines += [" ".join(repr(float(c)) for c in v) for v in vertices]
    lines += ["3 " + " ".join(str(int(i)) for i in f) for f in faces]
    path.write_text("\n".join(lines) + "\n")
    return path


def test_octahedron_is_valid_genus_zero():
    report = analyze(OCTA_V, OCTA_F)
    assert report.ok, report.problems
    assert (report.genus, report.components, report.boundary_loops) == (0, 1, 0)
    assert report.euler_characteristic == 2 and report.edges == 12


@pytest.mark.parametrize("suffix", [".obj", ".ply", ".off", ".glb"])
def test_formats_keep_vertex_order(tmp_path, load_shared, suffix):
    spot = load_shared("spot")
    path = tmp_path / f"spot{suffix}"
    trimesh.Trimesh(spot.vertices, spot.faces, process=False).export(path)
    loaded = load_mesh(path)
    assert loaded.faces.shape == spot.faces.shape
    np.testing.assert_array_equal(loaded.faces, spot.faces)
    # OBJ and OFF are text, GLB float32: equal to float32 rounding.
    np.testing.assert_allclose(loaded.vertices, spot.vertices, rtol=0, atol=1e-6)


def test_stl_needs_repair_and_repair_welds_it(tmp_path, load_shared):
    spot = load_shared("spot")
    path = tmp_path / "spot.stl"
    trimesh.Trimesh(spot.vertices, spot.faces, process=False).export(path)
    with pytest.raises(MeshError, match="duplicate vertices"):
        load_mesh(path)
    repaired = load_mesh(path, repair_mesh=True)
    assert repaired.n_vertices == spot.n_vertices
    assert any("merged" in a for a in repaired.repairs)


def _bad_meshes():
    """(name, vertices, faces, expected message) for every validation error."""
    nan = OCTA_V.copy()
    nan[2, 1] = np.nan
    # A vertex exactly on edge (0, 2) splits face 0 into three; one is flat.
    mid = np.vstack([OCTA_V, (OCTA_V[0] + OCTA_V[2]) / 2])
    flat_f = np.vstack([OCTA_F[1:], [[0, 2, 6], [2, 4, 6], [4, 0, 6]]])
    dup_v = np.vstack([OCTA_V, OCTA_V[4]])
    dup_f = OCTA_F.copy()
    dup_f[0, 2] = 6
    fin_v = np.vstack([TETRA_V, [[0.5, -1, 0.5], [0.5, -1, -0.5]]])  # second tetra on edge 0-1
    fin_f = np.vstack([TETRA_F, [[0, 1, 4], [0, 5, 1], [0, 4, 5], [1, 5, 4]]])
    bow_v = np.vstack([TETRA_V, -TETRA_V[1:]])  # two tetrahedra sharing vertex 0
    bow_f = np.vstack([TETRA_F, np.where(TETRA_F == 0, 0, TETRA_F + 3)[:, ::-1]])
    two_v = np.vstack([OCTA_V, OCTA_V + 5])
    two_f = np.vstack([OCTA_F, OCTA_F + 6])
    flipped = OCTA_F.copy()
    flipped[3] = flipped[3, ::-1]
    torus = trimesh.creation.torus(major_radius=1.0, minor_radius=0.3)
    return [
        ("nonfinite", nan, OCTA_F, "1 vertices with non-finite coordinates"),
        ("degenerate", mid, flat_f, "1 degenerate (zero-area) faces"),
        ("duplicate", dup_v, dup_f, "1 duplicate vertices"),
        ("nonmanifold-edge", fin_v, fin_f, "1 non-manifold edges"),
        ("nonmanifold-vertex", bow_v, bow_f, "1 non-manifold vertices"),
        ("open", OCTA_V, OCTA_F[1:], "1 boundary loops"),
        ("components", two_v, two_f, "2 connected components"),
        ("orientation", OCTA_V, flipped, "disagree about orientation"),
        ("genus", np.asarray(torus.vertices), np.asarray(torus.faces), "genus 1"),
    ]


@pytest.mark.parametrize(
    "name,vertices,faces,message", _bad_meshes(), ids=lambda x: x if isinstance(x, str) else ""
)
def test_validation_errors(name, vertices, faces, message):
    with pytest.raises(MeshError, match=re.escape(message)):
        mesh_from_arrays(vertices, faces, name=name)


@pytest.mark.parametrize("case", [c[0] for c in _bad_meshes()])
def test_cli_refuses_bad_mesh_with_status_2_and_no_output(tmp_path, case):
    name, vertices, faces, message = next(c for c in _bad_meshes() if c[0] == case)
    path = write_off(tmp_path / f"{name}.off", vertices, faces)
    out = tmp_path / "out"
    proc = run_sgi("spectrum", path, "--m", "4", "--out", out, "--quiet")
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], proc.stderr
    assert not out.exists()
    assert [p.name for p in tmp_path.iterdir()] == [path.name]  # no scratch left behind
    info = run_sgi("info", path, "--json")
    assert info.returncode == 2
    assert json.loads(info.stdout)["valid"] is False


@pytest.mark.parametrize(
    "content,message",
    [
        (None, "no such file"),
        (b"ply\nformat ascii 1.0\nelement vertex 3\nend_header\nnot numbers\n", "cannot read"),
        (b"OFF\n0 0 0\n", "empty"),
    ],
)
def test_unreadable_or_empty_files(tmp_path, content, message):
    path = tmp_path / ("missing.ply" if content is None else "bad.ply")
    if content is not None:
        path = path.with_suffix(".off") if content.startswith(b"OFF") else path
        path.write_bytes(content)
    with pytest.raises(MeshError, match=re.escape(message)):
        read_mesh_arrays(path)
    proc = run_sgi("info", path)
    assert proc.returncode == 2 and message in proc.stderr


def test_unsupported_suffix(tmp_path):
    path = tmp_path / "mesh.xyz"
    path.write_text("1 2 3\n")
    with pytest.raises(MeshError, match="unsupported format"):
        read_mesh_arrays(path)


def test_repair_fills_holes_merges_and_drops(tmp_path):
    # Octahedron with one face missing and a duplicated vertex.
    vertices = np.vstack([OCTA_V, OCTA_V[4]])
    faces = OCTA_F[1:].copy()
    faces[faces == 4] = 6  # every use of the top vertex goes through the copy...
    faces[0, faces[0] == 6] = 4  # ...except one, so the two must be merged
    path = write_off(tmp_path / "holey.off", vertices, faces)
    assert run_sgi("info", path).returncode == 2
    proc = run_sgi("info", path, "--repair", "--json")
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    assert result["valid"] and result["genus"] == 0
    assert any("merged 1 duplicate" in a for a in result["repairs"])
    assert any("filled 1 holes of 3 edges" in a for a in result["repairs"])
    mesh = mesh_from_arrays(vertices, faces, repair_mesh=True)
    # Seven vertices, the copy merged away, one fan centre added.
    assert mesh.n_vertices == 7 - 1 + 1
    np.testing.assert_array_equal(mesh.vertices[:6], OCTA_V)


def test_info_json_fields():
    proc = run_sgi("info", "--json")
    assert proc.returncode == 0, proc.stderr
    info = json.loads(proc.stdout)
    assert info["vertices"] == 2930 and info["faces"] == 5856
    assert (info["genus"], info["components"], info["boundary_loops"]) == (0, 1, 0)
    assert info["valid"] is True and info["problems"] == []
    assert len(info["bbox_min"]) == 3 and all(
        lo < hi for lo, hi in zip(info["bbox_min"], info["bbox_max"], strict=True)
    )


def test_normalization_round_trip_and_unit_cube(load_shared):
    mesh = load_shared("nefertiti")
    unit = mesh.unit_vertices
    extent = unit.max(axis=0) - unit.min(axis=0)
    assert extent.max() == pytest.approx(1.0)
    assert unit.min() >= -1e-12 and unit.max() <= 1 + 1e-12
    np.testing.assert_allclose(mesh.normalization.from_unit(unit), mesh.vertices, atol=1e-9)
    n = Normalization.of(OCTA_V * 3 + 7)
    assert n.scale == pytest.approx(1 / 6)
    assert n.lengths_from_unit(0.01) == pytest.approx(0.06)


def test_shared_meshes_are_valid(load_shared):
    for name in ("spot", "armadillo", "nefertiti"):
        mesh = load_shared(name)
        report = analyze(mesh.vertices, mesh.faces)
        assert report.ok and report.genus == 0, (name, report.problems)


# --------------------------------------------------------------------------- #
# Errors that say what is wrong (issue 15)


def test_a_directory_fifo_or_symlink_loop_is_named_for_what_it_is(tmp_path):
    import os

    from sgi.codec.mesh import load_mesh
    from sgi.errors import MeshError

    (tmp_path / "dir.ply").mkdir()
    os.mkfifo(tmp_path / "pipe.ply")  # opening it would block: it must not be opened
    (tmp_path / "a.ply").symlink_to(tmp_path / "b.ply")
    (tmp_path / "b.ply").symlink_to(tmp_path / "a.ply")
    (tmp_path / "dangling.ply").symlink_to(tmp_path / "nowhere.ply")
    for name, message in (
        ("dir.ply", "a directory, not a mesh file"),
        ("pipe.ply", "a FIFO, not a mesh file"),
        ("a.ply", "Too many levels of symbolic links"),
        ("dangling.ply", "a broken symbolic link"),
        ("missing.ply", "no such file"),
    ):
        with pytest.raises(MeshError, match=message):
            load_mesh(tmp_path / name)


@pytest.mark.parametrize("scale", [1e154, 1e-90, 1e-3, 1e6])
def test_validation_is_scale_free(scale):
    import warnings

    from conftest import icosphere

    from sgi.codec.mesh import CENTER_SHIFT, analyze, mesh_from_arrays

    V, F = icosphere(2)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no overflow or underflow warnings either
        report = analyze(V * scale, F)
        assert report.ok, report.problems  # it was 161 duplicates at 1e154, 320 degenerate at 1e-90
        assert report.duplicate_vertices == 0 and report.degenerate_faces == 0
        mesh = mesh_from_arrays(V * scale, F)
    # The centre and scale are rounded to float32 where that moves the box by at
    # most CENTER_SHIFT of its size (632e661), so the unit vertices agree to that.
    np.testing.assert_allclose(
        mesh.unit_vertices, mesh_from_arrays(V, F).unit_vertices, rtol=0, atol=2 * CENTER_SHIFT
    )


def test_an_unused_vertex_is_refused_in_obj_as_in_ply_and_repair_removes_it(tmp_path):
    import trimesh
    from conftest import icosphere

    from sgi.codec.mesh import load_mesh
    from sgi.errors import MeshError

    V, F = icosphere(1)
    extra = np.vstack([V, [[3.0, 3.0, 3.0]]])  # vertex n is used by no face
    trimesh.Trimesh(extra, F, process=False).export(tmp_path / "m.ply")
    lines = [f"v {x} {y} {z}" for x, y, z in extra] + [
        f"f {a + 1} {b + 1} {c + 1}" for a, b, c in F
    ]
    (tmp_path / "m.obj").write_text("\n".join(lines) + "\n")
    for name in ("m.ply", "m.obj"):
        with pytest.raises(MeshError, match="mesh has 1 vertices used by no face"):
            load_mesh(tmp_path / name)
        repaired = load_mesh(tmp_path / name, repair_mesh=True)
        assert repaired.n_vertices == len(V)
        assert "removed 1 vertices used by no face" in repaired.repairs
        np.testing.assert_allclose(repaired.vertices, V, atol=1e-6)


def test_a_missing_module_of_trimesh_is_named(tmp_path, monkeypatch):
    import trimesh

    from sgi.codec.mesh import load_mesh
    from sgi.errors import MeshError

    (tmp_path / "m.ply").write_bytes(b"ply\n")

    def missing(*args, **kwargs):
        raise ModuleNotFoundError("No module named 'charset_normalizer'", name="charset_normalizer")

    monkeypatch.setattr(trimesh, "load", missing)
    with pytest.raises(MeshError, match="trimesh needs the Python module 'charset_normalizer'"):
        load_mesh(tmp_path / "m.ply")
