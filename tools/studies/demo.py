"""``sgi demo``: the streaming system on loopback, server, lossy proxy and client.

Starts ``sgi-server`` on the bundled model (or MESH), ``sgi-netem`` in front of
it at 5 % Gilbert-Elliott loss (mean burst 2, seeded) and one ``sgi-client``
through the proxy, as three processes on 127.0.0.1, with the client's live
preview on a free port (its URL printed first); when the client is done,
stops the other two and leaves in --out the client's renders, meshes,
``progress.jsonl`` and ``summary.json``, the proxy's statistics, a contact
sheet of the refinements (``contact.png``) and every process's log, and prints
a summary on stdout.

What it is set up to show (measured on Spot):

- Refinement in steps: the model is encoded at every command's default
  budget, 12 bits per top-layer pixel (:data:`sgi.codec.constants.DEFAULT_BPP`,
  which is chosen so that each of three refinements is visibly better on
  every shared mesh) in FEC blocks of 8 packets (:data:`DEMO_BLOCK_PACKETS`),
  so its three layers travel in separate blocks and each is decoded on its own.
- Loss that happens: the grid-only stream (about 25 kB of layers, no side
  information) in datagrams of at most 400 bytes (:data:`DEMO_DATAGRAM`), about
  95 packets at 64 kbit/s over about 4-5 s; with the proxy's seed 6 at 5 % its
  measured downstream loss is 4.9 % and the three layers arrive apart (measured
  2026-12-21, seeds 1-8: seed 1 lost none, seeds 4, 7 and 8 gave 1-2 refinements
  because a lost packet of layer 2 waited for the repair round).

A cold first run need not solve Spot's eigenpairs (7 s on an idle 2-core
machine, 75-100 s on a loaded one): the package ships Spot encoded as the
demo's server would encode it (``sgi/data/spot.sgi``) with a fingerprint
beside it (``spot.sgi.json``: the mesh's hash, the server's encode options
and cache version, the format version the encoder writes, the package
version).  The demo serves that file only when the fingerprint equals what the
server would use now (:func:`shipped_model`); otherwise it says why in one
line and the server encodes as before.  A test compares the shipped file with
a fresh encode, byte for byte; ``python -m sgi.tools.studies.demo --refresh``
(or ``scripts/refresh_demo_model.sh``) rewrites both.

With ``--turntable N`` the final refinement's mesh is also rendered turning
once about its up axis (``turntable-00.png`` ... and the animated
``turntable.png``, as ``sgi render --turntable``).

Its children are its own: SIGINT or SIGTERM stops every process it started
(the server's encode child with it), and a run first removes what an earlier
run left in --out.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import signal
import socket
import sys
from pathlib import Path

from sgi.codec.constants import DEFAULT_BPP
from sgi.codec.mesh import DEFAULT_MESH, load_mesh
from sgi.errors import SGIError
from sgi.files import check_output_dir, write_atomic
from sgi.quantities import argument_type, parse_duration, parse_rate
from sgi.render import DEFAULT_VIEW, front_view, parse_view
from sgi.tools import launch
from sgi.tools.studies.sweep import resolve_model

#: Seconds the client may run past its --deadline (and the preview's linger) before it is stopped.
CLIENT_TIMEOUT_MARGIN = 120.0
#: Budget of the served model: every command's default (no budget of its own).
DEMO_BPP = DEFAULT_BPP
#: The layers' shares of the budget: the split the server's search finds for Spot
#: at :data:`DEMO_BPP` (least normal-angle error among the progressive splits,
#: layer 1 clipped to DEFAULT_BASE_BYTES: 3,934 of 24,298 bytes; 39 layer encodes,
#: 18 s of a 2-core machine), fixed so a first run codes 3 layers instead.
DEMO_SPLIT = (0.158730159, 0.28042328, 0.560846561)
#: Packets per FEC block: small, so each layer is recovered on its own.
DEMO_BLOCK_PACKETS = 8
#: The client's largest datagram: the grid-only stream (no side information since
#: issue 14) is about 25 kB of layers, 22 datagrams of 1200 bytes, too few for 5 %
#: loss to show; at 400 bytes it is about 90 packets, as the demo's stream was.
DEMO_DATAGRAM = 400
#: Points a side for a refinement's surface distance to the original: at 5000 the
#: p2s RMS is within 3 % of 20000's on Spot's refinements, in a quarter of the time
#: (3.5 s against 12.5 s each on a 2-core machine at a load average of 33).
QUALITY_SAMPLES = 5000
#: Pixel size of the contact sheet's captions.
CAPTION_FONT_SIZE = 18
#: Seconds a child gets for each of SIGINT and SIGTERM when the demo is stopped.
STOP_GRACE_ON_SIGNAL = 2.0
#: The bundled mesh encoded as the demo's server encodes it, shipped as package data.
SHIPPED_MODEL = DEFAULT_MESH.with_suffix(".sgi")
#: What :data:`SHIPPED_MODEL` was encoded from and with (:func:`encode_fingerprint`).
SHIPPED_FINGERPRINT = DEFAULT_MESH.with_name(DEFAULT_MESH.stem + ".sgi.json")
#: Most turntable frames ``--turntable`` takes.
MAX_TURNTABLE_FRAMES = 360
#: What a run of the demo writes in --out, removed before the next run writes.
RUN_FILES = (
    "refine-*.png",
    "refine-*.ply",
    "refine-*.glb",
    "latest.png",
    "progress.jsonl",
    "summary.json",
    "netem.json",
    "contact.png",
    "turntable*.png",
    "logs/*.log",
    "logs/*.stdout",
)


def register(sub) -> None:
    p = sub.add_parser(
        "demo",
        help="server, 5%% lossy proxy and client on loopback, with renders of every refinement",
        description=(
            "Run sgi-server on MESH (default: the bundled Spot), sgi-netem in front of it at "
            "--loss (Gilbert-Elliott, mean burst --burst, seeded) and sgi-client through the "
            "proxy, as processes on 127.0.0.1, with the client's live preview (its URL is "
            "printed first). Leaves the client's refine-NN.png/.ply/.glb, progress.jsonl and "
            "summary.json, the proxy's statistics (netem.json), a contact sheet (contact.png) "
            "and the logs in --out, and prints a summary."
        ),
    )
    p.add_argument("mesh", nargs="?", default=str(DEFAULT_MESH), help="mesh (default: Spot)")
    p.add_argument("--out", default="out/demo", metavar="DIR", help="output (default out/demo)")
    p.add_argument("--loss", type=float, default=0.05, help="proxy loss rate (default 0.05)")
    p.add_argument("--burst", type=float, default=2.0, help="mean loss burst (default 2)")
    p.add_argument(
        "--seed",
        type=int,
        default=6,
        help="proxy seed (default 6: on Spot the measured loss is near the nominal 5 %% and "
        "the three layers arrive apart)",
    )
    p.add_argument(
        "--rate",
        default="64kbit",
        help="server rate per client, e.g. 64kbit, 2Mbit (default 64kbit: about 4 s of the "
        "grid-only stream, so each refinement can be watched)",
    )
    p.add_argument(
        "--bpp",
        type=float,
        default=DEMO_BPP,
        help="budget of the served model, layer bits per top-layer pixel (default "
        f"{DEMO_BPP:g}, every command's: on Spot at the server's 64/64/128 layers three "
        "refinements, each at least twice as close to the original as the one before)",
    )
    p.add_argument(
        "--split",
        type=float,
        nargs=3,
        default=DEMO_SPLIT,
        metavar="SHARE",
        help="the layers' shares of the budget, adding up to 1 (default "
        + " ".join(f"{x:g}" for x in DEMO_SPLIT)
        + ": the split the search finds for Spot, so the first run need not search)",
    )
    p.add_argument(
        "--search-split",
        action="store_true",
        help="let the server search the split of least d_H instead (a slower first run)",
    )
    p.add_argument("--deadline", default="30s", help="client deadline (default 30s)")
    p.add_argument(
        "--preview-port",
        type=int,
        default=0,
        help="port of the client's live preview (default 0: a free one)",
    )
    p.add_argument("--no-preview", action="store_true", help="no live preview")
    p.add_argument(
        "--preview-linger",
        default="5s",
        help="keep the preview up this long after the stream, or until a page has shown the "
        "final frame (default 5s)",
    )
    p.add_argument(
        "--view",
        type=argument_type(parse_view, "view"),
        default=None,
        metavar="AZ,EL",
        help="the renders' camera azimuth and elevation in degrees, as sgi render's (default: "
        "a three-quarter view of the model's front, found from its shape as sgi render does; "
        f"{DEFAULT_VIEW[0]:g},{DEFAULT_VIEW[1]:g} for Spot)",
    )
    p.add_argument(
        "--turntable",
        type=int,
        metavar="N",
        help="also render the final refinement turning once about its up axis: N frames "
        "(turntable-00.png ...) and their animation (turntable.png, an animated PNG)",
    )
    p.add_argument(
        "--no-shipped",
        action="store_true",
        help="encode the bundled Spot as the server does even when the shipped spot.sgi "
        "matches (a cold run as without it)",
    )
    p.add_argument("--json", action="store_true", help="print the result as JSON on stdout")
    p.set_defaults(func=run)


def server_encode_arguments(bpp: float, split, search_split: bool) -> list[str]:
    """The demo's ``sgi-server`` arguments that set how it encodes a mesh."""
    argv = ["--bpp", str(bpp)]
    if not search_split:
        argv += ["--split", *(repr(float(x)) for x in split)]
    return argv


