"""``sgi-server`` as a real process: bind failures, bad models, signals, its encode child.

Each test starts the server on a folder of small models (the bumpy ellipsoid
of :func:`stream_helpers.synthetic_container`, written as .sgi files) and
reads its stdout (JSON lines) and stderr (progress, one line per skipped
model) as a user would.
"""

from __future__ import annotations

import asyncio
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import trimesh
from stream_helpers import synthetic_container

from sgi.transport import wire

pytestmark = pytest.mark.timeout(120)

LOOPBACK = "127.0.0.1"


@pytest.fixture(scope="module")
def good_sgi(tmp_path_factory) -> bytes:
    """The bytes of a small, valid 3-layer .sgi."""
    container = synthetic_container(tmp_path_factory.mktemp("server-cli"))
    return bytes(container)


def _argv(models: Path, cache: Path, *extra) -> list[str]:
    return [
        sys.executable,
        "-m",
        "sgi.server.cli",
        "--models",
        str(models),
        "--cache-dir",
        str(cache),
        "--port",
        "0",
        *extra,
    ]


def _start(models: Path, cache: Path, *extra) -> subprocess.Popen:
    return subprocess.Popen(
        _argv(models, cache, *extra), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


def _listening(proc: subprocess.Popen) -> dict:
    line = proc.stdout.readline()
    assert line, proc.stderr.read()
    return json.loads(line)


def _stop(proc: subprocess.Popen, sig=signal.SIGINT) -> tuple[int, str, str]:
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=30)
    return proc.returncode, out, err


# --------------------------------------------------------------------------- 1: bind failures


@pytest.mark.parametrize("where", ["port in use", "address not local", "unknown host"])
def test_a_failed_bind_exits_2_with_one_line(good_sgi, tmp_path, where):
    models = tmp_path / "models"
    models.mkdir()
    (models / "m.sgi").write_bytes(good_sgi)
    taken = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    taken.bind((LOOPBACK, 0))
    host, port = {
        "port in use": (LOOPBACK, taken.getsockname()[1]),
        "address not local": ("192.0.2.1", 9000),  # TEST-NET-1: on no interface here
        "unknown host": ("no-such-host.invalid", 9000),
    }[where]
    argv = _argv(models, tmp_path / "cache", "--quiet")
    argv[argv.index("--port") + 1] = str(port)
    try:
        proc = subprocess.run([*argv, "--host", host], capture_output=True, text=True, timeout=60)
    finally:
        taken.close()
    assert proc.returncode == 2, proc.stderr
    assert proc.stdout == ""
    (line,) = proc.stderr.strip().splitlines()
    assert line.startswith(f"sgi-server: error: cannot listen on {host}:{port}: ")


def test_sigterm_and_sigint_stop_a_listening_server(good_sgi, tmp_path):
    models = tmp_path / "models"
    models.mkdir()
    (models / "m.sgi").write_bytes(good_sgi)
    for sig in (signal.SIGTERM, signal.SIGINT):
        proc = _start(models, tmp_path / "cache", "--quiet")
        assert _listening(proc)["models"] == ["m"]
        status, out, _ = _stop(proc, sig)
        assert status == 0 and json.loads(out)["stopped"] is True


# --------------------------------------------------------------------------- 2, 15: bad models


def _torus_ply(path: Path) -> None:
    torus = trimesh.creation.torus(major_radius=1.0, minor_radius=0.3)
    torus.export(path)


