"""``sgi encode DIR -o OUTDIR`` (issue 17): a catalog encoded as Dask tasks.

The cluster tests run the real command on a real two-worker LocalCluster
(two worker processes, one thread each) over real meshes: the bundled Spot,
a small ellipsoid written here, and a torus, which SGI refuses (genus 1) and
the catalog must report and skip.  Each file the catalog writes is compared
with the single-file ``sgi encode`` of the same mesh and options, byte for
byte.  Tiny resolutions and budgets keep the encodes short; the cluster's
start (two spawned interpreters importing scipy) is what makes them slow.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from sgi.tools.cli import main
from tests.conftest import SPOT, icosphere

pytest.importorskip("distributed")

#: Options of every encode here: tiny layers and budget, a short split search.
SMALL = ("--res", "32", "64", "--bytes", "3000", "--split-steps", "2")


def write_mesh(path: Path, V: np.ndarray, F: np.ndarray) -> Path:
    import trimesh

    trimesh.Trimesh(V, F, process=False).export(path)
    return path


@pytest.fixture(scope="module")
def catalog_dir(tmp_path_factory) -> Path:
    """spot.ply, ellipsoid.obj (642 vertices) and torus.ply (genus 1: refused)."""
    import trimesh

    folder = tmp_path_factory.mktemp("catalog")
    (folder / "spot.ply").write_bytes(SPOT.read_bytes())
    V, F = icosphere(3)
    write_mesh(folder / "ellipsoid.obj", V * [1.0, 0.7, 0.5], F)
    torus = trimesh.creation.torus(1.0, 0.35, major_sections=24, minor_sections=12)
    write_mesh(folder / "torus.ply", torus.vertices, torus.faces)
    (folder / "notes.txt").write_text("not a mesh: ignored\n")
    return folder


def sgi(*args, env=None, **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "sgi.tools.cli", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=900,
        env={**os.environ, **(env or {})},
        **kwargs,
    )


@pytest.fixture(scope="module")
def catalog_run(catalog_dir, tmp_path_factory):
    """One run of ``sgi encode DIR -o OUTDIR --workers 2 --json`` and its JSON lines."""
    out = tmp_path_factory.mktemp("encoded") / "models"
    cache = tmp_path_factory.mktemp("harmonics")
    proc = sgi(
        "encode",
        catalog_dir,
        "-o",
        out,
        "--workers",
        2,
        *SMALL,
        "--json",
        env={"SGI_CACHE_DIR": str(cache)},
    )
    records = [json.loads(line) for line in proc.stdout.splitlines()]
    return proc, records, out, cache


@pytest.mark.slow
def test_a_catalog_writes_every_good_mesh_and_reports_the_bad_one(catalog_run, catalog_dir):
    proc, records, out, _ = catalog_run
    assert proc.returncode == 1, proc.stderr  # one mesh failed, the rest written
    assert "local cluster of 2 worker processes" in proc.stderr
    by_name = {r["name"]: r for r in records}
    assert sorted(by_name) == ["ellipsoid", "spot", "torus"]  # one line per mesh
    assert by_name["torus"]["status"] == "error"
    message = by_name["torus"]["message"]
    assert "genus 1" in message and "\n" not in message
    # The message names the catalog's file, not the worker's copy of it.
    assert message.startswith(str(catalog_dir / "torus.ply"))
    assert sorted(p.name for p in out.iterdir()) == ["ellipsoid.sgi", "spot.sgi"]
    for name in ("ellipsoid", "spot"):
        record = by_name[name]
        assert record["status"] == "ok"
        assert record["output"] == str(out / f"{name}.sgi")
        assert record["file_bytes"] == (out / f"{name}.sgi").stat().st_size
        assert record["budget_bytes"] == 3000 and record["file_bytes"] <= 3000 * 1.05
        assert [(x["width"], x["height"]) for x in record["layers"]] == [(32, 32), (64, 64)]
    # Progress per model on stderr, the skipped one with its reason.
    assert "ellipsoid: SGI" in proc.stderr and "spot: SGI" in proc.stderr
    assert "torus: skipped: " in proc.stderr
    assert "2 of 3 meshes encoded" in proc.stderr


def one_thread_environment() -> dict:
    """The BLAS and OpenMP thread counts a Dask worker process starts with (one each)."""
    import dask

    environ = dask.config.get("distributed.nanny.pre-spawn-environ")
    assert environ["OPENBLAS_NUM_THREADS"] == environ["OMP_NUM_THREADS"] == 1
    return {k: str(v) for k, v in environ.items()}


@pytest.mark.slow
def test_each_file_is_the_single_file_encode_of_its_mesh(catalog_run, catalog_dir, tmp_path):
    """Byte for byte under the worker's one BLAS thread; with the machine's default threads
    the layer codestreams are the same and the header's float ranges differ in the last
    bits (a multithreaded BLAS sums in another order), so the decoded meshes agree to 1e-12."""
    from sgi.codec import model as codec
    from sgi.codec.container import Container

    proc, records, out, cache = catalog_run
    assert proc.returncode == 1, proc.stderr
    for mesh in ("spot.ply", "ellipsoid.obj"):
        stem = Path(mesh).stem
        catalog_bytes = (out / f"{stem}.sgi").read_bytes()
        pinned, default = tmp_path / f"{stem}-1.sgi", tmp_path / f"{stem}-n.sgi"
        for path, env in ((pinned, one_thread_environment()), (default, {})):
            one = sgi(
                "encode",
                catalog_dir / mesh,
                "-o",
                path,
                *SMALL,
                "--quiet",
                env={"SGI_CACHE_DIR": str(cache), **env},
            )
            assert one.returncode == 0, one.stderr
        assert catalog_bytes == pinned.read_bytes(), mesh
        ours, theirs = Container.parse(catalog_bytes), Container.parse(default.read_bytes())
        for k in range(len(ours.header["layers"])):
            assert ours.sections[f"layer{k + 1}"] == theirs.sections[f"layer{k + 1}"], mesh
        a, b = codec.decode_container(ours), codec.decode_container(theirs)
        np.testing.assert_array_equal(a.faces, b.faces)
        np.testing.assert_allclose(a.vertices, b.vertices, rtol=0, atol=1e-12)


@pytest.mark.slow
def test_all_good_meshes_exit_zero_and_rewrite_outputs_whole(catalog_dir, tmp_path):
    folder = tmp_path / "good"
    folder.mkdir()
    (folder / "spot.ply").write_bytes((catalog_dir / "spot.ply").read_bytes())
    out = tmp_path / "out"
    out.mkdir()
    (out / "spot.sgi").write_bytes(b"an older file")
    proc = sgi(
        "encode", folder, "-o", out, "--workers", 1, *SMALL, env={"SGI_CACHE_DIR": str(tmp_path)}
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout == ""  # no --json: the report is on stderr
    assert sorted(p.name for p in out.iterdir()) == ["spot.sgi"]
    assert (out / "spot.sgi").read_bytes()[:4] != b"an o"


def descendants(pid: int) -> set[int]:
    """Every live process whose parent chain leads to ``pid``."""
    parents = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            parents[int(entry.name)] = int(stat.rsplit(")", 1)[1].split()[1])
    found, frontier = set(), {pid}
    while frontier:
        frontier = {p for p, parent in parents.items() if parent in frontier} - found
        found |= frontier
    return found


def alive(pid: int) -> bool:
    """Running (a zombie no one has reaped yet counts as gone)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.slow