def encode_fingerprint(mesh: Path, server_arguments: list[str]) -> dict:
    """What an encode of ``mesh`` by ``sgi-server`` with ``server_arguments`` depends on.

    The mesh file's SHA-256, the ``sgi encode`` options the server derives
    from those arguments and its encode-cache version (the server's own
    functions, so a change there shows here), the .sgi format version the
    encoder writes for a grid-only model, and the package version.
    """
    from sgi import __version__
    from sgi.codec.container import COMPACT_VERSION
    from sgi.server import cli as server_cli

    parsed = server_cli.build_parser().parse_args(["--models", ".", *server_arguments])
    return {
        "mesh_sha256": hashlib.sha256(mesh.read_bytes()).hexdigest(),
        "encode_options": server_cli._encode_options(parsed),
        "cache_version": server_cli.CACHE_VERSION,
        "format_version": COMPACT_VERSION,
        "sgi_version": __version__,
    }


def shipped_model(mesh: Path, server_arguments: list[str]) -> tuple[Path | None, str]:
    """The shipped .sgi of ``mesh`` if it is what the server would encode now, and why not.

    ``(path, "")`` when :data:`SHIPPED_FINGERPRINT` equals
    :func:`encode_fingerprint` of ``mesh`` and the file's hash is the one
    recorded; ``(None, reason)`` otherwise, the reason one line (empty for a
    mesh other than the bundled one: nothing is shipped for it).
    """
    if not mesh.is_file() or not DEFAULT_MESH.is_file():
        return None, ""
    if mesh.read_bytes() != DEFAULT_MESH.read_bytes():
        return None, ""
    try:
        recorded = json.loads(SHIPPED_FINGERPRINT.read_text())
        data = SHIPPED_MODEL.read_bytes()
    except (OSError, ValueError) as exc:
        return None, f"no usable shipped {SHIPPED_MODEL.name} ({exc})"
    now = encode_fingerprint(mesh, server_arguments)
    differ = [key for key in now if recorded.get(key) != now[key]]
    if differ:
        key = differ[0]
        return None, (
            f"the shipped {SHIPPED_MODEL.name} is stale: its {key} is {recorded.get(key)!r}, "
            f"the server's now {now[key]!r}"
        )
    if hashlib.sha256(data).hexdigest() != recorded.get("sgi_sha256"):
        return None, f"the shipped {SHIPPED_MODEL.name} does not match its recorded SHA-256"
    return SHIPPED_MODEL, ""


