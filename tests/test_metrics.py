"""Error measures checked against analytic truth: the d_H forms (issue 13) and the
connectivity-free surface distances (issue 4)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from sgi.codec.metrics import (
    DH_FORMS,
    closest_points_on_triangles,
    corresponding_normal_rms,
    laplacian_coordinates,
    mean_curvature_error,
    nearest_faces,
    normal_db,
    point_surface_distances,
    rms_error,
    sample_surface,
    surface_distance,
)
from tests.conftest import icosphere


def _cube(half: float) -> tuple[np.ndarray, np.ndarray]:
    box = trimesh.creation.box(extents=[2 * half] * 3)
    return np.asarray(box.vertices, float), np.asarray(box.faces, np.int64)


def _brute_force(points, V, F):
    """Distance to every triangle, the least of them: (k,)."""
    tri = V[F]
    best = np.full(len(points), np.inf)
    for t in tri:
        q = closest_points_on_triangles(points, *(np.broadcast_to(c, points.shape) for c in t))
        best = np.minimum(best, np.linalg.norm(q - points, axis=1))
    return best


def test_closest_point_on_triangle_is_in_it_and_nearest_of_a_fine_grid():
    rng = np.random.default_rng(7)
    a, b, c = rng.normal(size=(3, 400, 3))
    p = rng.normal(size=(400, 3)) * 2.0
    q = closest_points_on_triangles(p, a, b, c)
    # q lies in the triangle: barycentric coordinates >= 0 that rebuild it.
    for i in range(0, 400, 37):
        M = np.stack([b[i] - a[i], c[i] - a[i]], axis=1)
        (s, t), *_ = np.linalg.lstsq(M, q[i] - a[i], rcond=None)
        assert s >= -1e-9 and t >= -1e-9 and s + t <= 1 + 1e-9
        assert np.allclose(a[i] + M @ [s, t], q[i], atol=1e-9)
    # and no point of a fine barycentric grid is nearer (up to the grid's spacing).
    n = 60
    s, t = np.meshgrid(np.linspace(0, 1, n + 1), np.linspace(0, 1, n + 1))
    keep = s + t <= 1
    s, t = s[keep], t[keep]
    for i in range(0, 400, 23):
        grid = a[i] + s[:, None] * (b[i] - a[i]) + t[:, None] * (c[i] - a[i])
        grid_best = np.min(np.linalg.norm(grid - p[i], axis=1))
        exact = np.linalg.norm(q[i] - p[i])
        spacing = max(np.linalg.norm(b[i] - a[i]), np.linalg.norm(c[i] - a[i])) / n
        assert exact <= grid_best + 1e-12
        assert grid_best <= exact + spacing


def test_degenerate_triangle_falls_to_its_edges():
    a = np.array([[0.0, 0, 0]])
    b = np.array([[1.0, 0, 0]])
    c = np.array([[2.0, 0, 0]])  # all on a line
    q = closest_points_on_triangles(np.array([[1.5, 1.0, 0]]), a, b, c)
    assert np.allclose(q, [[1.5, 0, 0]])
    # Two equal corners (Draco's quantization makes these): the segment a-c.
    p = np.array([[0.5, 0.2, 0.0], [0.1, 0.1, 3.0]])
    a2 = np.array([[0.0, 0, 0]] * 2)
    c2 = np.array([[1.0, 1.0, 0]] * 2)
    q = closest_points_on_triangles(p, a2, a2.copy(), c2)
    assert np.allclose(q, [[0.35, 0.35, 0], [0.1, 0.1, 0]])


def test_distances_match_brute_force_on_mixed_triangle_sizes():
    # A fine sphere with a few huge triangles added: the radius groups must
    # still find every point's nearest triangle.
    V, F = icosphere(3)
    extra_v = np.array([[3.0, 0, 0], [0, 3.0, 0], [0, 0, 3.0], [-3.0, -3.0, 0]])
    V = np.concatenate([V, extra_v])
    n = len(V) - 4
    F = np.concatenate([F, [[n, n + 1, n + 2], [n + 3, n, n + 2]]])
    rng = np.random.default_rng(3)
    points = rng.normal(size=(300, 3)) * 1.5
    assert np.allclose(point_surface_distances(points, V, F), _brute_force(points, V, F))
    # and the face it names is one at that distance.
    d, face = nearest_faces(points, V, F)
    t = V[F[face]]
    q = closest_points_on_triangles(points, t[:, 0], t[:, 1], t[:, 2])
    assert np.allclose(np.linalg.norm(q - points, axis=1), d, rtol=0, atol=1e-12)


def test_concentric_cubes_have_the_analytic_distances():
    # Inside the outer cube (half side b) the distance to its surface is
    # b - max|p_i|, so every point of the inner cube (half side a) is exactly
    # b - a away.  From the outer face z = b: d^2 = (b-a)^2 + (|x|-a)_+^2 +
    # (|y|-a)_+^2, whose mean over the face is (b-a)^2 + 2 (b-a)^3 / (3 b);
    # the largest is at the corners, sqrt(3) (b - a).
    a, b = 0.5, 0.6
    d = b - a
    result = surface_distance(*_cube(a), *_cube(b), np.random.default_rng(11), samples=20000)
    assert result["rms_ab"] == pytest.approx(d, rel=1e-12)
    assert result["max_ab"] == pytest.approx(d, rel=1e-12)
    rms_ba = np.sqrt(d**2 + 2 * d**3 / (3 * b))
    assert result["rms_ba"] == pytest.approx(rms_ba, rel=2e-3)
    assert result["p2s_rms"] == pytest.approx(np.sqrt((d**2 + rms_ba**2) / 2), rel=2e-3)
    assert 0.97 * np.sqrt(3) * d <= result["hausdorff"] <= np.sqrt(3) * d + 1e-12


def test_concentric_spheres_are_their_radius_difference_apart():
    # The outer mesh is the inner one scaled by s about the centre, so a point
    # on a facet at plane distance h from the centre is (s - 1) h from the
    # scaled facet; h is within the icosphere's faceting of 1.
    V, F = icosphere(4)
    s = 1.05
    tri = V[F]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    h = np.abs(np.einsum("ij,ij->i", normals, tri[:, 0]))
    result = surface_distance(V, F, s * V, F, np.random.default_rng(5), samples=5000)
    assert (s - 1) * h.min() - 1e-12 <= result["max_ab"] <= (s - 1) + 1e-12
    assert result["rms_ab"] == pytest.approx(0.05, rel=5e-3)
    assert result["p2s_rms"] == pytest.approx(0.05, rel=5e-3)


def test_a_mesh_against_itself_is_zero_and_draws_are_seeded(load_shared):
    mesh = load_shared("spot")
    V, F = mesh.unit_vertices, mesh.faces
    result = surface_distance(V, F, V, F, np.random.default_rng(0), samples=4000)
    assert result["p2s_rms"] < 1e-15 and result["hausdorff"] < 1e-15
    moved = V + np.array([0.0, 0.0, 1e-3])
    one = surface_distance(V, F, moved, F, np.random.default_rng(1), samples=3000)
    two = surface_distance(V, F, moved, F, np.random.default_rng(1), samples=3000)
    assert one == two
    # A rigid shift by t moves no point farther than t from the other surface.
    assert 0 < one["p2s_rms"] <= 1e-3 and one["hausdorff"] <= 1e-3 + 1e-15


def test_samples_are_uniform_by_area():
    V = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [2, 0, 0], [5, 0, 0], [5, 3, 0]])
    F = np.array([[0, 1, 2], [3, 4, 5]])  # disjoint, areas 1/2 and 9/2
    pts = sample_surface(V, F, 40000, np.random.default_rng(2))
    assert np.all(pts[:, 2] == 0)
    in_first = pts[:, 0] < 1.5
    assert np.all(pts[in_first].sum(axis=1) <= 1 + 1e-12)  # x + y <= 1: inside it
    assert np.mean(in_first) == pytest.approx(0.1, abs=0.006)  # 3 sigma = 0.0045
    assert np.allclose(pts[in_first].mean(axis=0), [1 / 3, 1 / 3, 0], atol=0.01)
    assert np.allclose(pts[~in_first].mean(axis=0), [4, 1, 0], atol=0.02)
    with pytest.raises(ValueError):
        sample_surface(V, np.array([[0, 1, 1]]), 10, np.random.default_rng(0))


# --------------------------------------------------------------------------- #
# d_H in its three forms


def _radial_and_tangential(L: np.ndarray, V: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    unit = V / np.linalg.norm(V, axis=1, keepdims=True)
    radial = np.einsum("ij,ij->i", L, unit)
    return radial, np.linalg.norm(L - radial[:, None] * unit, axis=1)


def test_pointwise_form_is_2_over_r_on_a_sphere():
    # Delta v -> 2 H n = (2 / r) n outward; the barycentric mass leaves the
    # icosahedron's twelve valence-5 vertices about 15 % off, the rest within 2 %.
    V, F = icosphere(4)
    for r in (1.0, 0.25):
        radial, tangential = _radial_and_tangential(laplacian_coordinates(r * V, F, "pointwise"), V)
        assert np.median(radial) == pytest.approx(2 / r, rel=0.02)
        assert np.all((radial > 0.99 * 2 / r) & (radial < 1.16 * 2 / r))
        assert np.max(tangential) < 0.01 * 2 / r


def test_integrated_form_adds_up_to_the_total_mean_curvature_of_a_sphere():
    # sum_i (K v)_i . n_i -> integral of 2 H over the sphere = 8 pi r, and each
    # vertex carries A_i (2 / r) with A_i ~ 1 / n: four times smaller per level.
    V, F = icosphere(4)
    r = 0.3
    radial, tangential = _radial_and_tangential(laplacian_coordinates(r * V, F, "integrated"), V)
    assert radial.sum() == pytest.approx(8 * np.pi * r, rel=2e-3)
    assert np.max(tangential) < 0.01 * np.max(radial)
    V3, F3 = icosphere(3)
    coarse, _ = _radial_and_tangential(laplacian_coordinates(r * V3, F3, "integrated"), V3)
    assert np.median(coarse) / np.median(radial) == pytest.approx(4.0, rel=0.02)


def test_uniform_form_on_the_icosahedron_is_exact():
    # Every vertex's five neighbours sit at angle acos(1/sqrt 5) from it, so
    # their mean is (r / sqrt 5) n and delta = r (1 - 1/sqrt 5) n exactly.
    ico = trimesh.creation.icosahedron()
    V, F = np.asarray(ico.vertices, float), np.asarray(ico.faces, np.int64)
    r = 2.5
    L = laplacian_coordinates(r * V, F, "uniform")
    unit = V / np.linalg.norm(V, axis=1, keepdims=True)
    assert np.allclose(L, r * (1 - 1 / np.sqrt(5)) * unit, rtol=0, atol=1e-12)


def test_each_form_scales_with_the_mesh_as_its_units_say():
    V, F = icosphere(2)
    rng = np.random.default_rng(4)
    W = V + 0.01 * rng.normal(size=V.shape)
    s = 3.0
    power = {"integrated": 1, "pointwise": -1, "uniform": 1}
    for form in DH_FORMS:
        assert np.allclose(
            laplacian_coordinates(s * V, F, form),
            s ** power[form] * laplacian_coordinates(V, F, form),
            rtol=1e-12,
            atol=1e-12,
        )
        d = mean_curvature_error(V, W, F, form)
        assert d > 0 and mean_curvature_error(V, V, F, form) == 0
        assert mean_curvature_error(s * V, s * W, F, form) == pytest.approx(
            s ** power[form] * d, rel=1e-12
        )
    with pytest.raises(ValueError, match="d_H form"):
        laplacian_coordinates(V, F, "voronoi")


def test_a_plane_has_no_mean_curvature():
    # A jittered planar grid: the cotangent forms reproduce linear functions,
    # so every interior vertex's vector is 0 whatever the triangles; the
    # uniform one is 0 only on the regular grid and stays in the plane.
    n = 9
    x, y = np.meshgrid(np.arange(n, dtype=float), np.arange(n, dtype=float))
    V = np.stack([x.ravel(), y.ravel(), np.zeros(n * n)], axis=1)
    quads = np.array(
        [[i * n + j, i * n + j + 1, (i + 1) * n + j] for i in range(n - 1) for j in range(n - 1)]
    )
    quads2 = np.array(
        [
            [i * n + j + 1, (i + 1) * n + j + 1, (i + 1) * n + j]
            for i in range(n - 1)
            for j in range(n - 1)
        ]
    )
    F = np.concatenate([quads, quads2])
    interior = ((x > 0) & (x < n - 1) & (y > 0) & (y < n - 1)).ravel()
    assert np.allclose(laplacian_coordinates(V, F, "uniform")[interior], 0, atol=1e-12)
    jitter = V.copy()
    jitter[interior, :2] += np.random.default_rng(8).uniform(-0.2, 0.2, (interior.sum(), 2))
    for form in DH_FORMS:
        L = laplacian_coordinates(jitter, F, form)
        assert np.allclose(L[:, 2], 0, atol=1e-12)
        if form != "uniform":
            assert np.allclose(L[interior], 0, atol=1e-12)
    assert np.max(np.abs(laplacian_coordinates(jitter, F, "uniform")[interior])) > 0.01


# --------------------------------------------------------------------------- #
# Normal-angle error


def test_two_squares_at_an_angle_differ_by_that_angle_everywhere():
    # Every point of one square is nearest to the other square's plane (the
    # tilt is about their shared x axis and small), whose normal is the tilt away.
    V = np.array([[0.0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]])
    F = np.array([[0, 1, 2], [0, 2, 3]])
    theta = 0.1
    tilt = np.array(
        [[1, 0, 0], [0, np.cos(theta), -np.sin(theta)], [0, np.sin(theta), np.cos(theta)]]
    )
    result = surface_distance(V, F, V @ tilt.T, F, np.random.default_rng(0), samples=2000)
    assert result["normal_rms"] == pytest.approx(theta, rel=1e-9)
    assert normal_db(result["normal_rms"]) == pytest.approx(20 * np.log10(np.pi / theta))
    assert normal_db(np.pi) == 0 and normal_db(0.0) == float("inf")
    # Reversed winding: every normal turned round, pi.
    flipped = surface_distance(V, F, V, F[:, ::-1], np.random.default_rng(0), samples=500)
    assert flipped["normal_rms"] == pytest.approx(np.pi) and flipped["p2s_rms"] < 1e-15


def test_normal_angle_error_does_not_see_a_midpoint_subdivision():
    # Subdividing both meshes keeps every surface point and its face normal,
    # so the error is the same up to sampling (20000 samples: ~1 %).
    V, F = icosphere(2)
    W = V * (1 + 0.03 * np.random.default_rng(6).normal(size=(len(V), 1)))
    coarse = surface_distance(V, F, W, F, np.random.default_rng(1))
    V2, F2 = trimesh.remesh.subdivide(V, F)
    W2, _ = trimesh.remesh.subdivide(W, F)
    fine = surface_distance(V2, F2, W2, F2, np.random.default_rng(2))
    assert coarse["normal_rms"] > 0.02
    assert fine["normal_rms"] == pytest.approx(coarse["normal_rms"], rel=0.03)
    assert fine["p2s_rms"] == pytest.approx(coarse["p2s_rms"], rel=0.03)


def test_a_zero_area_nearest_face_counts_a_right_angle():
    V = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    F = np.array([[0, 1, 2]])
    collapsed = np.zeros((3, 3))  # every vertex at one point, as "nothing shown"
    sample = sample_surface(V, F, 10, np.random.default_rng(0))
    assert sample.shape == (10, 3)
    with pytest.raises(ValueError, match="no area"):
        surface_distance(V, F, collapsed, F, np.random.default_rng(0), samples=10)
    from sgi.codec.metrics import _angles

    assert np.allclose(_angles(np.array([[0.0, 0, 1]]), np.zeros((1, 3))), np.pi / 2)


def test_corresponding_faces_give_the_tilt_and_the_sampled_measure_in_the_limit():
    # The square tilted by theta about x: every face pair differs by theta exactly.
    V = np.array([[0.0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]])
    F = np.array([[0, 1, 2], [0, 2, 3]])
    theta = 0.1
    tilt = np.array(
        [[1, 0, 0], [0, np.cos(theta), -np.sin(theta)], [0, np.sin(theta), np.cos(theta)]]
    )
    assert corresponding_normal_rms(V, V @ tilt.T, F) == pytest.approx(theta, rel=1e-12)
    assert corresponding_normal_rms(V, V, F) == 0.0
    # Face (0, 2, 3) folded over the diagonal: turned by pi, its area 1/2 -> 1.  Each
    # side weights by its own areas: (pi^2 / 2 + pi^2 * 2 / 3) / 2 = 7 pi^2 / 12.
    W = V.copy()
    W[3] = [1.0, -1.0, 0.0]
    assert corresponding_normal_rms(V, W, F) == pytest.approx(np.pi * np.sqrt(7 / 12), rel=1e-12)
    # A flat grid and a gentle bump of it: a sample's closest point lies over it, on
    # its own face or next to it, where the flat side's normal is the same; the
    # sampled measure (40,000 samples a side) is this within its sampling error.
    # (Over a curved reference it is not: a sample near an edge snaps to the
    # neighbouring face and adds its dihedral angle, see bench.objective.)
    n = 25
    x, y = (a.ravel() for a in np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n)))
    flat = np.column_stack([x, y, np.zeros_like(x)])
    k = np.arange(n - 1)
    corner = (k[:, None] * n + k[None, :]).ravel()
    G = np.concatenate(
        [
            np.column_stack([corner, corner + 1, corner + n + 1]),
            np.column_stack([corner, corner + n + 1, corner + n]),
        ]
    )
    bump = flat + np.column_stack([0 * x, 0 * y, 0.01 * np.sin(2 * np.pi * x) * np.cos(np.pi * y)])
    exact = corresponding_normal_rms(flat, bump, G)
    sampled = surface_distance(flat, G, bump, G, np.random.default_rng(0), 40000)["normal_rms"]
    assert exact > 0.02
    assert sampled == pytest.approx(exact, rel=0.02)
    with pytest.raises(ValueError, match="shapes differ"):
        corresponding_normal_rms(V, V[:3], F)


# --------------------------------------------------------------------------- #
# The split search's objective (issue 13, --objective)


@pytest.fixture(scope="module")
def bumpy_prepared():
    from sgi.codec import model as codec
    from sgi.codec.mesh import Mesh, Normalization
    from sgi.codec.param import parameterize
    from sgi.codec.spectrum import manifold_harmonics

    V, F = icosphere(3)
    V = V * (1 + 0.08 * np.sin(4 * V[:, :1]) * np.cos(3 * V[:, 1:2]))
    mesh = Mesh(V, F, Normalization.of(V))
    basis = manifold_harmonics(mesh, mesh.n_vertices, use_cache=False)
    param = parameterize(mesh.unit_vertices, F)
    return codec.prepare_model(mesh, param, [(32, 32), (64, 64)], basis, (0.02,))


def test_the_split_search_minimizes_the_objective_it_is_given(bumpy_prepared):
    from sgi.codec import model as codec
    from sgi.errors import CodecError

    p = bumpy_prepared
    V, F = p.mesh.unit_vertices, p.mesh.faces
    target = codec.budget_bytes(p, bpp=1.5)
    chosen = {}
    for objective in codec.OBJECTIVES:
        enc = codec.encode_model(p, target, None, split_steps=4, objective=objective)
        tried = enc.search.tried
        assert enc.search.objective == objective and len(tried) == 4
        best = min(tried, key=lambda t: (t[objective], t["d_r"]))
        assert enc.split == best["split"]
        chosen[objective] = tuple(enc.split)
        # each recorded figure is the objective of what the decoder will produce
        value = codec.split_objective(objective, V, enc.vertices, F)
        assert value == pytest.approx(best[objective], rel=1e-12)
        if objective == "d_H":
            assert value == mean_curvature_error(V, enc.vertices, F)
    # the objective decides: here d_H keeps one layer where d_r shares the bytes
    assert chosen["d_H"] != chosen["d_r"]
    with pytest.raises(CodecError, match="objective"):
        codec.encode_model(p, target, None, split_steps=4, objective="ssim")


@pytest.mark.slow
def test_the_cheap_normal_objective_picks_the_split_the_sampled_one_picks_on_spot():
    # sgi encode's defaults on spot, every split of the search coded once: the
    # corresponding-face angle (the "normal" objective) and the 5,000-sample angle
    # at closest points choose the same split, plain and progressive, and rank the
    # eight candidates alike; the objective is the metric.
    from bench.objective import mesh_row
    from tests.conftest import shared_mesh_path

    # Since the float32 ranges (632e661) the two best splits are 0.54 % apart
    # in the sampled angle (0.0949 at 0.875/0.125, 0.0954 at 1/0), less than
    # the sampling's own spread (the 1,000-sample angle and d_H pick 1/0, as the
    # cheap one does): so the cheap choice must score within 1 % of the sampled best.
    row = mesh_row(shared_mesh_path("spot"))
    assert len(row["splits"]) == 8
    full = row["values"]["normal_full"]
    chosen = row["splits"].index(row["chosen"]["normal_faces"])
    assert full[chosen] <= 1.01 * min(full)
    assert row["chosen_progressive"]["normal_faces"] == row["chosen_progressive"]["normal_full"]
    assert row["kendall_tau_vs_full"]["normal_faces"] >= 0.9


def test_sgi_encode_takes_the_objective_and_refuses_others(capsys):
    from sgi.codec import model as codec
    from sgi.tools.cli import build_parser

    parser = build_parser()
    args = parser.parse_args(["encode", "m.ply", "-o", "m.sgi"])
    assert args.objective == codec.DEFAULT_OBJECTIVE == "normal"
    assert (
        parser.parse_args(["encode", "m.ply", "-o", "m.sgi", "--objective", "p2s"]).objective
        == "p2s"
    )
    with pytest.raises(SystemExit) as exit_info:
        parser.parse_args(["encode", "m.ply", "-o", "m.sgi", "--objective", "ssim"])
    assert exit_info.value.code == 2 and "invalid choice: 'ssim'" in capsys.readouterr().err


def test_bench_quality_scores_rank_noise_and_nothing_on_a_sphere():
    # Every measure in dB: less noise scores higher, "nothing shown" (the
    # sphere shrunk to a point) lowest, and the verdicts read those numbers
    # as the checks say.
    from functools import partial

    from bench.quality import CHECKS, _verdicts
    from bench.quality import GEOMETRIC as MEASURES
    from bench.quality import scores as all_scores

    scores = partial(all_scores, measures=MEASURES)  # ssim_render: tests/test_image_quality.py
    V, F = icosphere(3)
    noise = np.random.default_rng(9).normal(size=V.shape)
    table = {
        f"sgi_upto_{k}": scores(V, F, V + sigma * noise, samples=2000)
        for k, sigma in ((1, 3e-3), (2, 1e-3), (3, 3e-4))
    }
    table["nothing"] = scores(V, F, 1e-6 * V, samples=2000)
    table["smooth"] = table["folded"] = table["sgi_upto_1"]
    assert set(table["nothing"]) == set(MEASURES)
    for measure in MEASURES:
        row = [table[k][measure] for k in ("nothing", "sgi_upto_1", "sgi_upto_2", "sgi_upto_3")]
        assert np.all(np.diff(row) > 0), (measure, row)
    # d_r of N(0, sigma^2 I_3) noise is sigma sqrt(3); the d_H forms are linear in
    # small noise, so a factor 10 / 3 less noise is 10 log10(10 / 3) = 5.2 dB.
    assert table["sgi_upto_2"]["psnr"] == pytest.approx(-20 * np.log10(1e-3 * np.sqrt(3)), abs=0.3)
    for form in ("dH_integrated", "dH_pointwise", "dH_uniform"):
        step = table["sgi_upto_3"][form] - table["sgi_upto_2"][form]
        assert step == pytest.approx(10 * np.log10(10 / 3), abs=0.05)
    # Noise of a third of an edge (~0.1) scores below nothing in the curvature
    # and normal measures (they do not see size), never in the distances.
    rough = scores(V, F, V + 3e-2 * noise, samples=2000)
    for measure in MEASURES:
        below = rough[measure] < table["nothing"][measure]
        assert below == (measure in ("dH_integrated", "dH_uniform", "normal")), measure
    sub = {
        "sgi_upto_1": {m: table["sgi_upto_1"][m] + (0.6 if m == "p2s" else 0.1) for m in MEASURES}
    }
    verdicts = _verdicts(table, sub)
    for measure in MEASURES:
        assert all(verdicts[measure][c] for c in CHECKS[:2])
        assert not verdicts[measure]["folded_below_smooth"]  # a tie is not below
        assert verdicts[measure]["density_within_0.5dB"] == (measure != "p2s")
    table["sgi_upto_2"]["normal"] = table["sgi_upto_3"]["normal"] + 1
    assert not _verdicts(table, sub)["normal"]["layers_monotone"]


def test_bench_quality_displacements_have_the_d_r_asked_and_fold_one_patch():
    from bench.quality import FOLD_SHARE, displacements

    V, F = icosphere(3)
    moved = displacements(V, F, 0.01)
    for W in moved.values():
        assert rms_error(V, W) == pytest.approx(0.01, rel=1e-12)
    offsets = np.linalg.norm(moved["folded"] - V, axis=1)
    assert np.count_nonzero(offsets) == round(FOLD_SHARE * len(V))
    assert np.allclose(offsets[offsets > 0], offsets.max())  # every spike the same height
