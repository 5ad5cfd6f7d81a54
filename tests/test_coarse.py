"""Large meshes mapped on a decimated copy (issue 17): the copy, projection, carry and folds."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from sgi.codec.geometry_image import geometry_image
from sgi.codec.metrics import compare
from sgi.codec.param import cut_disks, edge_table, parameterize, signed_areas_2d
from sgi.codec.param import rectangle as rectangle_module
from sgi.codec.param.coarse import (
    _closest_on_triangles,
    carry_uv,
    closest_points,
    folded_faces,
    repair_folds,
)
from sgi.codec.param.cut import boundary_loops
from sgi.codec.param.decimate import MIN_QUALITY, decimate_cylinder, face_quality
from sgi.codec.param.rectangle import unwrap_faces


def _euler(faces):
    edges, _ = edge_table(faces)
    return len(np.unique(faces)) - len(edges) + len(faces)


def test_decimated_cylinder_keeps_topology_boundary_orientation_and_shape(load_shared):
    mesh = load_shared("nefertiti")
    cut = cut_disks(mesh.unit_vertices, mesh.faces, None, 0.0005, "pca")
    V, F = mesh.unit_vertices[cut.kept], cut.faces
    kept, coarse = decimate_cylinder(V, F, 6000)
    assert 6000 <= len(kept) < 6100
    # The same Euler characteristic (a cylinder), every edge in at most two faces.
    assert _euler(coarse) == _euler(F) == 0
    edges, face_edges = edge_table(coarse)
    assert np.bincount(face_edges.ravel()).max() == 2
    # Oriented as the input: every directed edge once.
    directed = coarse[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    assert len(np.unique(directed, axis=0)) == len(directed)
    # The boundary loops are the input's, vertex for vertex and in order.
    loops = boundary_loops(coarse)
    assert sorted(len(loop) for loop in loops) == sorted(len(loop) for loop in cut.loops)
    for loop in cut.loops:
        mapped = np.searchsorted(kept, loop)
        assert np.array_equal(kept[mapped], loop)
        match = [c for c in loops if len(c) == len(loop) and set(c) == set(mapped)]
        assert len(match) == 1
        start = int(np.flatnonzero(match[0] == mapped[0])[0])
        assert np.array_equal(np.roll(match[0], -start), mapped)
    # Every face the collapses made is at least MIN_QUALITY; no face points away.
    q = face_quality(V[kept][coarse])
    assert q.min() >= min(MIN_QUALITY, face_quality(V[F]).min())
    # Half-edge collapses keep input vertices: the copy interpolates the surface.
    assert np.all(np.diff(kept) > 0) and kept[-1] < len(V)


def test_closest_point_on_a_triangle_inside_on_an_edge_and_at_a_corner():
    tri = np.array([[[0.0, 0, 0], [1, 0, 0], [0, 1, 0]]])
    cases = [
        ([0.25, 0.25, 0.7], [0.5, 0.25, 0.25], 0.49),  # above the inside
        ([0.5, -0.5, 0.0], [0.5, 0.5, 0.0], 0.25),  # beside edge 0-1
        ([-1.0, -1.0, 1.0], [1.0, 0.0, 0.0], 3.0),  # beyond corner 0
        ([1.0, 1.0, 0.0], [0.0, 0.5, 0.5], 0.5),  # beyond the hypotenuse
    ]
    for point, bary, d2 in cases:
        b, dist2 = _closest_on_triangles(np.array([point]), tri)
        assert np.allclose(b[0], bary) and dist2[0] == pytest.approx(d2)


def test_closest_points_on_a_sphere_lie_on_their_face():
    sphere = trimesh.creation.icosphere(subdivisions=3)
    V, F = np.asarray(sphere.vertices), np.asarray(sphere.faces, np.int64)
    rng = np.random.default_rng(0)
    p = rng.normal(size=(300, 3))
    p *= (1.0 + 0.01 * rng.random((300, 1))) / np.linalg.norm(p, axis=1, keepdims=True)
    face, bary, dist = closest_points(p, V, F)
    # Against the exhaustive search over every face.
    _, d2 = _closest_on_triangles(
        np.repeat(p[:, None], len(F), axis=1), np.broadcast_to(V[F], (len(p), len(F), 3, 3))
    )
    assert np.allclose(dist, np.sqrt(d2.min(axis=1)), atol=1e-12)
    assert np.all(bary >= -1e-12) and np.allclose(bary.sum(1), 1.0)
    on_face = np.einsum("pc,pck->pk", bary, V[F[face]])
    assert np.allclose(np.linalg.norm(on_face - p, axis=1), dist)


def test_carried_map_is_exact_where_the_fine_vertices_lie_on_coarse_faces(load_shared):
    # Spot's cylinder subdivided once: every new vertex is an edge midpoint, on
    # a coarse face, so it must carry to the midpoint of its edge in the map.
    mesh = load_shared("spot")
    param = parameterize(mesh.unit_vertices, mesh.faces)
    Vc = mesh.unit_vertices[param.cut.kept]
    Vf, Ff = trimesh.remesh.subdivide(Vc, param.cut.faces)
    n = len(Vc)
    uv = carry_uv(np.asarray(Vf), np.arange(n), param.cut.faces, param.face_uv)
    du = (uv[:n, 0] - param.vertex_uv[:, 0] + 0.5) % 1.0 - 0.5  # a corner may sit a period away
    assert np.abs(du).max() < 1e-12 and np.array_equal(uv[:n, 1], param.vertex_uv[:, 1])
    edges, _ = edge_table(param.cut.faces)
    # trimesh numbers the midpoints after the old vertices, one per unique edge.
    mid = np.asarray(Vf)[n:]
    ends = 0.5 * (Vc[edges[:, 0]] + Vc[edges[:, 1]])
    order = np.lexsort(ends.T)
    order_mid = np.lexsort(mid.T)
    assert np.allclose(ends[order], mid[order_mid])
    a, b = param.vertex_uv[edges[order, 0]], param.vertex_uv[edges[order, 1]]
    b = b.copy()
    b[:, 0] -= np.round(b[:, 0] - a[:, 0])  # the seam
    expected = 0.5 * (a + b)
    expected[:, 0] %= 1.0
    got = uv[n:][order_mid]
    du = (got[:, 0] - expected[:, 0] + 0.5) % 1.0 - 0.5
    assert np.abs(du).max() < 1e-12 and np.abs(got[:, 1] - expected[:, 1]).max() < 1e-12
    assert not folded_faces(unwrap_faces(uv, np.asarray(Ff, np.int64))).any()


def test_a_fold_is_repaired_locally_and_the_rest_is_left_as_it_was(load_shared):
    mesh = load_shared("spot")
    param = parameterize(mesh.unit_vertices, mesh.faces, map="stretch")
    V, F = mesh.unit_vertices[param.cut.kept], param.cut.faces
    uv = param.vertex_uv.copy()
    # Push one interior vertex far across its neighbours: its star folds.
    boundary = np.zeros(len(V), bool)
    boundary[np.concatenate(param.cut.loops)] = True
    i = int(np.flatnonzero(~boundary & (np.abs(uv[:, 1] - 0.5) < 0.1))[0])
    neighbours = np.unique(F[(F == i).any(axis=1)])
    reach = np.abs(uv[neighbours] - uv[i]).max()
    uv[i, 1] += 3 * reach
    assert folded_faces(unwrap_faces(uv, F)).any()
    fixed, moved = repair_folds(V, F, param.cut.loops, uv, unwrap_faces(uv, F))
    assert 0 < moved < 0.1 * len(V)
    corners = unwrap_faces(fixed, F)
    assert not folded_faces(corners).any() and np.all(signed_areas_2d(corners) > 0)
    far = np.linalg.norm(V - V[i], axis=1) > 0.3
    assert np.array_equal(fixed[far], param.vertex_uv[far])


@pytest.mark.slow
def test_the_coarse_map_of_nefertiti_is_within_ten_percent_of_the_full_one(
    load_shared, monkeypatch
):
    # nefertiti-35k mapped on a copy of a quarter of its vertices: no flipped
    # face and a lossless GI-512 d_r within 10 % of the full map's (measured
    # 1.78e-4 full, 1.91e-4 at 9,000).
    mesh = load_shared("nefertiti")
    V, F = mesh.unit_vertices, mesh.faces
    full = parameterize(V, F, coarse_vertices=None)
    monkeypatch.setattr(rectangle_module, "COARSE_ABOVE_VERTICES", 0)
    coarse = parameterize(V, F, coarse_vertices=9000)
    assert full.coarse_vertices == 0 and 9000 <= coarse.coarse_vertices < 9100
    assert np.array_equal(coarse.cut.kept, full.cut.kept)
    assert np.all(signed_areas_2d(coarse.face_uv) > 0)
    d_full = compare(V, geometry_image(full, V, 512, 512).reconstruction, F)["d_r"]
    d_coarse = compare(V, geometry_image(coarse, V, 512, 512).reconstruction, F)["d_r"]
    assert d_full < d_coarse < 1.1 * d_full