def refresh_shipped_model() -> dict:
    """Encode the bundled mesh as the demo's server would; rewrite the shipped .sgi and fingerprint.

    The encode runs in this process, as ``sgi encode`` with the server's
    options (it reuses the eigenpair cache).  Returns the new fingerprint.
    """
    import tempfile

    from sgi.tools.cli import main as sgi_main

    arguments = server_encode_arguments(DEMO_BPP, DEMO_SPLIT, search_split=False)
    fingerprint = encode_fingerprint(DEFAULT_MESH, arguments)
    with tempfile.TemporaryDirectory() as scratch:
        encoded = Path(scratch) / SHIPPED_MODEL.name
        argv = ["encode", str(DEFAULT_MESH), "-o", str(encoded), *fingerprint["encode_options"]]
        if sgi_main(argv) != 0:
            raise SGIError(f"sgi {' '.join(argv)} failed")
        data = encoded.read_bytes()
    fingerprint["sgi_sha256"] = hashlib.sha256(data).hexdigest()
    write_atomic(SHIPPED_MODEL, data)
    write_atomic(SHIPPED_FINGERPRINT, (json.dumps(fingerprint, indent=1) + "\n").encode())
    return fingerprint


def _free_preview_port(port: int) -> int:
    """``port``, or a free one for 0, checked bindable on 127.0.0.1 before anything starts."""
    if not 0 <= port <= 65535:
        raise SGIError(f"--preview-port must be 0..65535, got {port}")
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        try:
            probe.bind(("127.0.0.1", port))
        except OSError as exc:
            raise SGIError(
                f"--preview-port {port}: cannot listen on 127.0.0.1:{port}: {exc.strerror}"
            ) from None
        return probe.getsockname()[1]


