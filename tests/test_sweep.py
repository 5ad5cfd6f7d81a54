"""``sgi sweep`` (issue 6): server, proxy and clients as real processes on loopback."""

from __future__ import annotations

import argparse
import contextlib
import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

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
            # To the round trip through the client's PLY in input units: float32
            # coordinates move 10 log10(1/d_H) by about 1e-6 dB (1.1e-6 on Spot's
            # stretch map), so 1e-5 dB, a relative 4e-7.
            assert float(row["quality_db"]) == pytest.approx(offline["curvature_db"], abs=1e-5)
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
        ["no-such-mesh"],
        ["--model", "spot"],  # gone: the mesh is the positional, as in every command
        ["--burst", "0.5"],
        ["--assume-loss", "0.9"],
        ["--assume-loss", "every"],
        ["--assume-loss", "each", "--receivers", "0,0.2"],
        ["--assume-loss", "each", "--loss", "0.6"],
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


def test_demo_checks_rate_and_preview_port_before_anything_starts(tmp_path):
    import socket

    out = tmp_path / "demo"
    proc = _sgi("demo", "--out", str(out), "--rate", "fast", timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.strip().splitlines() == [
        "sgi demo: error: not a bit rate: 'fast' (examples: 2Mbit, 500kbit, 1Mbps)"
    ]
    assert not out.exists()
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        proc = _sgi("demo", "--out", str(out), "--preview-port", str(port), timeout=120)
    assert proc.returncode == 2, proc.stderr
    (line,) = proc.stderr.strip().splitlines()
    assert line.startswith(f"sgi demo: error: --preview-port {port}: cannot listen on 127.0.0.1:")
    assert not out.exists()


def _descendants(pid: int) -> set[int]:
    """Every process below ``pid``, from /proc's children lists."""
    found, todo = set(), [pid]
    while todo:
        parent = todo.pop()
        for task in Path(f"/proc/{parent}/task").glob("*"):
            with contextlib.suppress(OSError):
                for child in map(int, (task / "children").read_text().split()):
                    if child not in found:
                        found.add(child)
                        todo.append(child)
    return found


def _alive(pid: int) -> bool:
    with contextlib.suppress(OSError):
        return Path(f"/proc/{pid}/stat").read_text().split(") ")[1][0] != "Z"
    return False


@pytest.mark.slow
def test_sigterm_ends_the_demo_and_every_child_at_once(tmp_path):
    # Issue #16: the server and its encode child ran on for about 45 s, and the
    # demo ended in a BrokenPipeError traceback.  An empty cache makes the server
    # encode, so the signal arrives while the encode child works.
    env = {**os.environ, "SGI_CACHE_DIR": str(tmp_path / "cache")}
    argv = [sys.executable, "-m", "sgi.tools.cli", "demo", "--out", str(tmp_path / "demo")]
    proc = subprocess.Popen(argv, stderr=subprocess.PIPE, text=True, env=env)
    try:
        deadline = time.monotonic() + 60
        children: set[int] = set()
        while len(children) < 2 and time.monotonic() < deadline:  # the server and its encode
            time.sleep(0.1)
            children = _descendants(proc.pid)
        assert len(children) >= 2, "the server did not start its encode"
        proc.send_signal(signal.SIGTERM)
        t0 = time.monotonic()
        status = proc.wait(30)
        stderr = proc.stderr.read()
        ended_in = time.monotonic() - t0
    finally:
        proc.kill()
    gone = time.monotonic() + 10
    while any(map(_alive, children)) and time.monotonic() < gone:
        time.sleep(0.05)
    assert not [pid for pid in children if _alive(pid)]
    assert status == 143 and "Traceback" not in stderr, stderr
    assert stderr.strip().splitlines()[-1] == "sgi demo: stopped (SIGTERM); every child ended"
    print(f"demo and {len(children)} children ended {ended_in:.1f} s after SIGTERM")


@pytest.mark.slow
def test_the_default_demo_loses_packets_refines_in_steps_and_starts_clean(tmp_path):
    out = tmp_path / "demo"
    (out / "logs").mkdir(parents=True)
    stale = ["refine-07.png", "refine-07.ply", "contact.png", "logs/old.log", "summary.json"]
    for name in stale:
        (out / name).write_text("from an earlier run")
    (out / "notes.txt").write_text("the user's own")
    proc = _sgi("demo", "--out", str(out), "--preview-linger", "0s")
    assert proc.returncode == 0, proc.stderr[-3000:]
    lines = proc.stdout.splitlines()
    assert lines[0].startswith("preview: http://127.0.0.1:")
    summary = json.loads((out / "summary.json").read_text())
    down = json.loads((out / "netem.json").read_text())["to_client"]
    # Loss really happens at the default 5 %, near the nominal rate, and is repaired.
    assert summary["packets_lost"] > 0 and 0.025 <= down["loss_rate"] <= 0.1
    assert summary["layers_complete"] == summary["layers_total"] == 3
    records = [json.loads(line) for line in (out / "progress.jsonl").read_text().splitlines()]
    assert [r["layers_complete"] for r in records] == [1, 2, 3]
    assert sum(line.startswith("  refinement ") for line in lines) == 3
    renders = sorted(p.name for p in out.glob("refine-*.png"))
    assert renders == ["refine-01.png", "refine-02.png", "refine-03.png"]
    assert not (out / "refine-07.ply").exists() and not (out / "logs" / "old.log").exists()
    assert (out / "notes.txt").read_text() == "the user's own"
    assert (out / "contact.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow
def test_forward_only_sweep_loses_quality_with_loss(tmp_path):
    # Issue 18: without repair rounds, what the FEC does not recover is concealed,
    # so quality moves with loss.  Protected for no loss (and kept so), at 20 %
    # Spot's 128-128-256 SGI conceals a few units in every run.
    out = tmp_path / "sweep"
    settings = ["--loss", "0", "0.2", "--runs", "2", "--codecs", "sgi", "--protection", "uep"]
    settings += ["--no-repair", "--no-adapt", "--assume-loss", "0"]
    settings += ["--res", "128", "128", "256", "--bpp", "8", "--simulate", "30"]
    proc = _sgi("sweep", *settings, "--no-render", "--out", str(out), "--json")
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = {s["loss"]: s for s in json.loads(proc.stdout)["settings"]}
    clean, lossy = result[0.0], result[0.2]
    assert clean["quality_db_sem"] == pytest.approx(0, abs=1e-9)  # every run the same decode
    assert clean["base_lost_share"] == 0 and clean["bytes_per_run"] > 0
    # Below the lossless figure by more than its standard error (or the base layer lost).
    if lossy["base_lost_share"] < 1:
        assert lossy["quality_db"] + 2 * lossy["quality_db_sem"] < clean["quality_db"], lossy
    assert lossy["bytes_per_run"] >= clean["bytes_per_run"] * 0.5
    rows = list(csv.DictReader(open(out / "sweep.csv")))
    for row in rows:
        fates = sum(int(row[k] or 0) for k in ("units_by_fec", "units_concealed", "units_missing"))
        if float(row["loss"]) == 0:
            assert fates == 0 and row["end"] in (
                "complete",
                "server closed: forward only: every block sent once",
            )
        else:
            assert int(row["units_concealed"]) + int(row["units_missing"]) > 0 or row["error"]
    assert "± s.e." in (out / "sweep.md").read_text()
    # The Table 1 simulation of the same first pass: equal without loss (d_H; the
    # normal angle moves with the float32 PLY); at 20 % see the agreement test.
    assert clean["simulated_quality_db"] == pytest.approx(clean["quality_db"], abs=1e-5)
    assert clean["agreement_z"] == 0
    assert "agreement:" in (out / "comparison.md").read_text()


@pytest.mark.slow
def test_forward_only_sweep_agrees_with_the_table1_simulation(tmp_path, monkeypatch):
    # Issue 18, a small version of the agreement check: the sweep's end-to-end mean
    # and the Table 1 study's simulation of the same stream (its own simulate(), over
    # the server's blocks) agree within a loose 4 combined standard errors at 12 %
    # loss, protected for 5 %, and the simulation is the study's code path.
    from sgi.tools.studies import table1

    calls = []
    original = table1.simulate
    monkeypatch.setattr(
        table1, "simulate", lambda *a, **k: calls.append(a) or original(*a, **k), raising=True
    )
    out = tmp_path / "sweep"
    settings = ["--loss", "0.12", "--runs", "8", "--codecs", "sgi", "--protection", "uep"]
    settings += ["--no-repair", "--no-adapt", "--assume-loss", "0.05", "--simulate", "200"]
    proc = _sgi("sweep", *settings, "--no-render", "--out", str(out), "--json")
    assert proc.returncode == 0, proc.stderr[-3000:]
    (cell,) = json.loads(proc.stdout)["settings"]
    assert cell["simulated_runs"] == 200 and cell["e2e_runs"] >= 7
    assert abs(cell["agreement_z"]) < 4, cell
    assert abs(cell["base_lost_share"] - cell["simulated_base_lost_share"]) < 0.5, cell
    # The simulation is table1.simulate (in-process check of the same function).
    from sgi.codec.mesh import DEFAULT_MESH, load_mesh
    from sgi.tools.studies import sweep

    src, model = sweep._source(out / "models" / "spot-sgi.sgi", load_mesh(DEFAULT_MESH))
    runs = sweep.simulate_forward_only(src, model, 0.12, 2.0, 5, 1, False, (0.05, 2.0))
    assert len(calls) == 1 and set(runs) >= {"dh_db", "normal_db", "layer1_lost"}
    assert runs["dh_db"].shape == (5,)


@pytest.mark.slow
def test_sweep_one_stream_to_receivers_at_their_own_loss(tmp_path):
    # Issue 18, the multicast-like case over real UDP: one server session per run
    # through the fan-out relay, a lossless receiver and one at 30 %.
    out = tmp_path / "sweep"
    settings = ["--receivers", "0,0.3", "--runs", "2", "--codecs", "sgi", "--protection", "uep"]
    settings += ["--no-repair", "--no-adapt", "--assume-loss", "0.05"]
    proc = _sgi("sweep", *settings, "--no-render", "--out", str(out), "--json")
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = {s["loss"]: s for s in json.loads(proc.stdout)["settings"]}
    clean, lossy = result[0.0], result[0.3]
    # The lossless receiver decodes the file the server streamed, exactly.
    mesh = load_mesh(DEFAULT_MESH)
    offline = codec.evaluate(
        mesh, codec.decode_container(read_container(out / "models" / "spot-sgi.sgi"))
    )
    assert clean["quality_db"] == pytest.approx(offline["curvature_db"], abs=1e-5)
    assert clean["failed"] == 0 and clean["measured_loss"] == 0
    # One stream served both: the same bytes per run, one server session per run.
    assert clean["bytes_per_run"] == lossy["bytes_per_run"] > 0
    sessions = (out / "logs" / "server-uep.log").read_text().strip().splitlines()
    assert len(sessions) == 2
    assert 0.1 < lossy["measured_loss"] < 0.5
    rows = list(csv.DictReader(open(out / "sweep.csv")))
    assert sorted((r["receiver"], r["run"]) for r in rows) == [
        ("0", "0"),
        ("0", "1"),
        ("1", "0"),
        ("1", "1"),
    ]
    assert "kB sent per run" in (out / "sweep.md").read_text()


@pytest.mark.slow
def test_grid_only_sweep_protects_each_loss_rate_and_measures_at_the_input_vertices(tmp_path):
    # Issue 18 at the server's own stream: grid-only SGI files, a server per loss
    # rate protecting for it (--assume-loss each), each client's grid mesh measured
    # at the input's vertices rebuilt from it (GridMeasure), as the simulation
    # measures its decodes.
    import numpy as np

    from sgi.tools.studies import sweep

    out = tmp_path / "sweep"
    settings = ["--loss", "0", "0.2", "--runs", "2", "--codecs", "sgi", "--protection", "uep"]
    settings += ["--no-repair", "--no-adapt", "--assume-loss", "each", "--simulate", "20"]
    settings += ["--grid-only", "--bpp", "8"]
    proc = _sgi("sweep", *settings, "--no-render", "--out", str(out), "--json")
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = {s["loss"]: s for s in json.loads(proc.stdout)["settings"]}
    assert {p.name for p in (out / "logs").glob("server-*.log")} == {
        "server-uep-0.log",
        "server-uep-0.2.log",
    }
    streamed = read_container(out / "models" / "spot-sgi.sgi")
    twin = read_container(out / "twins" / "spot-sgi.sgi")
    assert codec.is_grid_only(streamed) and not codec.is_grid_only(twin)
    # The twin holds the same layers: its own decode is the grid decode's image
    # sampled at the input's image coordinates, exactly.
    grid = sweep.GridMeasure(out / "twins" / "spot-sgi.sgi")
    image = codec.decode_container(streamed).image
    np.testing.assert_allclose(
        grid.vertices(image, 3), codec.decode_container(twin).vertices, rtol=0, atol=1e-12
    )
    # A lossless client's grid mesh measures as the offline decode of the twin
    # (the float32 PLY moves d_H by far less than 1e-4 dB).
    mesh = load_mesh(DEFAULT_MESH)
    offline = codec.evaluate(mesh, codec.decode_container(twin))
    clean = result[0.0]
    assert clean["failed"] == 0 and clean["base_lost_share"] == 0
    assert clean["quality_db"] == pytest.approx(offline["curvature_db"], abs=1e-4)
    # The simulation rounds its decodes as the client's PLY does: equal in both measures.
    assert clean["simulated_quality_db"] == pytest.approx(clean["quality_db"], abs=1e-9)
    assert clean["simulated_normal_db"] == pytest.approx(clean["normal_db"], abs=1e-9)
    assert clean["agreement_z"] == 0 and clean["agreement_z_normal_db"] == 0
    # Protected for 20 %, the stream sends more parity than protected for none.
    assert result[0.2]["bytes_per_run"] > 1.2 * clean["bytes_per_run"]
    # The simulation's decodes of a grid-only model go through the same measure.
    from sgi.codec.metrics import curvature_db

    src, _ = sweep._source(out / "models" / "spot-sgi.sgi", mesh, grid)
    d_h = src.decode(frozenset(range(src.manifest.n_units)))[0]
    assert curvature_db(d_h) == pytest.approx(offline["curvature_db"], abs=1e-4)


def test_sweep_takes_the_mesh_as_its_first_argument_and_says_so_for_model(tmp_path):
    from sgi.tools.studies import sweep

    parser = argparse.ArgumentParser()
    sweep.register(parser.add_subparsers())
    args = parser.parse_args(["sweep", "hand-8k", "--out", str(tmp_path)])
    assert args.mesh == "hand-8k" and args.old_model is None
    assert parser.parse_args(["sweep", "--out", str(tmp_path)]).mesh == str(DEFAULT_MESH)
    proc = _sgi("sweep", "--model", "hand-8k", "--out", str(tmp_path / "x"), timeout=120)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "sgi sweep hand-8k --out DIR" in lines[0], proc.stderr
    assert not (tmp_path / "x").exists()


def test_the_sweep_figure_has_one_colour_per_series_error_bars_and_run_counts():
    from sgi.tools.studies import sweep

    rows = []
    for protection, base in (("uep", 30.0), ("eep", 29.0)):
        for loss in (0.02, 0.2):
            for k, spread in enumerate((-0.5, 0.5, 0.0)):
                rows.append(
                    {
                        "codec": "sgi",
                        "protection": protection,
                        "loss": loss,
                        "run": k,
                        "quality_db": base - 10 * loss + spread,
                        "normal_db": base + 3 - 10 * loss + spread,
                        "layers_used": 3,
                        "packets_received": 90,
                        "time_to_first_preview": 1.0 + k,
                        "time_to_final_quality": 2.0 + k,
                        "error": "",
                    }
                )
    fig = sweep._figure(rows, [], "spot")
    try:
        normal, dh, times = fig.axes
        for ax in (normal, dh):
            bars = ax.containers
            assert len(bars) == 2  # one error-bar series per (codec, protection)
            for bar in bars:
                line, _, (segments,) = bar.lines
                heights = [abs(seg[1][1] - seg[0][1]) / 2 for seg in segments.get_segments()]
                # Three runs of spread -0.5, 0.5, 0: s.e. = std / sqrt(3) = 0.5 / sqrt(3).
                assert heights == pytest.approx([0.5 / 3**0.5] * 2)
        labels = [t.get_text() for t in normal.get_legend().get_texts()]
        assert labels == ["SGI EEP (3 runs)", "SGI UEP (3 runs)"]
        # The same colour for a series in every panel, a different one per series.
        colours = {}
        for ax in (normal, dh, times):
            for line in ax.get_lines():
                label = line.get_label()
                if label.startswith("_"):
                    continue
                series = label.split(" (")[0]
                colours.setdefault(series, set()).add(line.get_color())
        assert set(colours) == {"SGI EEP", "SGI UEP"}
        assert all(len(c) == 1 for c in colours.values())
        assert colours["SGI EEP"] != colours["SGI UEP"]
    finally:
        import matplotlib.pyplot as plt

        plt.close(fig)
