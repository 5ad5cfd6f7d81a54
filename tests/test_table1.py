"""``sgi study table1`` (issue 5) on a small configuration: files, ranges, constraints."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from sgi.tools.cli import main
from sgi.transport.channel import GilbertElliott

SMALL = (
    "--gi-size 128 --sgi-sizes 64 64 128 --tile-size 64 --packet-size 16 --bpp 0.4 0.55 "
    "--loss 0.02 0.2 --source-bpp 0.2 0.3 0.4 --tolerances 0.04 0.03 --m-max 120"
).split()
RUNS = 60


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    base = tmp_path_factory.mktemp("table1")
    # Shared with test_codec and test_streaming: one eigen-solve of spot per session.
    cache = tmp_path_factory.getbasetemp() / "issue4-harmonics"
    out = base / "out"
    capture = base / "stdout.json"
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        argv = ["study", "table1", "--out", str(out), "--runs", str(RUNS), "--seed", "3"]
        code = main([*argv, "--cache-dir", str(cache), "--json", *SMALL])
    capture.write_text(buf.getvalue())
    assert code == 0
    return out, json.loads(buf.getvalue())


def test_writes_its_files_and_one_row_per_cell(study):
    out, result = study
    assert sorted(p.name for p in out.iterdir()) == ["table1.csv", "table1.md", "table1.png"]
    rows = list(csv.DictReader((out / "table1.csv").open()))
    assert len(rows) == 2 * 2 * 2 * 2
    assert {(r["codec"], r["scheme"]) for r in rows} == {
        (c, s) for c in ("GI", "SGI") for s in ("EEP", "UEP")
    }
    table = (out / "table1.md").read_text()
    assert "| 0.40 (SGI) |" in table and "| UEP bpp |" in table
    assert (out / "table1.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert set(result["findings"]) >= {"sgi_above_gi_cells", "uep_at_least_eep_cells"}
    # The counts in both measures from the same cells: the table's own measure
    # gives the findings above; d_H's count SGI above GI by the cells' d_H means.
    by_measure = result["findings_by_measure"]
    assert by_measure[result["measure"]] == result["findings"]
    cells = {(c["codec"], c["scheme"], c["bpp"], c["loss"]): c for c in result["cells"]}
    above = total = 0
    for (name, scheme, bpp, loss), cell in cells.items():
        other = cells.get(("GI", scheme, bpp, loss))
        if name == "SGI" and cell.get("runs") and other and other.get("runs"):
            total += 1
            above += cell["mean_dh_db"] > other["mean_dh_db"]
    assert by_measure["d_H"]["sgi_above_gi_cells"] == f"{above}/{total}"


def test_allocations_respect_the_order_and_the_budget(study):
    _, result = study
    for row in result["cells"]:
        assert row["runs"] == RUNS
        w = [int(x) for x in row["source_rows"].split("/")]
        sent = [x for x in w if x]
        assert w[: len(sent)] == sent, "only a suffix of groups may be left out"
        assert sent == sorted(sent), "r_1 >= r_2 >= ...: w must not decrease"
        if row["scheme"] == "EEP":
            assert len(set(w)) == 1
        n, m = row["n_packets"], row["packet_size"]
        sizes = [int(x) for x in row["group_bytes"].split("/")]
        columns = sum(-(-s // x) for s, x in zip(sizes, w, strict=True) if x)
        assert row["used_bytes"] == n * columns <= n * m <= row["budget_bytes"]


def test_numbers_are_in_range_and_agree_with_the_channel(study):
    _, result = study
    levels = result["group_levels_db"]
    for row in result["cells"]:
        key = "normal_db" if row["measure"] == "normal" else "db"
        level = levels[row["codec"]][f"{row['source_bpp']:g}"][key]
        assert row["min_db"] - 1e-9 <= row["mean_db"] <= max(level) + 1e-9
        # Every cell in both measures: the table's and the paper's d_H.
        dh = levels[row["codec"]][f"{row['source_bpp']:g}"]["db"]
        assert min(dh) - 1e-9 <= row["mean_dh_db"] <= max(dh) + 1e-9
        assert row["mean_db"] == pytest.approx(
            row["mean_normal_db"] if row["measure"] == "normal" else row["mean_dh_db"]
        )
        assert row["std_db"] >= 0 and 0 <= row["layer1_lost"] <= 1
        assert row["lossless_db"] == pytest.approx(level[-1])
        if row["codec"] == "SGI":
            # Layer 1 is one tile: it is lost exactly when more than N - w_1 packets are.
            w1 = int(row["source_rows"].split("/")[0])
            channel = GilbertElliott.from_loss_and_burst(row["loss"], row["burst"])
            p = 1.0 - np.cumsum(channel.loss_pmf(row["n_packets"]))[row["n_packets"] - w1]
            assert abs(row["layer1_lost"] - p) <= 4 * np.sqrt(p * (1 - p) / RUNS) + 0.02


def test_the_drop_bounds_and_the_paired_comparison(study):
    _, result = study
    bounds = result["drop_bounds"]
    # Per measure, codec and budget: 2 x 2 x 2 here.
    assert len(bounds) == 8
    cells = {(c["codec"], c["scheme"], c["bpp"], c["loss"]): c for c in result["cells"]}
    for b in bounds:
        assert b["block_bound_last_db"] <= b["capacity_bound_last_db"] + 1e-12
        assert b["capacity_bound_last_db"] <= b["capacity_bound_first_db"] + 1e-12
        key = "normal" if b["measure"] == "normal" else "dh"
        first = cells[(b["codec"], "UEP", b["bpp"], b["loss_first"])]
        assert b["measured_first_db"] == pytest.approx(first[f"mean_{key}_db"])
        assert b["bound_drop_db"] == pytest.approx(
            b["measured_first_db"] - b["capacity_bound_last_db"]
        )
        assert b["target_feasible"] == (b["bound_drop_db"] < 0.2)
        assert b["capacity_bytes_last"] == pytest.approx(0.8 * b["budget_bytes"])
        # Nothing shown scores below every decode in the normal measure (not so in d_H).
        assert b["nothing_is_best"] is False or b["measure"] == "d_H"
        assert b["pet_bound_last_db"] <= b["block_bound_last_db"] + 1e-9
    for c in result["cells"]:
        assert len(c["run_normal_db"]) == len(c["run_dh_db"]) == RUNS
        assert np.mean(c["run_dh_db"]) == pytest.approx(c["mean_dh_db"])
    for found in result["findings_by_measure"].values():
        # In expectation (the allocation's own objective) UEP never loses to an EEP
        # that keeps the base layer within the cap.
        ge = sum(
            cells[(c, "UEP", b, x)]["expected_cost"] <= e["expected_cost"] + 1e-9
            for (c, s, b, x), e in cells.items()
            if s == "EEP" and e.get("runs")
        )
        assert found["uep_expected_at_least_eep_cells"].split("/")[0] == str(ge)
        for (c, s, b, x), e in cells.items():
            if s == "EEP" and e.get("runs") and e["layer1_loss_probability"] <= 0.005:
                assert cells[(c, "UEP", b, x)]["expected_cost"] <= e["expected_cost"] + 1e-9
        for v in found["uep_below_eep"]:
            e = cells[(v["codec"], "EEP", v["bpp"], v["loss"])]
            assert v["eep_layer1_loss_probability"] == e["layer1_loss_probability"]
            assert v["within_2se"] == (v["uep_minus_eep_db"] >= -2 * v["paired_se_db"])


def test_bad_arguments_exit_2_and_write_nothing(tmp_path, capsys):
    out = tmp_path / "never"
    for bad in (["--packet-size", "1"], ["--loss", "1.5"], ["--runs", "0"], ["--burst", "0.5"]):
        assert main(["study", "table1", "--out", str(out), *bad]) == 2
        assert "error" in capsys.readouterr().err
        assert not out.exists()


def test_the_default_measure_is_the_normal_angle_and_nothing_scores_a_random_direction(study):
    _, result = study
    assert result["measure"] == "normal" and result["objective"] == "normal_db"
    # The RMS angle between a fixed direction and uniformly random ones, by sampling.
    rng = np.random.default_rng(0)
    d = rng.normal(size=(400_000, 3))
    angles = np.arccos(np.clip(d[:, 2] / np.linalg.norm(d, axis=1), -1, 1))
    assert result["normal_nothing_rad"] == pytest.approx(np.sqrt(np.mean(angles**2)), rel=2e-3)
    for levels in result["group_levels_db"].values():
        for level in levels.values():
            # Nothing shown scores below every decode, and each group adds quality.
            assert level["normal_db"][0] < min(level["normal_db"][1:])


def test_unequal_protection_keeps_the_base_layer(study):
    from sgi.transport.uep import DEFAULT_MAX_BASE_LOSS

    _, result = study
    for row in result["cells"]:
        if row["scheme"] != "UEP" or row["codec"] != "SGI":
            continue
        n, m = row["n_packets"], row["packet_size"]
        size = int(row["group_bytes"].split("/")[0])
        cdf = np.cumsum(GilbertElliott.from_loss_and_burst(row["loss"], row["burst"]).loss_pmf(n))
        feasible = [w for w in range(1, n + 1) if -(-size // w) <= m and 1 - cdf[n - w] <= 0.005]
        w1 = int(row["source_rows"].split("/")[0])
        assert row["layer1_loss_probability"] == pytest.approx(1 - cdf[n - w1], abs=1e-12)
        if feasible:
            assert 1 - cdf[n - w1] <= DEFAULT_MAX_BASE_LOSS + 1e-12
    # And the source rate: when any rate's base group could be kept within the cap,
    # the cell's is (a rate whose allocation drops the cap never wins on cost).
    for row in result["cells"]:
        if row["scheme"] != "UEP" or not row.get("runs"):
            continue
        n, m = row["n_packets"], row["packet_size"]
        cdf = np.cumsum(GilbertElliott.from_loss_and_burst(row["loss"], row["burst"]).loss_pmf(n))
        bases = [lv["bytes"][0] for lv in result["group_levels_db"][row["codec"]].values()]
        if any(-(-b // w) <= m and 1 - cdf[n - w] <= 0.005 for b in bases for w in range(1, n)):
            assert row["layer1_loss_probability"] <= DEFAULT_MAX_BASE_LOSS + 1e-12


# --------------------------------------------------------------------------- #
# The drop target's bound, the paired comparison, UEP's candidates (no study run)


def test_the_rate_distortion_hull_and_the_loss_bounds_by_hand():
    from sgi.tools.studies.table1 import loss_bound, rd_upper_hull

    # (250, 18) lies below the chord (200, 20)-(300, 21); (300, 21) is the best.
    points = [(0, 5), (100, 15), (200, 20), (300, 21), (250, 18), (350, 19)]
    assert rd_upper_hull(points).tolist() == [[0, 5], [100, 15], [200, 20], [300, 21]]
    # Capacity (1 - 0.2) x 250 = 200 bytes: 20 dB; (1 - 0.4) x 250 = 150: half way, 17.5.
    assert loss_bound(points, 250, 0.2) == {"capacity_bytes": 200.0, "capacity_db": 20.0}
    # Two packets of 100 bytes, P(0, 1, 2 lost) = 0.5, 0.3, 0.2: 0.5 x 20 + 0.3 x 15 + 0.2 x 5.
    got = loss_bound(points, 250, 0.4, loss_pmf=[0.5, 0.3, 0.2], packet_size=100)
    assert got["capacity_db"] == pytest.approx(17.5)
    assert got["block_db"] == pytest.approx(15.5)
    # Beyond the best point the bound is flat: more bytes never score less, nor more.
    assert loss_bound(points, 1000, 0.1)["capacity_db"] == 21.0
    # A best point before a worse one: the hull ends there (free disposal).
    assert rd_upper_hull([(0, 0), (150, 25), (300, 21)]).tolist() == [[0, 0], [150, 25]]


def test_the_block_bound_is_below_the_capacity_bound_on_a_real_channel():
    from sgi.tools.studies.table1 import loss_bound

    points = [(0, 5.3), (1600, 14.0), (2422, 15.7), (3221, 16.6), (4019, 17.1)]
    pmf = GilbertElliott.from_loss_and_burst(0.2, 2.0).loss_pmf(70)
    got = loss_bound(points, 70 * 64, 0.2, loss_pmf=pmf, packet_size=64)
    # Jensen: the hull is concave and E[received] = 0.8 x 70 packets.
    assert got["block_db"] <= got["capacity_db"] + 1e-12
    assert got["capacity_bytes"] == pytest.approx(0.8 * 70 * 64)


def test_paired_difference_uses_the_runs_when_both_cells_have_them():
    from sgi.tools.studies.table1 import paired_difference

    base = np.linspace(10, 20, 30)
    a = {"run_db": (base + 0.1).tolist(), "mean_db": base.mean() + 0.1, "std_db": base.std(ddof=1)}
    b = {"run_db": base.tolist(), "mean_db": base.mean(), "std_db": base.std(ddof=1)}
    a["runs"] = b["runs"] = 30
    diff, se = paired_difference(a, b)
    assert diff == pytest.approx(0.1) and se == pytest.approx(0.0, abs=1e-12)
    # Without the runs, independent standard errors: hypot of the two.
    del a["run_db"]
    diff, se = paired_difference(a, b)
    assert se == pytest.approx(np.hypot(1, 1) * base.std(ddof=1) / np.sqrt(30))


class _FakeSource:
    """Two groups, the first alone worse than nothing (as in d_H): its clipped R_1 is 0."""

    sizes = (768, 457)
    costs = np.array([10.0, 12.074, 1.103])
    gains = np.clip(-np.diff(costs), 0, None)

    def expected_cost(self, decodable):
        p = np.concatenate([[1.0], decodable, [0.0]])
        return float(np.dot(p[:-1] - p[1:], self.costs))


def test_uep_candidates_hold_eep_whenever_it_meets_the_cap():
    from sgi.tools.studies.table1 import _candidates, _meets_cap
    from sgi.transport import uep

    src = _FakeSource()
    pmf = GilbertElliott.from_loss_and_burst(0.2, 2.0).loss_pmf(51)
    (eep,) = _candidates(src, "EEP", 51, 51, pmf)
    assert eep.source_rows == (25, 25) and _meets_cap(eep)
    # The section 6.1 optimum alone, blind to the first group's harm, costs more than EEP.
    alone = uep.allocate_unequal_protection(src.sizes, src.gains, 51, packet_size=51, loss_pmf=pmf)
    assert src.expected_cost(alone.decodable) > src.expected_cost(eep.decodable) + 1e-4
    got = _candidates(src, "UEP", 51, 51, pmf)
    assert eep in got and alone in got
    best = min(got, key=lambda a: src.expected_cost(a.decodable))
    assert src.expected_cost(best.decodable) <= src.expected_cost(eep.decodable)


def test_the_priority_encoding_bound_by_hand():
    from sgi.tools.studies.table1 import loss_bound, pet_bound

    # N = 2 packets, P(0, 1, 2 lost) = 0.5, 0.3, 0.2: P(K >= 1) = 0.8, P(K >= 2) = 0.5.
    points, pmf = [(0, 0), (1, 6), (3, 10)], [0.5, 0.3, 0.2]
    # One column: 1 byte at w = 1 (6 x 0.8 = 4.8) beats 2 bytes at w = 2 (h(2) = 8, x 0.5).
    assert pet_bound(points, pmf, 1) == pytest.approx(4.8)
    # Two columns: w = (1, 2) gives 6 x 0.8 + (h(3) - h(1)) x 0.5 = 6.8, above (1, 1)
    # (h(2) x 0.8 = 6.4) and (2, 2) (h(4) = 10, x 0.5).
    assert pet_bound(points, pmf, 2) == pytest.approx(6.8)
    # The cap: P(0, 1, 2 lost) = 0.6, 0.35, 0.05, the smallest decode 2 bytes, hull
    # (0, 0)-(3, 10).  Free: w = (1, 2), 10/3 x 0.95 + 20/3 x 0.6 = 7.1667.  Within a
    # 5 % base loss only w = 1 is safe for the columns below 2 bytes: (1, 1), 20/3 x 0.95.
    points, pmf = [(0, 0), (2, 6), (3, 10)], [0.6, 0.35, 0.05]
    assert pet_bound(points, pmf, 2) == pytest.approx(10 / 3 * 0.95 + 20 / 3 * 0.6)
    assert pet_bound(points, pmf, 2, max_base_loss=0.05) == pytest.approx(20 / 3 * 0.95)
    # And it never exceeds the block bound (the receiver of K packets gets K M bytes).
    pmf = GilbertElliott.from_loss_and_burst(0.2, 2.0).loss_pmf(20)
    points = [(0, 5.0), (300, 15.0), (600, 18.0), (900, 19.0)]
    block = loss_bound(points, 20 * 48, 0.2, loss_pmf=pmf, packet_size=48)["block_db"]
    assert pet_bound(points, pmf, 48) <= block + 1e-9