def clear_run_files(out: Path) -> None:
    """Remove what an earlier run wrote in ``out`` (and only that)."""
    for pattern in RUN_FILES:
        for path in out.glob(pattern):
            path.unlink(missing_ok=True)


class _Stopped(Exception):
    """SIGTERM arrived: unwind, stopping every child on the way."""


def _on_sigterm(signum, frame):
    raise _Stopped


def run(args):
    if not 0.0 <= args.loss < 1.0:
        raise SGIError(f"--loss must be in [0, 1), got {args.loss}")
    if not args.bpp > 0:
        raise SGIError(f"--bpp must be positive, got {args.bpp}")
    if args.burst < 1.0:
        raise SGIError(f"--burst must be >= 1, got {args.burst}")
    if min(args.split) < 0 or args.split[0] <= 0 or abs(sum(args.split) - 1.0) > 1e-6:
        raise SGIError(
            f"--split needs 3 shares >= 0 adding up to 1, the first > 0; got "
            f"{' '.join(f'{x:g}' for x in args.split)}"
        )
    if args.turntable is not None and not 1 <= args.turntable <= MAX_TURNTABLE_FRAMES:
        raise SGIError(
            f"--turntable must be 1..{MAX_TURNTABLE_FRAMES} frames, not {args.turntable}"
        )
    deadline = parse_duration(args.deadline)
    linger = parse_duration(args.preview_linger)
    parse_rate(args.rate)  # the server would refuse it only after its encode
    mesh = resolve_model(args.mesh)
    out = check_output_dir(args.out)
    port = None if args.no_preview else _free_preview_port(args.preview_port)
    out.mkdir(parents=True, exist_ok=True)
    clear_run_files(out)
    logs = out / "logs"
    logs.mkdir(exist_ok=True)
    models = out / "models"
    previous = signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        return _run(args, mesh, out, logs, models, port, deadline, linger)
    except _Stopped:
        print("sgi demo: stopped (SIGTERM); every child ended", file=sys.stderr)
        raise SystemExit(143) from None
    finally:
        signal.signal(signal.SIGTERM, previous)