@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_closes_the_cluster_and_leaves_no_worker_and_no_partial_file(
    catalog_dir, tmp_path, signum
):
    out = tmp_path / "out"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "sgi.tools.cli",
            "encode",
            str(catalog_dir),
            "-o",
            str(out),
            "--workers",
            "2",
            *SMALL,
        ],
        stderr=subprocess.PIPE,
        stdout=subprocess.DEVNULL,
        text=True,
        env={**os.environ, "SGI_CACHE_DIR": str(tmp_path / "cache")},
        start_new_session=True,  # the signal goes to the command alone, as `kill PID` does
    )
    try:
        lines = []
        for line in proc.stderr:
            lines.append(line)
            if "local cluster of 2 worker processes" in line:
                break
        workers = descendants(proc.pid)
        assert len(workers) >= 2, lines  # the two worker processes, at least
        time.sleep(1.0)  # the encodes are under way
        proc.send_signal(signum)
        rest = proc.stderr.read()
        status = proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert status == 128 + signum, "".join(lines) + rest
    assert "interrupted" in rest and "the cluster closed" in rest
    deadline = time.monotonic() + 30
    while any(alive(p) for p in workers) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not [p for p in workers if alive(p)], "worker processes outlived the command"
    # Whatever was written is whole: nothing but complete .sgi files.
    from sgi.codec.container import Container

    for path in out.iterdir() if out.exists() else ():
        assert path.suffix == ".sgi" and not path.name.startswith("."), path
        Container.parse(path.read_bytes())