def test_bad_models_are_skipped_in_one_line_each_and_the_rest_served(good_sgi, tmp_path):
    models = tmp_path / "models"
    models.mkdir()
    (models / "good.sgi").write_bytes(good_sgi)
    (models / "twin.sgi").write_bytes(good_sgi)
    (models / "twin.SGI").write_bytes(good_sgi)  # the same stem: the second is skipped
    (models / "truncated.sgi").write_bytes(good_sgi[: len(good_sgi) // 2])
    (models / ("x" * 236 + ".sgi")).write_bytes(good_sgi)  # a 240-character name
    (models / "unreadable.sgi").symlink_to("/proc/self/mem")  # read() fails (EIO), even as root
    _torus_ply(models / "torus.ply")  # genus 1: the encoder refuses it
    sphere = trimesh.creation.icosphere(subdivisions=2)
    sphere.export(models / "sphere.stl")  # STL: duplicate vertices, needs --repair
    proc = _start(models, tmp_path / "cache")
    try:
        listening = _listening(proc)
    finally:
        status, out, err = _stop(proc)
    assert listening["models"] == ["good", "twin"]
    assert status == 0 and json.loads(out)["stopped"] is True
    skipped = [line for line in err.splitlines() if line.startswith("sgi-server: skipped ")]
    named = {line.split(" ", 3)[2].rstrip(":") for line in skipped}
    bad = {"twin.sgi", "truncated.sgi", "x" * 236 + ".sgi", "unreadable.sgi", "torus.ply"}
    assert named == bad | {"sphere.stl"}, err
    assert len(skipped) == len(named)
    by_name = {line.split(" ", 3)[2].rstrip(":"): line for line in skipped}
    assert "another model is named 'twin'" in by_name["twin.sgi"]
    assert "more than a request carries" in by_name["x" * 236 + ".sgi"]
    assert "Input/output error" in by_name["unreadable.sgi"]
    assert "sgi encode failed (status 2)" in by_name["torus.ply"]
    assert "sgi encode failed (status 2)" in by_name["sphere.stl"]
    assert "Traceback" not in err


def test_repair_is_passed_to_the_encoder_and_keys_the_cache():
    from sgi.server.cli import _encode_options, build_parser

    plain = build_parser().parse_args(["--models", "."])
    repaired = build_parser().parse_args(["--models", ".", "--repair"])
    assert "--repair" not in _encode_options(plain)
    assert _encode_options(repaired) == [*_encode_options(plain), "--repair"]


def test_a_folder_with_nothing_servable_exits_2(good_sgi, tmp_path):
    models = tmp_path / "models"
    models.mkdir()
    (models / "truncated.sgi").write_bytes(good_sgi[:100])
    (models / "empty.sgi").write_bytes(b"")
    proc = subprocess.run(
        _argv(models, tmp_path / "cache", "--quiet"), capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 2 and proc.stdout == ""
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 3 and "Traceback" not in proc.stderr
    assert [line.split(" ", 3)[2] for line in lines[:2]] == ["empty.sgi:", "truncated.sgi:"]
    assert (
        lines[2].startswith("sgi-server: error: --models ")
        and "no model could be served" in lines[2]
    )


def test_file_names_with_newlines_and_escapes_stay_on_their_line(good_sgi, tmp_path):
    models = tmp_path / "models"
    models.mkdir()
    evil = 'a\nsgi-server: error: forged\x1b[2J"\u202e'
    (models / f"{evil}.sgi").write_bytes(good_sgi[:50])  # truncated: skipped, named in a line
    (models / f"ok\n{evil}.sgi").write_bytes(good_sgi)  # served, named in progress lines
    proc = _start(models, tmp_path / "cache")
    try:
        listening = _listening(proc)
    finally:
        status, out, err = _stop(proc)
    assert listening["models"] == [f"ok\n{evil}"]  # JSON carries the name exactly
    assert "\x1b" not in err and "\u202e" not in err
    assert not any(line.startswith("sgi-server: error") for line in err.splitlines())
    (skip,) = [line for line in err.splitlines() if line.startswith("sgi-server: skipped")]
    assert skip.startswith('sgi-server: skipped a\\nsgi-server: error: forged\\x1b[2J"\\u202e.sgi:')


def test_printable_escapes_exactly_what_a_terminal_acts_on():
    from sgi.server.cli import printable

    assert printable("spot-é 3.ply") == "spot-é 3.ply"
    assert printable("a\nb\rc\td\x1b\x7f\u202e\u2028") == "a\\nb\\rc\\td\\x1b\\x7f\\u202e\\u2028"
    assert printable("bad\udcff.ply") == "bad\\udcff.ply"  # an undecodable byte of a name


# --------------------------------------------------------------------------- 9: the encode child


def _children(pid: int) -> list[int]:
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(entry.name))
    return out


def _alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def test_stopping_the_server_during_its_encode_ends_the_encode_child(tmp_path):
    from conftest import SPOT

    models = tmp_path / "models"
    models.mkdir()
    (models / "spot.ply").write_bytes(SPOT.read_bytes())
    cache = tmp_path / "cache"
    proc = _start(models, cache, "--bpp", "0.5")
    deadline = time.monotonic() + 60
    children: list[int] = []
    while time.monotonic() < deadline and not children and proc.poll() is None:
        children = [c for c in _children(proc.pid) if "encode" in _cmdline(c)]
        time.sleep(0.05)
    assert children, "no encode child started"
    time.sleep(0.5)  # the child is importing and solving
    status, out, _ = _stop(proc, signal.SIGTERM)
    assert status == 0 and json.loads(out) == {"stopped": True, "sessions": 0}
    assert not any(_alive(c) for c in children)


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


# --------------------------------------------------------------------------- 3, 10, 11: sessions


async def _hold_sessions(server, sockets: int, host: str) -> tuple[int, int]:
    """``sockets`` sockets on ``host`` each ask for a session: (sessions granted, refused)."""
    loop = asyncio.get_running_loop()
    socks = []
    for _ in range(sockets):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind((host, 0))
        s.setblocking(False)
        socks.append(s)
    granted = refused = 0
    try:
        cookies = {}
        end = loop.time() + 5.0
        resend = 0.0
        while len(cookies) < len(socks) and loop.time() < end:
            if loop.time() >= resend:  # requests a full socket buffer dropped go again
                resend = loop.time() + 0.5
                for cid, s in enumerate(socks, 1):
                    if cid not in cookies:
                        s.sendto(bytes(wire.Request.padded(cid, "m", 1200, 1200)), server)
            for cid, s in enumerate(socks, 1):
                if cid not in cookies:
                    try:
                        packet = wire.parse_datagram(s.recv(2048))
                    except BlockingIOError:
                        continue
                    if isinstance(packet, wire.Challenge):
                        cookies[cid] = packet.cookie
            await asyncio.sleep(0.01)
        answered: set[int] = set()
        end = loop.time() + 5.0
        resend = 0.0
        while len(answered) < len(socks) and loop.time() < end:
            if loop.time() >= resend:
                resend = loop.time() + 0.5
                for cid, s in enumerate(socks, 1):
                    if cid not in answered:
                        s.sendto(bytes(wire.Echo(cid, cookies[cid], "m", 1200)), server)
            for cid, s in enumerate(socks, 1):
                while True:
                    try:
                        packet = wire.parse_datagram(s.recv(2048))
                    except BlockingIOError:
                        break
                    if cid in answered:
                        continue
                    if isinstance(packet, wire.Error):
                        refused += 1
                        answered.add(cid)
                    elif isinstance(packet, wire.ManifestChunk | wire.Data):
                        granted += 1
                        answered.add(cid)
            await asyncio.sleep(0.01)
    finally:
        for s in socks:
            s.close()
    return granted, refused


def test_one_process_with_256_sockets_holds_four_sessions_and_a_real_client_is_served(
    good_sgi, tmp_path
):
    from sgi.client.cli import StreamClient
    from sgi.client.refine import RefinementWriter
    from sgi.transport.session.client import ClientSession

    models = tmp_path / "models"
    models.mkdir()
    (models / "m.sgi").write_bytes(good_sgi)
    proc = _start(models, tmp_path / "cache", "--quiet")
    try:
        port = int(_listening(proc)["listening"].rsplit(":", 1)[1])

        async def scenario():
            granted, refused = await _hold_sessions((LOOPBACK, port), 256, "127.0.0.2")
            loop = asyncio.get_running_loop()
            session = ClientSession("m", loop.time(), deadline=20.0)
            start = time.monotonic()
            client = StreamClient(
                session, lambda: RefinementWriter(tmp_path / "out", start, render_size=None)
            )
            summary = await client.run((LOOPBACK, port))
            return granted, refused, summary

        granted, refused, summary = asyncio.run(scenario())
    finally:
        _stop(proc)
    assert (granted, refused) == (4, 252)
    assert summary["complete"]


def test_the_server_keeps_no_record_per_closed_session():
    """Closed sessions are counted into a few numbers, whatever their number."""
    import tracemalloc

    from sgi.server.service import ClosedSessions
    from sgi.transport.session.events import SessionClosed

    closed = ClosedSessions()

    def churn(n: int, base: int) -> None:
        for k in range(n):
            event = SessionClosed(base + k, ("10.0.0.1", 1000 + k), "m", 1000, 3, 0.5, 0, 0, "x", 0)
            closed.add(event)

    churn(100, 0)
    tracemalloc.start()
    before = tracemalloc.take_snapshot()
    churn(20000, 1 << 20)
    after = tracemalloc.take_snapshot()
    tracemalloc.stop()
    grown = sum(s.size_diff for s in after.compare_to(before, "filename"))
    assert closed.count == 20100 and closed.bytes_sent == 20100 * 1000
    assert closed.reasons == {"x": 20100}
    assert grown < 20000 * 8  # well under a byte per session, let alone 510


# --------------------------------------------------------------------------- issue 17: --workers


def test_a_cookie_of_one_worker_is_valid_at_another_with_the_shared_key():
    secret = bytes(range(32))
    issuer, other = wire.CookieJar(secret, 10.0), wire.CookieJar(secret, 10.0)
    cookie = issuer.issue(("192.0.2.7", 4000), 99, now=5.0)
    assert other.valid(cookie, ("192.0.2.7", 4000), 99, now=6.0)
    assert not wire.CookieJar(bytes(32), 10.0).valid(cookie, ("192.0.2.7", 4000), 99, now=6.0)


def test_workers_share_one_port_each_serves_clients_and_all_end_with_the_parent(good_sgi, tmp_path):
    from sgi.client.cli import StreamClient
    from sgi.client.refine import RefinementWriter
    from sgi.transport.session.client import ClientSession

    models = tmp_path / "models"
    models.mkdir()
    (models / "m.sgi").write_bytes(good_sgi)
    proc = _start(
        models, tmp_path / "cache", "--quiet", "--workers", "2", "--max-sessions-per-host", "32"
    )
    try:
        info = _listening(proc)
        port = int(info["listening"].rsplit(":", 1)[1])
        assert info["workers"] == 2 and info["models"] == ["m"]
        workers = [c for c in _children(proc.pid) if "--reuse-port" in _cmdline(c)]
        assert len(workers) == 2

        async def scenario(clients: int):
            loop = asyncio.get_running_loop()
            start = time.monotonic()
            runs = []
            for i in range(clients):
                session = ClientSession("m", loop.time(), deadline=20.0)
                out = tmp_path / f"out{i}"
                runs.append(
                    StreamClient(
                        session, lambda out=out: RefinementWriter(out, start, render_size=None)
                    ).run((LOOPBACK, port))
                )
            return await asyncio.gather(*runs)

        # 16 clients, 16 source ports: the kernel spreads them over the two workers
        # (all on one: probability 2 ** -15).
        summaries = asyncio.run(scenario(16))
    finally:
        status, out, _ = _stop(proc, signal.SIGTERM)
    assert all(s["complete"] for s in summaries)
    assert status == 0
    stopped = json.loads(out.strip().splitlines()[-1])
    assert stopped["sessions"] == 16 and len(stopped["per_worker"]) == 2
    assert min(stopped["per_worker"]) >= 1, stopped
    assert not any(_alive(w) for w in workers)


def test_a_worker_without_its_key_exits_2(good_sgi, tmp_path):
    models = tmp_path / "models"
    models.mkdir()
    (models / "m.sgi").write_bytes(good_sgi)
    env = {k: v for k, v in os.environ.items() if k != "SGI_SERVER_SECRET"}
    done = subprocess.run(
        _argv(models, tmp_path / "cache", "--reuse-port"), capture_output=True, text=True, env=env
    )
    assert done.returncode == 2
    assert done.stderr.strip().splitlines() == [
        "sgi-server: error: --reuse-port is for the workers of --workers (SGI_SERVER_SECRET unset)"
    ]


def test_with_two_workers_one_address_still_holds_four_sessions(good_sgi, tmp_path):
    models = tmp_path / "models"
    models.mkdir()
    (models / "m.sgi").write_bytes(good_sgi)
    proc = _start(models, tmp_path / "cache", "--quiet", "--workers", "2")
    try:
        port = int(_listening(proc)["listening"].rsplit(":", 1)[1])
        granted, refused = asyncio.run(_hold_sessions((LOOPBACK, port), 64, "127.0.0.2"))
    finally:
        _stop(proc, signal.SIGTERM)
    # Each worker holds 4 // 2 per address; 64 sockets reach both (all on one: 2 ** -63).
    assert (granted, refused) == (4, 60)