def _say(text: str, args) -> None:
    """A line of the summary: stdout, or stderr when stdout carries --json."""
    print(text, file=sys.stderr if args.json else sys.stdout, flush=True)


def demo_view(mesh: Path) -> tuple[float, float]:
    """The renders' view when ``--view`` is not given: a three-quarter view of the mesh's front.

    :func:`sgi.render.front_view` of the mesh; for the bundled Spot that is
    :data:`~sgi.render.DEFAULT_VIEW` (tests/test_render.py checks it), which
    the demo takes without measuring again.
    """
    if mesh.resolve() == DEFAULT_MESH.resolve():
        return DEFAULT_VIEW
    loaded = load_mesh(mesh)
    return front_view(loaded.vertices, loaded.faces)


def _run(args, mesh, out, logs, models, port, deadline, linger):
    import shutil

    shutil.rmtree(models, ignore_errors=True)
    models.mkdir()
    encode_arguments = server_encode_arguments(args.bpp, args.split, args.search_split)
    shipped, why_not = (None, "") if args.no_shipped else shipped_model(mesh, encode_arguments)
    if shipped is not None:
        # The file's stem is the model's name: the client asks for the mesh's.
        shutil.copy(shipped, models / f"{mesh.stem}.sgi")
        served = (
            f"the shipped {shipped.name} (encoded as the server would encode {mesh.name} now, "
            f"at {args.bpp:g} bpp: no eigen-solve)"
        )
    else:
        shutil.copy(mesh, models / mesh.name)
        if why_not:
            print(f"demo: {why_not}; the server encodes {mesh.name}", file=sys.stderr)
        served = f"{mesh.name} (encodes it first, at {args.bpp:g} bpp)"
    services: list[launch.Service] = []
    grace = None
    try:
        print(
            f"demo: starting sgi-server on {served}, in FEC blocks of {DEMO_BLOCK_PACKETS} "
            "packets, so its layers arrive and refine the model one by one",
            file=sys.stderr,
        )
        server_argv = launch.python_module("sgi.server.cli") + ["--models", str(models)]
        server_argv += ["--port", "0", "--rate", args.rate, *encode_arguments]
        server_argv += ["--block-packets", str(DEMO_BLOCK_PACKETS)]
        server = launch.Service("server", server_argv, logs, launch.SERVER_START_TIMEOUT)
        services.append(server)
        netem_argv = launch.python_module("sgi.netem.cli") + ["--listen", "127.0.0.1:0"]
        netem_argv += ["--upstream", server.first["listening"], "--seed", str(args.seed)]
        if args.loss > 0:
            netem_argv += ["--loss", str(args.loss), "--burst", str(args.burst)]
        netem = launch.Service("netem", netem_argv, logs, launch.SERVICE_START_TIMEOUT)
        services.append(netem)
        print(
            f"demo: sgi-netem {netem.first['listen']} -> {server.first['listening']} at "
            f"{args.loss:.0%} loss, burst {args.burst:g}, seed {args.seed}; running sgi-client",
            file=sys.stderr,
        )
        client_argv = launch.python_module("sgi.client.cli") + ["--server", netem.first["listen"]]
        client_argv += ["--model", mesh.stem, "--out", str(out), "--deadline", args.deadline]
        client_argv += ["--datagram", str(DEMO_DATAGRAM)]
        if args.view is None:  # once the server has read the mesh (it reports a bad one)
            args.view = demo_view(mesh)
        client_argv += [f"--view={args.view[0]!r},{args.view[1]!r}"]  # = : an azimuth may be < 0
        if port is not None:
            client_argv += ["--preview-port", str(port), "--preview-linger", args.preview_linger]
            _say(f"preview: http://127.0.0.1:{port}/ (open it now: the stream starts)", args)
        client_log = logs / "client.log"
        client_timeout = deadline + linger + CLIENT_TIMEOUT_MARGIN
        client = launch.run(launch.Command(client_argv, client_log, client_timeout))
        netem.stop()
        final = next((x for x in reversed(netem.lines) if isinstance(x, dict)), {})
        (out / "netem.json").write_text(json.dumps(final, indent=1) + "\n")
    except (_Stopped, KeyboardInterrupt):
        grace = STOP_GRACE_ON_SIGNAL
        raise
    finally:
        for service in services:
            service.stop(grace)
        shutil.rmtree(models, ignore_errors=True)
    if client.timed_out:
        raise SGIError(f"the client did not end within {client_timeout:g} s; see {client_log}")
    if client.returncode != 0 or not (out / "summary.json").is_file():
        raise SGIError(f"the client failed (exit {client.returncode}): {_last_error(client_log)}")
    summary = json.loads((out / "summary.json").read_text())
    records = [json.loads(line) for line in (out / "progress.jsonl").read_text().splitlines()]
    renders = [r["png"] for r in records if r.get("png")]
    datagram = _mean_datagram_bytes(logs / "server.log")
    original = load_mesh(mesh)
    for record in records:
        record["quality"] = (
            refinement_quality(original, out / record["ply"]) if record.get("ply") else {}
        )
        record["bytes"] = _bytes_received(record, datagram)
    contact = write_contact_sheet(out, records)
    turntable = None
    if args.turntable is not None and records and records[-1].get("ply"):
        turntable = write_final_turntable(out, out / records[-1]["ply"], args.turntable, args.view)
    if not args.json:
        _print_summary(summary, records, final, out, contact, args, turntable)
    return {
        "out": str(out.resolve()),
        "renders": renders,
        "contact_sheet": contact,
        "turntable": turntable,
        "shipped_model": shipped is not None,
        "preview": None if port is None else f"http://127.0.0.1:{port}/",
        "refinements": [
            {
                "index": r["index"],
                "seconds": r["seconds"],
                "layers_complete": r["layers_complete"],
                "layers_total": r["layers_total"],
                "packets_received": r["packets_received"],
                "bytes": r["bytes"],
                "quality": r["quality"],
            }
            for r in records
        ],
        "summary": summary,
        "netem": final,
    }


