"""``sgi study rd`` (issue 4): the rate-distortion sweep writes its table and figures."""

from __future__ import annotations

import csv
import json
import math
import os
import subprocess
import sys

import pytest

from sgi.errors import SGIError
from sgi.tools.studies.rd import parse_config


def _sgi(*args, cache=None):
    env = dict(os.environ)
    if cache is not None:
        env["SGI_CACHE_DIR"] = str(cache)
    return subprocess.run(
        [sys.executable, "-m", "sgi.tools.cli", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=900,
        env=env,
    )


def test_parse_config():
    assert parse_config("gi:512") == {
        "name": "GI-512",
        "kind": "gi",
        "eps": [],
        "res": [(512, 512)],
    }
    sgi = parse_config("sgi:0.04,0.01:128/128/256x200")
    assert sgi["eps"] == [0.04, 0.01] and sgi["res"] == [(128, 128), (128, 128), (256, 200)]
    for bad in ("gi", "sgi:0.01:64", "sgi:x:64/64", "gi:4", "sgi:-1:64/64", "jpeg:1"):
        with pytest.raises(SGIError):
            parse_config(bad)


@pytest.mark.slow
def test_rd_study_on_spot_writes_csv_plots_and_strip(tmp_path, tmp_path_factory):
    out = tmp_path / "rd"
    cache = tmp_path_factory.getbasetemp() / "issue4-harmonics"
    proc = _sgi(
        "study",
        "rd",
        "--out",
        out,
        "--budget-scope",
        "layers",  # what this test asserts: the layers' budget, Draco given their bytes
        "--configs",
        "gi:96",
        "sgi:0.04:48/96",
        "gi:48",
        "--bpp",
        0.5,
        1.5,
        3.0,
        "--tile-size",
        48,
        "--split-steps",
        3,
        "--json",
        cache=cache,
    )
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    assert sorted(result["files"]) == [
        "rd.csv",
        "rd_dH.png",
        "rd_normal.png",
        "rd_p2s.png",
        "rd_psnr.png",
        "strip.png",
    ]
    for name in result["files"]:
        assert (out / name).stat().st_size > 0
    with open(out / "rd.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["config"] for r in rows] == (
        ["GI-96"] * 3 + ["SGI-48/96"] * 3 + ["GI-48"] * 3 + ["Draco"] * 3
    )
    # One budget is the same bytes for every configuration: bits per pixel of the
    # largest top layer (96 x 96), also for the GI-48.
    for r in rows:
        assert int(r["target_bytes"]) == int(round(float(r["bpp_target"]) * 96 * 96 / 8))
    for r in rows:
        # Every codec in the connectivity-free measure; Hausdorff >= RMS.
        assert 0 < float(r["p2s_rms"]) <= float(r["hausdorff"])
        # The normal measure per point: an angle below that of a random direction
        # (1.713 rad, nothing shown) and its dB, 20 log10(pi / angle).
        angle = float(r["normal_rms"])
        assert 0 < angle < math.sqrt((math.pi**2 - 4) / 2)
        assert float(r["normal_db"]) == pytest.approx(20 * math.log10(math.pi / angle))
    for r in rows[:9]:
        assert float(r["grid_normal_db"]) == pytest.approx(
            20 * math.log10(math.pi / float(r["grid_normal_rms"]))
        )
        # A grid-only file is the layers and a header; the full one adds the
        # connectivity; the grid mesh is measured too.
        assert int(r["layer_bytes"]) < int(r["grid_file_bytes"]) < int(r["file_bytes"])
        assert int(r["grid_file_bytes"]) - int(r["layer_bytes"]) < 2000
        assert float(r["grid_p2s_rms"]) > 0
    for r in rows[:9]:
        assert r["objective"] == "normal"  # the split search's default
    draco = rows[9:]
    for r in draco:
        budget = int(round(float(r["bpp_target"]) * 96 * 96 / 8))
        assert int(r["file_bytes"]) <= int(r["target_bytes"]) == budget
        assert r["d_H"] == "" and int(r["draco_bits"]) in (8, 9, 10, 11, 12, 14, 16)
    p2s = [float(r["p2s_rms"]) for r in draco]
    assert p2s == sorted(p2s, reverse=True)
    assert set(result["least_p2s_rms"]) == {"0.5", "1.5", "3"}
    for config in ("GI-96", "SGI-48/96", "GI-48"):
        mine = [r for r in rows if r["config"] == config]
        assert all(r["error"] == "" for r in mine)
        for r in mine:
            assert abs(int(r["layer_bytes"]) / int(r["target_bytes"]) - 1) <= 0.05
        d_h = [float(r["d_H"]) for r in mine]
        assert d_h == sorted(d_h, reverse=True)  # quality rises with the budget
        normal = [float(r["normal_db"]) for r in mine]
        assert normal[-1] > normal[0]
    assert set(result["least_d_H"]) == {"0.5", "1.5", "3"}
    assert set(result["highest_normal_db"]) == {"0.5", "1.5", "3"}
    for bpp, name in result["highest_normal_db"].items():
        best = max(
            (r for r in rows if f"{float(r['bpp_target']):g}" == bpp),
            key=lambda r: float(r["normal_db"]),
        )
        assert best["config"] == name


def test_rd_study_bad_config_leaves_no_directory(tmp_path):
    out = tmp_path / "rd"
    proc = _sgi("study", "rd", "--out", out, "--configs", "sgi:0.01:64")
    assert proc.returncode == 2 and "layers need" in proc.stderr
    assert not out.exists()
