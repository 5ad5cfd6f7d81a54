"""Conformal parameterization: cuts, Ricci flow, layout, the annulus, quality (issue 3)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from conftest import icosphere

from sgi.codec.mesh import analyze
from sgi.codec.param import (
    IntrinsicTriangulation,
    canonical_annulus,
    cut_disks,
    cut_ends,
    quality,
    quasi_conformal_ratios,
    ricci_flow,
    signed_areas_2d,
    triangle_angles,
)
from sgi.codec.param import parameterize as _parameterize
from sgi.errors import ParameterizationError


def parameterize(vertices, faces, **options):
    """The paper's conformal map (section 3.2), which this module tests; the
    stretch-minimizing map built on it is tested in test_stretch.py."""
    options.setdefault("axis", "pca")
    return _parameterize(vertices, faces, map="conformal", **options)


# --------------------------------------------------------------------------- #
# Pieces


def test_triangle_angles_are_accurate_for_slivers():
    # A 1-degree sliver and a 178-degree cap, from their edge lengths (the
    # cap's small angles are ill-conditioned in its lengths: ~1e-12 at best).
    for angles in ([1.0, 89.5, 89.5], [178.0, 1.0, 1.0], [60.0, 60.0, 60.0]):
        a = np.radians(angles)
        lengths = np.sin(a)[None, :]  # law of sines, circumradius 1/2
        got, valid = triangle_angles(lengths)
        assert valid.all()
        np.testing.assert_allclose(got[0], a, rtol=0, atol=1e-11)


def test_triangle_angles_extend_degenerate_triangles():
    got, valid = triangle_angles(np.array([[3.0, 1.0, 1.0]]))
    assert not valid[0]
    np.testing.assert_allclose(got[0], [np.pi, 0, 0])


def test_quasi_conformal_ratio_of_similarity_and_stretch():
    V = np.array([[0.0, 0, 0], [1, 0, 0], [0.3, 0.8, 0]])
    F = np.array([[0, 1, 2]])
    rot = np.exp(0.7j) * 2.5
    z = (V[:, 0] + 1j * V[:, 1]) * rot
    sim = np.stack([z.real, z.imag], -1)[F]
    np.testing.assert_allclose(quasi_conformal_ratios(V, F, sim), [1.0], rtol=1e-12)
    stretch = (V[:, :2] * [3.0, 1.0])[F]
    np.testing.assert_allclose(quasi_conformal_ratios(V, F, stretch), [3.0], rtol=1e-12)
    mirrored = (V[:, :2] * [-1.0, 1.0])[F]
    assert np.isinf(quasi_conformal_ratios(V, F, mirrored)[0])
    assert signed_areas_2d(mirrored)[0] < 0


def test_canonical_annulus_radii():
    uv = np.array([[0.25, 0.0], [0.5, 1.0]])
    z = canonical_annulus(uv, modulus=0.4)
    np.testing.assert_allclose(np.abs(z), [np.exp(-2 * np.pi * 0.4), 1.0])
    np.testing.assert_allclose(np.angle(z), [np.pi / 2, np.pi])


def test_cut_ends_follow_the_axis():
    V, _ = icosphere(2)
    V = V * [1.0, 3.0, 1.0]  # long in y
    a, b = cut_ends(V, "pca")
    assert V[a, 1] == V[:, 1].min() and V[b, 1] == V[:, 1].max()
    a, b = cut_ends(V, "x")
    assert V[a, 0] == V[:, 0].min() and V[b, 0] == V[:, 0].max()
    with pytest.raises(ParameterizationError):
        cut_ends(V, "w")


def test_cut_makes_a_cylinder_and_keeps_every_vertex():
    V, F = icosphere(3)
    cut = cut_disks(V, F, cut_area=0.02)
    assert len(np.intersect1d(cut.kept, cut.removed)) == 0
    np.testing.assert_array_equal(np.union1d(cut.kept, cut.removed), np.arange(len(V)))
    report = analyze(V[cut.kept], cut.faces)
    assert report.boundary_loops == 2 and report.euler_characteristic == 0
    assert all(0.015 < a < 0.04 for a in cut.removed_area)
    # The smallest cut still removes the one-ring of each end.
    small = cut_disks(V, F, cut_area=0.0)
    assert len(small.removed) == 2


@pytest.mark.parametrize("cut_area", [0.0, 0.01, 0.05])
def test_cut_leaves_no_chords(load_shared, cut_area):
    # No edge of the cylinder joins two cut vertices unless it is a cut edge:
    # in the flat cylinder such a chord would lie along the cut and flip its faces.
    from sgi.codec.param import edge_table

    mesh = load_shared("armadillo")
    cut = cut_disks(mesh.unit_vertices, mesh.faces, cut_area=cut_area)
    edges, face_edges = edge_table(cut.faces)
    count = np.bincount(face_edges.ravel(), minlength=len(edges))
    on_cut = np.zeros(len(cut.kept), bool)
    on_cut[np.concatenate(cut.loops)] = True
    chords = (count == 2) & on_cut[edges[:, 0]] & on_cut[edges[:, 1]]
    assert not chords.any()


def test_cut_rejects_bad_ends():
    V, F = icosphere(2)
    with pytest.raises(ParameterizationError, match="different vertex"):
        cut_disks(V, F, ends=(3, 3))
    with pytest.raises(ParameterizationError, match="different vertex"):
        cut_disks(V, F, ends=(0, len(V)))
    neighbour = int(F[np.any(F == 0, axis=1)][0][1] if F[0][0] == 0 else F[0][0])
    with pytest.raises(ParameterizationError, match="touch"):
        cut_disks(V, F, ends=(0, neighbour))


def test_ptolemy_flip_of_a_cyclic_quad_gives_the_euclidean_diagonal():
    t = np.array([0.0, 1.3, 2.9, 4.4])
    P = np.stack([np.cos(t), np.sin(t), 0 * t], -1)
    F = np.array([[0, 1, 2], [0, 2, 3]])
    tri = IntrinsicTriangulation(F, vertices=P)
    # Scaling up vertices 0 and 2 makes the diagonal (0, 2) non-Delaunay.
    u = np.array([0.6, 0.0, 0.6, 0.0])
    assert tri.make_delaunay(u) == 1
    new = np.flatnonzero((tri.edge_ends == [1, 3]).all(axis=1))
    assert len(new) == 1
    # Ptolemy's theorem: on a cyclic quad the flipped length is Euclidean.
    assert np.exp(tri.log_lengths[new[0]]) == pytest.approx(np.linalg.norm(P[1] - P[3]), 1e-12)
    angles, valid = triangle_angles(tri.scaled_lengths(u)[tri.face_edges])
    assert valid.all()
    assert tri.make_delaunay(u) == 0


def test_ricci_flow_reaches_the_flat_cylinder():
    V, F = icosphere(3)
    cut = cut_disks(V, F, cut_area=0.01)
    tri = IntrinsicTriangulation(cut.faces, vertices=V[cut.kept])
    target = np.full(len(cut.kept), 2 * np.pi)
    target[np.concatenate(cut.loops)] = np.pi
    flow = ricci_flow(tri, target)
    assert flow.converged and flow.curvature_error <= 1e-8
    assert flow.history[0] > 1e-2
    # Newton converges quadratically at the end: the last error is far below
    # the square-root of the previous one.
    assert flow.history[-1] < 10 * flow.history[-2] ** 1.5
    angles, valid = triangle_angles(flow.edge_lengths[tri.face_edges])
    assert valid.all()


# --------------------------------------------------------------------------- #
# The whole map


def _check_parameterization(V, F, param):
    q = quality(param, V)
    assert q["flipped_triangles"] == 0
    assert param.flow.curvature_error <= 1e-8
    assert param.boundary_straightness < 1e-6
    uv = param.vertex_uv
    assert (uv[:, 0] >= 0).all() and (uv[:, 0] < 1).all()
    assert (uv[:, 1] >= 0).all() and (uv[:, 1] <= 1).all()
    # The faces tile the rectangle: their areas add up to one period x height.
    area = signed_areas_2d(param.face_uv).sum()
    assert area == pytest.approx(1.0, rel=1e-6)
    assert q["quasi_conformal"]["mean"] < 1.2
    return q


def test_sphere_maps_conformally_with_the_mercator_modulus():
    V, F = icosphere(4)
    # A sphere has no principal axis (equal moments): PCA picks its ends by rounding, and
    # with trimesh 5's icosphere it lands on two of the icosahedron's degree-5 vertices,
    # whose jagged cut loops put the modulus 2.3 % off (0.2 % along x or z).  Cut along z.
    param = parameterize(V, F, axis="z")
    q = _check_parameterization(V, F, param)
    assert q["quasi_conformal"]["mean"] <= 1.05
    # Mercator: a sphere without polar caps of angular radius a is a cylinder
    # of height 2 log tan(pi/4 + (pi/2 - a)/2) and period 2 pi.
    expected = 0.0
    for k in range(2):
        pole = V[param.cut.ends[k]]
        loop = V[param.cut.kept[param.cut.loops[k]]]
        a = np.arccos(np.clip(loop @ pole, -1, 1)).mean()
        expected += np.log(np.tan(np.pi / 4 + (np.pi / 2 - a) / 2))
    assert param.modulus == pytest.approx(expected / (2 * np.pi), rel=0.02)


@pytest.mark.parametrize(
    "name", ["spot", "armadillo", pytest.param("nefertiti", marks=pytest.mark.slow)]
)
def test_shared_meshes_converge_without_flips(load_shared, name):
    mesh = load_shared(name)
    V = mesh.unit_vertices
    param = parameterize(V, mesh.faces)
    q = _check_parameterization(V, mesh.faces, param)
    assert q["newton_iterations"] <= 15
    assert q["area_log_ratio"]["p5"] < q["area_log_ratio"]["p95"]


def test_cut_vertices_override_and_reproducibility(load_shared):
    mesh = load_shared("spot")
    V = mesh.unit_vertices
    a = parameterize(V, mesh.faces)
    b = parameterize(V, mesh.faces)
    assert a.cut.ends == b.cut.ends
    np.testing.assert_array_equal(a.vertex_uv, b.vertex_uv)
    c = parameterize(V, mesh.faces, ends=(10, 2000))
    assert c.cut.ends == (10, 2000)
    assert quality(c, V)["flipped_triangles"] == 0


def test_larger_cut_spends_fewer_pixels_near_the_cuts(load_shared):
    # The Mercator effect: a smaller cut leaves more of the rectangle to the
    # cut ends, so the 5th percentile of the area ratio drops.
    mesh = load_shared("spot")
    V = mesh.unit_vertices
    small = quality(parameterize(V, mesh.faces, cut_area=0.001), V)
    large = quality(parameterize(V, mesh.faces, cut_area=0.02), V)
    assert small["area_log_ratio"]["p5"] < large["area_log_ratio"]["p5"]
    assert small["modulus"] > large["modulus"]


# --------------------------------------------------------------------------- #
# Command line


def _sgi(*args):
    return subprocess.run(
        [sys.executable, "-m", "sgi.tools.cli", *args], capture_output=True, text=True
    )


def test_sgi_param_json_and_figures(tmp_path):
    out = tmp_path / "figs"
    r = _sgi("param", "--json", "--out", str(out), "--width", "128")
    assert r.returncode == 0, r.stderr
    result = json.loads(r.stdout)
    assert result["flipped_triangles"] == 0
    assert result["curvature_error"] <= 1e-8
    for key in ("quasi_conformal", "area_log_ratio", "newton_iterations", "seconds", "modulus"):
        assert key in result
    from PIL import Image

    rect = Image.open(out / "rectangle.png")
    assert rect.size == (128, round(128 * result["modulus"]))
    render = np.asarray(Image.open(out / "checkerboard.png"))
    assert render.shape == (128, 128, 3) and render.std() > 10


def test_sgi_param_bad_input_exits_2_without_output(tmp_path):
    out = tmp_path / "never"
    open_mesh = tmp_path / "open.obj"
    open_mesh.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    for args in (
        ("param", str(tmp_path / "missing.ply"), "--out", str(out)),
        ("param", str(open_mesh), "--out", str(out)),
        ("param", "--cut-vertices", "5", "5", "--out", str(out)),
        ("param", "--cut-area", "0.5", "--out", str(out)),
    ):
        r = _sgi(*args)
        assert r.returncode == 2, (args, r.stderr)
        assert r.stderr.count("\n") == 1 or "error:" in r.stderr.splitlines()[-1]
        assert not out.exists()


def _assert_consistent(tri: IntrinsicTriangulation, u: np.ndarray) -> None:
    """Faces, edges and edge-faces agree, and every interior edge is Delaunay."""
    F, fe, ef, ends = tri.faces, tri.face_edges, tri.edge_faces, tri.edge_ends
    for i in range(3):
        a, b = F[:, (i + 1) % 3], F[:, (i + 2) % 3]
        np.testing.assert_array_equal(np.minimum(a, b), ends[fe[:, i], 0])
        np.testing.assert_array_equal(np.maximum(a, b), ends[fe[:, i], 1])
    for side in range(2):
        has = ef[:, side] >= 0
        owners = fe[ef[has, side]]
        assert (owners == np.flatnonzero(has)[:, None]).any(axis=1).all()
    assert (ef[:, 0] != ef[:, 1]).all()
    interior = np.flatnonzero(ef[:, 1] >= 0)
    margin = tri._delaunay_margin(interior, tri.scaled_lengths(u))
    assert (margin >= -1e-9).sum() >= len(interior) - tri.blocked


@pytest.mark.parametrize("axis", ["pca", "geodesic"])
def test_intrinsic_triangulation_stays_consistent_through_the_flow(load_shared, axis):
    mesh = load_shared("spot")
    V = mesh.unit_vertices
    cut = cut_disks(V, mesh.faces, axis=axis)
    tri = IntrinsicTriangulation(cut.faces, vertices=V[cut.kept])
    target = np.full(len(cut.kept), 2 * np.pi)
    target[np.concatenate(cut.loops)] = np.pi
    flow = ricci_flow(tri, target)
    assert flow.converged and tri.flips > 0
    _assert_consistent(tri, flow.u)
    param = parameterize(V, mesh.faces, axis=axis)
    assert quality(param, V)["flipped_triangles"] == 0