def write_final_turntable(
    out: Path, mesh_file: Path, count: int, view: tuple[float, float] = DEFAULT_VIEW
) -> dict:
    """The final refinement's mesh turning: ``turntable-NN.png`` and ``turntable.png``.

    As ``sgi render --turntable`` (the client's picture size; from ``view``'s
    azimuth round, at its elevation); ``{"animation": name, "frames": [name,
    ...]}``, names in ``out``.
    """
    from PIL import Image

    from sgi.codec.mesh import read_mesh_arrays
    from sgi.render import render_turntable
    from sgi.tools.render import write_turntable

    vertices, faces = read_mesh_arrays(mesh_file)
    size = (640, 480)
    with contextlib.suppress(OSError), Image.open(mesh_file.with_suffix(".png")) as shot:
        size = shot.size
    frames = render_turntable(vertices, faces, count, size, *view)
    written = write_turntable(frames, out / "turntable.png")
    return {
        "animation": Path(written["animation"]).name,
        "frames": [Path(f).name for f in written["frames"]],
    }


def refinement_quality(original, path: Path) -> dict:
    """How near a refinement's mesh (a file in the input's units) is to ``original``.

    Both in the original's unit cube.  With the original's connectivity (a
    decode that rebuilt every input vertex): ``d_r``, ``d_H`` and
    ``curvature_db`` = 10 log10(1/d_H), the paper's figure; with any other (a
    grid mesh) the surface distance both ways, ``p2s_rms`` and ``hausdorff``
    (:data:`QUALITY_SAMPLES` points a side, seed 0; the Hausdorff distance
    a sampled lower bound).  Empty if the file cannot be read.
    """
    import numpy as np

    from sgi.codec.mesh import read_mesh_arrays
    from sgi.codec.metrics import compare, surface_distance

    try:
        vertices, faces = read_mesh_arrays(path)
    except SGIError:
        return {}
    unit = original.normalization.to_unit(vertices)
    if len(vertices) == original.n_vertices and np.array_equal(faces, original.faces):
        figures = compare(original.unit_vertices, unit, faces)
        return {k: figures[k] for k in ("d_r", "d_H", "curvature_db")}
    d = surface_distance(
        original.unit_vertices,
        original.faces,
        unit,
        faces,
        np.random.default_rng(0),
        QUALITY_SAMPLES,
    )
    return {"p2s_rms": d["p2s_rms"], "hausdorff": d["hausdorff"]}


