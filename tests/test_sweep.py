"""``sgi sweep`` (issue 6): server, proxy and clients as real processes on loopback."""

from __future__ import annotations

import csv
import json
import subprocess
import sys

import pytest

from sgi.codec import model as codec
from sgi.codec.container import read_container
from sgi.codec.mesh import DEFAULT_MESH, load_mesh


def _sgi(*args, timeout=600):
    return subprocess.run(
        [sys.executable, "-m", "sgi.tools.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
    )


@pytest.mark.slow
def test_sweep_at_no_loss_reaches_the_offline_decode_and_writes_its_tables(tmp_path):
    out = tmp_path / "sweep"
    settings = ["--loss", "0", "0.1", "--runs", "2", "--codecs", "sgi", "--protection", "uep"]
    proc = _sgi("sweep", *settings, "--no-render", "--out", str(out), "--json")
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout)
    assert {p.name for p in out.iterdir()} >= {"sweep.csv", "sweep.md", "sweep.png", "logs"}
    rows = list(csv.DictReader(open(out / "sweep.csv")))
    assert len(rows) == 4 and all(not r["error"] for r in rows)

    # No loss: every run ends at exactly the quality of the offline decode of
    # the file the server streamed.
    mesh = load_mesh(DEFAULT_MESH)
    offline = codec.evaluate(
        mesh, codec.decode_container(read_container(out / "models" / "spot-sgi.sgi"))
    )
    for row in rows:
        assert int(row["packets_received"]) > 0
        if float(row["loss"]) == 0:
            assert int(row["packets_lost"]) == 0
            # To the round trip through the client's PLY in input units.
            assert float(row["quality_db"]) == pytest.approx(offline["curvature_db"], abs=1e-6)
    # The proxy measured a loss near what it was told (2 x a few hundred packets).
    proxies = json.loads((out / "proxies.json").read_text())
    lossy = next(p for p in proxies if p["loss"] == 0.1)["final"]["to_client"]
    assert lossy["packets"] > 50 and 0.02 < lossy["loss_rate"] < 0.25
    settings = {(s["loss"], s["runs"]) for s in result["settings"]}
    assert settings == {(0.0, 2), (0.1, 2)}


def test_sweep_bad_arguments_exit_2_with_no_output(tmp_path):
    for bad in (
        ["--loss", "1.5"],
        ["--runs", "0"],
        ["--model", "no-such-mesh"],
        ["--burst", "0.5"],
    ):
        proc = _sgi("sweep", "--out", str(tmp_path / "x"), *bad, timeout=120)
        assert proc.returncode == 2, (bad, proc.stderr)
        assert "sweep" in proc.stderr or "--" in proc.stderr
        assert not (tmp_path / "x").exists()


@pytest.mark.slow
def test_demo_through_a_lossy_proxy_leaves_consistent_results(tmp_path):
    # The README's main command at 20 % loss, seeded: it completes, each layer
    # is recovered or concealed, and the client's counts fit the proxy's.
    out = tmp_path / "demo"
    proc = _sgi("demo", "--out", str(out), "--loss", "0.2", "--seed", "3", "--json")
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout)
    summary = json.loads((out / "summary.json").read_text())
    assert result["summary"] == summary
    assert summary["refinements"] >= 1 and summary["error"] is None
    assert summary["layers_complete"] == summary["layers_total"] or summary["slices_concealed"] > 0
    assert (out / summary["final_mesh"]).is_file()
    assert len(result["renders"]) == summary["refinements"]
    down = json.loads((out / "netem.json").read_text())["to_client"]
    assert down["packets"] == down["forwarded"] + down["lost"] + down["overflow"]
    assert 0.1 < down["loss_rate"] < 0.3
    # What the client saw of the data packets is within what the proxy let through.
    assert summary["packets_received"] <= down["forwarded"]
    assert summary["packets_lost"] <= down["lost"]
    lines = (out / "progress.jsonl").read_text().splitlines()
    assert len(lines) == summary["refinements"]


def test_demo_whose_server_cannot_start_fails_in_one_line_naming_the_servers_log(tmp_path):
    # A file that is no mesh: sgi-server exits before listening, and the demo
    # says so (through sgi.tools.launch) instead of waiting out its timeout.
    bogus = tmp_path / "bogus.ply"
    bogus.write_text("not a mesh\n")
    out = tmp_path / "demo"
    proc = _sgi("demo", str(bogus), "--out", str(out), timeout=300)
    assert proc.returncode == 2, proc.stderr
    error = proc.stderr.strip().splitlines()[-1]
    log = out / "logs" / "server.log"
    assert error.startswith("sgi demo: error: server exited (status ")
    assert error.endswith(f"before it was listening; see {log}")
    assert log.read_text().strip()  # the server said why
    assert (out / "logs" / "server.stdout").read_text() == ""