# --------------------------------------------------------------- refused before any cluster


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--workers", "0"], "--workers must be 1..256"),
        (["--scheduler", "localhost:8786"], "expected tcp://HOST:PORT"),
        (["--scheduler", "tcp://host"], "expected tcp://HOST:PORT"),
        (["--scheduler", "tcp://h:8786", "--workers", "2"], "has its own workers"),
        (["--eps", "0.01", "--layers", "3"], "needs 2 tolerances"),
        (["--eps", "0.01", "--res", "32"], "--res needs 2 resolutions"),
        (["--lowpass", "filter", "--m-max", "50"], "the filter computes no eigenfunctions"),
    ],
)
def test_bad_arguments_exit_2_before_any_cluster(catalog_dir, tmp_path, capsys, extra, message):
    out = tmp_path / "out"
    assert main(["encode", str(catalog_dir), "-o", str(out), *extra]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.splitlines()) == 1, err
    assert not out.exists()


def test_folders_without_meshes_or_with_two_of_one_name_are_refused(tmp_path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["encode", str(empty), "-o", str(tmp_path / "out")]) == 2
    assert "no mesh files" in capsys.readouterr().err
    twice = tmp_path / "twice"
    twice.mkdir()
    V, F = icosphere(1)
    write_mesh(twice / "ball.ply", V, F)
    write_mesh(twice / "ball.obj", V, F)
    assert main(["encode", str(twice), "-o", str(tmp_path / "out")]) == 2
    assert "would both write ball.sgi" in capsys.readouterr().err
    # An output that exists and is no directory.
    (tmp_path / "file.sgi").write_bytes(b"")
    assert main(["encode", str(twice), "-o", str(tmp_path / "file.sgi")]) == 2
    assert "is not a directory" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_a_single_file_encode_refuses_the_catalog_options(tmp_path, capsys):
    for extra in (["--workers", "2"], ["--scheduler", "tcp://127.0.0.1:8786"]):
        assert main(["encode", str(SPOT), "-o", str(tmp_path / "x.sgi"), *extra]) == 2
        assert "only when MESH is a directory" in capsys.readouterr().err
    assert not (tmp_path / "x.sgi").exists()


def test_catalog_entries_are_largest_first(tmp_path):
    from sgi.tools.catalog import catalog_entries

    for name, subdivisions in (("small.ply", 1), ("large.ply", 3), ("middle.OBJ", 2)):
        write_mesh(tmp_path / name, *icosphere(subdivisions))
    (tmp_path / ".hidden.ply").write_bytes(b"")
    entries = catalog_entries(tmp_path, tmp_path / "out")
    assert [e.name for e in entries] == ["large", "middle", "small"]
    assert [e.output for e in entries] == [tmp_path / "out" / f"{e.name}.sgi" for e in entries]
    assert entries[0].size > entries[1].size > entries[2].size


def test_a_task_reports_a_refused_mesh_by_the_catalogs_path(tmp_path):
    """The task itself, outside a worker: a torus comes back as one error line."""
    import trimesh

    from sgi.tools import encode
    from sgi.tools.catalog import encode_task

    torus = trimesh.creation.torus(1.0, 0.35, major_sections=16, minor_sections=8)
    path = write_mesh(tmp_path / "torus.ply", torus.vertices, torus.faces)
    from sgi.tools.cli import build_parser

    parsed = build_parser().parse_args(["encode", str(path), "-o", str(tmp_path / "t.sgi")])
    options = {k: v for k, v in vars(parsed).items() if k not in ("mesh", "output", "func")}
    options.update(quiet=True, json=False)
    outcome = encode_task(encode.run, options, "torus.ply", path.read_bytes(), "/catalog/x.ply")
    assert outcome["status"] == "error"
    assert outcome["message"].startswith("/catalog/x.ply: ") and "genus 1" in outcome["message"]
    assert not (tmp_path / "t.sgi").exists()


@pytest.mark.slow
def test_a_real_scheduler_and_its_workers_encode_the_catalog(catalog_dir, dask_scheduler, tmp_path):
    """``--scheduler``: a ``dask scheduler`` and two ``dask worker`` processes, as the
    compose profile runs them (here on 127.0.0.1), given the catalog as bytes."""
    address = dask_scheduler
    env = {**os.environ, "SGI_CACHE_DIR": str(tmp_path / "cache")}
    out = tmp_path / "out"
    proc = sgi("encode", catalog_dir, "-o", out, "--scheduler", address, *SMALL, "--json", env=env)
    assert proc.returncode == 1, proc.stderr
    assert f"3 meshes on {address} (2 workers now)" in proc.stderr
    status = {r["name"]: r["status"] for r in map(json.loads, proc.stdout.splitlines())}
    assert status == {"spot": "ok", "ellipsoid": "ok", "torus": "error"}
    assert sorted(p.name for p in out.iterdir()) == ["ellipsoid.sgi", "spot.sgi"]