def quality_label(quality: dict) -> str:
    """``d_H 26.2 dB`` (10 log10(1/d_H)) or ``p2s 1.2e-03`` (unit cube), or ``""``."""
    if "curvature_db" in quality:
        return f"d_H {quality['curvature_db']:.1f} dB"
    if "p2s_rms" in quality:
        return f"p2s {quality['p2s_rms']:.1e}"
    return ""


def _mean_datagram_bytes(server_log: Path) -> float | None:
    """Bytes per datagram the server sent its session (its log's JSON line), or None."""
    with contextlib.suppress(OSError):
        for line in reversed(server_log.read_text(errors="replace").splitlines()):
            with contextlib.suppress(ValueError):
                record = json.loads(line)
                if isinstance(record, dict) and record.get("packets_sent"):
                    return record["bytes_sent"] / record["packets_sent"]
    return None


def _bytes_received(record: dict, datagram: float | None) -> dict:
    """Bytes received by a refinement: the client's count if it has one, else an estimate.

    ``{"bytes": N, "exact": bool}``; the estimate is its packets at the server's
    mean datagram size, or ``{}`` without either.
    """
    if isinstance(record.get("bytes_received"), int):
        return {"bytes": record["bytes_received"], "exact": True}
    if datagram is None:
        return {}
    return {"bytes": round(record["packets_received"] * datagram), "exact": False}


def _bytes_label(received: dict) -> str:
    if not received:
        return ""
    return f"{'' if received['exact'] else '~'}{received['bytes'] / 1000:.1f} kB"


def _last_error(log: Path) -> str:
    """The child's own one-line error (its last line), and where the rest is."""
    with contextlib.suppress(OSError):
        lines = [line for line in log.read_text(errors="replace").splitlines() if line.strip()]
        if lines:
            return f"{lines[-1].strip()} (see {log})"
    return f"see {log}"


def _print_summary(summary, records, netem, out, contact, args, turntable=None) -> None:
    down = netem.get("to_client", {})
    sent = summary["packets_received"] + summary["packets_lost"]
    _say(
        f"demo: {summary['model']} through {args.loss:.0%} Gilbert-Elliott loss (burst "
        f"{args.burst:g}, seed {args.seed}) at {args.rate}",
        args,
    )
    _say(
        f"  packets   {sent} sent, {summary['packets_lost']} lost, "
        f"{summary['packets_recovered']} recovered by FEC; the proxy dropped "
        f"{down.get('lost', 0)} of {down.get('packets', 0)} "
        f"({down.get('loss_rate', 0.0):.1%})",
        args,
    )
    for r in records:
        concealed = f", {r['slices_concealed']} slices concealed" if r["slices_concealed"] else ""
        figures = ", ".join(
            x for x in (_bytes_label(r.get("bytes", {})), quality_label(r.get("quality", {}))) if x
        )
        _say(
            f"  refinement {r['index']}: {r['layers_complete']}/{r['layers_total']} layers at "
            f"{r['seconds']:.2f} s, {r['packets_received']} packets"
            f"{', ' + figures if figures else ''}{concealed}{' (final)' if r['final'] else ''}"
            f"  {r['png']}",
            args,
        )
    spin = f"{turntable['animation']} ({len(turntable['frames'])} frames), " if turntable else ""
    _say(
        f"  files     {out.resolve()}: {contact or 'no contact sheet'}, {spin}"
        "refine-NN.png/.ply/.glb, progress.jsonl, summary.json, netem.json, logs/",
        args,
    )


def contact_captions(record: dict) -> tuple[str, str]:
    """The two caption lines of a refinement on the contact sheet."""
    first = (
        f"refinement {record['index']}: {record['layers_complete']}/{record['layers_total']} "
        f"layers at {record['seconds']:.2f} s"
    )
    second = ", ".join(
        x
        for x in (
            f"{record['packets_received']} packets",
            _bytes_label(record.get("bytes", {})),
            quality_label(record.get("quality", {})),
            f"{record['slices_concealed']} slices concealed"
            if record.get("slices_concealed")
            else "",
        )
        if x
    )
    return first, second


def write_contact_sheet(out: Path, records: list[dict]) -> str | None:
    """All refinements side by side, each captioned, as ``out/contact.png``; its name.

    Each caption says the refinement's layers and time, its packets (and bytes,
    and quality, when the records have them: see :func:`refinement_quality`).
    """
    from PIL import Image, ImageDraw, ImageFont

    from sgi.codec.png import encode_png

    shots = [(r, out / r["png"]) for r in records if r.get("png") and (out / r["png"]).is_file()]
    if not shots:
        return None
    images = [Image.open(path).convert("RGB") for _, path in shots]
    width, height = max(i.width for i in images), max(i.height for i in images)
    font = ImageFont.load_default(size=CAPTION_FONT_SIZE)
    caption = 3 * CAPTION_FONT_SIZE
    sheet = Image.new("RGB", (width * len(images), height + caption), "white")
    draw = ImageDraw.Draw(sheet)
    for k, ((record, _), image) in enumerate(zip(shots, images, strict=True)):
        sheet.paste(image, (k * width, caption))
        for line, text in enumerate(contact_captions(record)):
            draw.text(
                (k * width + 10, 6 + line * (CAPTION_FONT_SIZE + 4)),
                text,
                fill=(0, 0, 0),
                font=font,
            )
        if k:
            draw.line([(k * width, 0), (k * width, height + caption)], fill=(200, 200, 200))
    import numpy as np

    write_atomic(out / "contact.png", encode_png(np.asarray(sheet)))
    return "contact.png"


def main(argv: list[str] | None = None) -> int:
    """``python -m sgi.tools.studies.demo --refresh``: rewrite the shipped model and fingerprint."""
    parser = argparse.ArgumentParser(
        prog="python -m sgi.tools.studies.demo",
        description=f"Maintenance of the demo's shipped {SHIPPED_MODEL.name}.",
    )
    parser.add_argument(
        "--refresh",
        action="store_true",
        help=f"encode {DEFAULT_MESH.name} as the demo's server would and rewrite "
        f"{SHIPPED_MODEL} and {SHIPPED_FINGERPRINT.name}",
    )
    parser.add_argument(
        "--check",
        action="store_true",
        help="say whether the shipped model matches what the server would use now (exit 1 if not)",
    )
    args = parser.parse_args(argv)
    if args.refresh:
        try:
            fingerprint = refresh_shipped_model()
        except SGIError as exc:
            print(f"demo --refresh: error: {exc}", file=sys.stderr)
            return 2
        print(json.dumps(fingerprint, indent=1))
        return 0
    if args.check:
        arguments = server_encode_arguments(DEMO_BPP, DEMO_SPLIT, search_split=False)
        path, why_not = shipped_model(DEFAULT_MESH, arguments)
        print(f"{SHIPPED_MODEL}: {'current' if path else why_not}")
        return 0 if path else 1
    parser.error("give --refresh or --check")
    return 2


if __name__ == "__main__":
    sys.exit(main())
