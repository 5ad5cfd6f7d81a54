"""``sgi-server``: stream every model in a directory over UDP to many clients at once."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import hashlib
import json
import os
import signal
import socket
import sys
from pathlib import Path

from sgi import __version__
from sgi.codec.constants import DEFAULT_BASE_BYTES, DEFAULT_BPP
from sgi.errors import SGIError
from sgi.files import MESH_SUFFIXES, cache_dir
from sgi.parent_death import die_with_parent
from sgi.quantities import argument_type, number_in, parse_rate, parse_scheduler
from sgi.transport.wire import DEFAULT_MAX_DATAGRAM, MAX_MODEL_NAME, MAX_UDP_PAYLOAD

# The codec and the sessions (numpy, scipy, OpenJPEG) are imported when serving
# starts, so --help and argument errors answer at once.

#: Version of the on-disk encode and block caches; bump when the encode options change
#: meaning or the blocks' layout changes.  2: the normal objective is the corresponding-
#: face estimate (eee9399), and blocks follow layers with their parity deferred (ee6e6b5).
#: 3: layer ranges and the mesh's centre and scale rounded to float32 at encode, manifest
#: version 4 and wire protocol 2 (issue 14).
CACHE_VERSION = 3
#: Characters of a model's name kept in its cache files' names (the digest keeps them apart).
CACHE_NAME_CHARS = 64
#: Seconds an encode child has to end after SIGTERM before it is killed.
CHILD_TERM_TIMEOUT = 2.0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="sgi-server",
        description=(
            "Stream spectral geometry images over UDP. At start every mesh ("
            + ", ".join(MESH_SUFFIXES)
            + ") in --models is encoded as an SGI (the layers, their JPEG 2000 codestreams; "
            "cached on disk by content and options), and every .sgi there is loaded as it is; "
            "the first FEC blocks are protected for the assumed channel. Then each client is "
            "validated by a stateless cookie (answers to unvalidated addresses stay within 3x "
            "what they sent), gets the manifest and then its blocks, paced at --rate by its own "
            "token bucket; its receiver reports set the protection of the blocks still to send "
            "and which units to repair. One JSON line per closed session on stderr. SIGINT or "
            "SIGTERM closes every session and exits. A model that cannot be served is reported "
            "in one line and skipped; with none left, or when the address cannot be bound, the "
            "server exits with status 2."
        ),
    )
    p.add_argument("--version", action="version", version=f"sgi-server {__version__}")
    p.add_argument("--models", required=True, metavar="DIR", help="directory of meshes / .sgi")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    p.add_argument(
        "--port",
        type=argument_type(number_in(int, 0, 65535), "port"),
        default=9000,
        help="UDP port (default 9000; 0 picks a free one, printed on stdout)",
    )
    p.add_argument(
        "--rate",
        type=argument_type(parse_rate, "rate"),
        default=2e6,
        help="send rate per client in bits per second, tc units (default 2Mbit)",
    )
    p.add_argument(
        "--bpp",
        type=float,
        default=DEFAULT_BPP,
        help="budget of meshes encoded at start, layer bits per top-layer pixel (default "
        f"{DEFAULT_BPP:g}, every command's: three refinements, each visibly better)",
    )
    p.add_argument(
        "--res",
        nargs=3,
        default=["64", "64", "128"],
        metavar="N",
        help="layer resolutions of meshes encoded at start (default 64 64 128)",
    )
    p.add_argument(
        "--tile-size",
        type=argument_type(number_in(int, 16, 4096), "tile size"),
        default=32,
        help="JPEG 2000 tile (GOM slice) side for meshes encoded at start (default 32)",
    )
    p.add_argument(
        "--split",
        type=float,
        nargs=3,
        metavar="SHARE",
        help="fix the layers' shares of the budget for meshes encoded at start "
        "(default: the split of least normal-angle error among those where every layer "
        "refines the one below, sgi encode --objective normal --progressive)",
    )
    p.add_argument(
        "--base-bytes",
        type=argument_type(number_in(int, 64, 1 << 24), "base layer cap"),
        default=DEFAULT_BASE_BYTES,
        metavar="N",
        help="the most bytes of layer 1 for meshes encoded at start: the first preview waits "
        f"for all of it (default {DEFAULT_BASE_BYTES}; sgi encode --base-bytes)",
    )
    p.add_argument(
        "--datagram",
        type=argument_type(number_in(int, 256, MAX_UDP_PAYLOAD), "datagram size"),
        default=DEFAULT_MAX_DATAGRAM,
        help=f"largest datagram sent, bytes (default {DEFAULT_MAX_DATAGRAM})",
    )
    p.add_argument(
        "--block-packets",
        type=argument_type(number_in(int, 2, 255), "block packets"),
        default=32,
        help="packets per FEC block (default 32)",
    )
    p.add_argument(
        "--assume-loss",
        type=argument_type(number_in(float, 0.0, 0.5), "loss"),
        default=0.05,
        help="loss rate assumed until a client reports (default 0.05)",
    )
    p.add_argument(
        "--assume-burst",
        type=argument_type(number_in(float, 1.0, 16.0), "burst"),
        default=2.0,
        help="mean burst length assumed until a client reports (default 2)",
    )
    p.add_argument(
        "--no-adapt",
        action="store_true",
        help="keep the assumed channel for the whole stream (the non-adaptive baseline)",
    )
    p.add_argument("--eep", action="store_true", help="equal instead of unequal protection")
    p.add_argument(
        "--no-repair",
        action="store_true",
        help="forward only: send each FEC block once, with the protection the allocator "
        "chose, and no repair rounds (a client may ask for this itself); what the FEC "
        "does not recover stays lost",
    )
    p.add_argument(
        "--repair",
        action="store_true",
        help="repair meshes encoded at start first (merge duplicate vertices, drop degenerate "
        "faces, fill small holes: sgi encode --repair); STL files always need it",
    )
    p.add_argument(
        "--max-sessions",
        type=argument_type(number_in(int, 1, 100000), "sessions"),
        default=256,
        help="concurrent sessions at most (default 256; more get a busy error)",
    )
    p.add_argument(
        "--workers",
        type=argument_type(number_in(int, 1, 64), "workers"),
        default=1,
        help="server processes sharing the port (SO_REUSEPORT) and one cookie key, so an "
        "address validated by one is valid at all; the kernel keeps each client on one; "
        "the session limits are shared out between them (default 1)",
    )
    catalog = p.add_mutually_exclusive_group()
    catalog.add_argument(
        "--encode-workers",
        type=argument_type(number_in(int, 1, 256), "encode workers"),
        metavar="N",
        help="encode the meshes not cached yet as tasks on a local Dask cluster of N worker "
        "processes (one thread each), serving each model as soon as its encode is done "
        "(listening once the first is servable) instead of one child after another before "
        "serving; needs the catalog extra (pip install 'sgi-stream[catalog]')",
    )
    catalog.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="as --encode-workers, on the Dask cluster of this scheduler (tcp://HOST:PORT); "
        "its workers need sgi-stream installed",
    )
    # A worker of --workers: bind with SO_REUSEPORT, the cookie key from the environment.
    p.add_argument("--reuse-port", action="store_true", help=argparse.SUPPRESS)
    p.add_argument(
        "--max-sessions-per-host",
        type=argument_type(number_in(int, 1, 100000), "sessions"),
        default=4,
        help="concurrent sessions from one host at most (an IPv4 address, an IPv6 /64; default 4)",
    )
    p.add_argument(
        "--block-cache-mb",
        type=argument_type(number_in(int, 1, 65536), "MiB"),
        default=64,
        help="protected blocks kept, every model and datagram size together, in MiB "
        "(default 64; per process with --workers)",
    )
    p.add_argument(
        "--cache-dir",
        type=Path,
        default=cache_dir("encodes"),
        help="encode cache (default: $SGI_CACHE_DIR/encodes, else $XDG_CACHE_HOME/sgi/encodes)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    return p


def _check(args) -> None:
    models = Path(args.models)
    if not models.is_dir():
        raise SGIError(f"--models {args.models}: not a directory")
    if not (args.bpp > 0 and args.bpp < 64):
        raise SGIError(f"--bpp must be in (0, 64), not {args.bpp}")
    for r in args.res:
        if not r.isdigit() or not 16 <= int(r) <= 4096:
            raise SGIError(f"--res: {r} is not a side of 16..4096 pixels")
    try:
        files = model_files(models)
    except OSError as exc:
        raise SGIError(f"--models {args.models}: {exc.strerror or exc}") from None
    if not files:
        raise SGIError(f"--models {args.models}: no .sgi or mesh files")
    if args.scheduler is not None:
        parse_scheduler(args.scheduler)


def printable(text: str) -> str:
    """``text`` with every character a terminal would act on escaped (newlines, ESC, bidi).

    File names go into progress lines through it: a name cannot start a line
    of its own or rewrite one.
    """
    return "".join(
        c if c.isprintable() else c.encode("unicode_escape", "backslashreplace").decode("ascii")
        for c in text
    )


def model_files(directory: Path) -> list[Path]:
    suffixes = {*MESH_SUFFIXES, ".sgi"}
    return sorted(p for p in directory.iterdir() if p.is_file() and p.suffix.lower() in suffixes)


def _encode_options(args) -> list[str]:
    options = ["--res", *args.res, "--bpp", str(args.bpp), "--tile-size", str(args.tile_size)]
    # Grid-only (sgi encode's default, issue 14): the stream is the layers alone.
    # --bpp stays the layers' bits per top-layer pixel, as this server documents it.
    options += ["--budget-scope", "layers"]
    # The stream's split: three refinements, each better in the normal-angle measure.
    options += ["--objective", "normal", "--progressive"]
    options += ["--base-bytes", str(args.base_bytes)]
    if args.split is not None:
        options += ["--split", *map(str, args.split)]
    if getattr(args, "repair", False):
        options.append("--repair")
    return options


def _cache_name(stem: str) -> str:
    """A model's name as the start of its cache files' names: short, and safe on any disk."""
    kept = "".join(c if c.isalnum() or c in "-_." else "_" for c in stem[:CACHE_NAME_CHARS])
    return kept or "model"


def encode_cache_path(path: Path, args) -> tuple[Path, str]:
    """``(file, key)``: where the encode of the mesh at ``path`` with this server's options is
    cached, keyed by the mesh's content and the options."""
    digest = hashlib.sha256(path.read_bytes())
    digest.update(json.dumps([CACHE_VERSION, _encode_options(args)]).encode())
    key = digest.hexdigest()[:16]
    return args.cache_dir / f"{_cache_name(path.stem)}-{key}.sgi", key


async def end_process_group(proc: asyncio.subprocess.Process) -> None:
    """End a child started in its own session, with everything it started: SIGTERM, then SIGKILL.

    Waits for the child (reaped, never left to PID 1).
    """
    if proc.returncode is None:
        for sig, wait in ((signal.SIGTERM, CHILD_TERM_TIMEOUT), (signal.SIGKILL, None)):
            try:
                os.killpg(proc.pid, sig)
            except ProcessLookupError:
                break
            try:
                await asyncio.wait_for(proc.wait(), wait)
                break
            except TimeoutError:
                continue
    await proc.wait()


async def encode_mesh(path: Path, args, log) -> Path:
    """The mesh's .sgi from the cache, or encoded by ``sgi encode`` in a child process.

    The child runs in a process group of its own, owned by this call: if the
    call is cancelled (the server is stopped) or fails, the group is ended
    and the child reaped.  It reads the mesh through a link with a plain name
    (its messages never carry the file's own name) and its stderr is passed
    on escaped; a failure raises :class:`SGIError` with its last line.
    """
    options = _encode_options(args)
    out, key = encode_cache_path(path, args)
    shown = printable(path.name)
    if out.exists():
        log(f"{shown}: cached encode {printable(str(out))}")
        return out
    args.cache_dir.mkdir(parents=True, exist_ok=True)
    link = args.cache_dir / f"input-{key}-{os.getpid()}{path.suffix.lower()}"
    link.unlink(missing_ok=True)
    link.symlink_to(path.resolve())
    log(f"{shown}: encoding ({' '.join(options)})")
    try:
        proc = await asyncio.create_subprocess_exec(
            sys.executable,
            "-m",
            "sgi.tools.cli",
            "encode",
            str(link),
            "-o",
            str(out),
            *options,
            stdin=asyncio.subprocess.DEVNULL,
            stdout=asyncio.subprocess.DEVNULL,
            stderr=asyncio.subprocess.PIPE,
            preexec_fn=die_with_parent(),  # no encode left running after a kill -9
            start_new_session=True,
        )
        try:
            last = ""
            async for raw in proc.stderr:
                line = printable(raw.decode("utf-8", "replace").rstrip("\r\n"))
                if line.strip():
                    last = line
                    log(f"  {line}")
            status = await proc.wait()
        finally:
            await end_process_group(proc)
    finally:
        link.unlink(missing_ok=True)
    if status != 0:
        reason = last.removeprefix("sgi: error: ").removeprefix("sgi encode: error: ")
        raise SGIError(f"sgi encode failed (status {status}): {reason or 'no message'}")
    return out


def _model_name(path: Path) -> str:
    """The name a model is requested by (its file's stem), checked against the protocol."""
    name = path.stem
    try:
        size = len(name.encode("utf-8"))
    except UnicodeEncodeError:
        raise SGIError("the name is not valid UTF-8") from None
    if size > MAX_MODEL_NAME:
        raise SGIError(f"the name has {size} bytes, more than a request carries ({MAX_MODEL_NAME})")
    return name


def _skip_reason(exc: BaseException) -> str:
    return printable(str(exc) if isinstance(exc, SGIError) else f"{type(exc).__name__}: {exc}")


async def load_models(args, config, log, warn=None, deferred: list | None = None) -> dict:
    """Every servable model in ``--models``, cut into units; first-pass blocks precomputed.

    A model that cannot be served (a mesh the encoder refuses, a damaged
    .sgi, a file that cannot be read, a name the protocol cannot carry or one
    already taken) is reported to ``warn`` in one line and skipped.  Raises
    :class:`SGIError` when none is left.  With a ``deferred`` list, a mesh
    whose encode is not cached is not encoded here: its ``(path, name)`` is
    appended there (for :func:`encode_on_dask`), and no model at all is not
    an error while some are deferred.
    """
    warn = warn or log
    files = model_files(Path(args.models))
    models: dict = {}
    for i, path in enumerate(files, 1):
        shown = printable(path.name)
        log(f"model {i}/{len(files)}: {shown}")
        try:
            name = _model_name(path)
            if name in models or any(name == n for _, n in deferred or ()):
                raise SGIError(f"another model is named {printable(name)!r}")
            if (
                deferred is not None
                and path.suffix.lower() != ".sgi"
                and not encode_cache_path(path, args)[0].exists()
            ):
                deferred.append((path, name))
                continue
            models[name] = await load_model(path, name, args, config, log)
        except (SGIError, OSError, ValueError) as exc:
            warn(f"sgi-server: skipped {shown}: {_skip_reason(exc)}")
    if not models and not deferred:
        raise SGIError(f"--models {printable(str(args.models))}: no model could be served")
    return models


# --------------------------------------------------------------------------- the encodes on Dask

#: Seconds to connect to a --scheduler, and to close the Dask client and cluster.
DASK_TIMEOUT = 30.0


def dask_mode(args) -> bool:
    """Whether the meshes not cached are encoded on Dask (--encode-workers or --scheduler)."""
    return args.encode_workers is not None or args.scheduler is not None


def _die_with_parent() -> None:
    """In an encode child on a Dask worker: SIGKILL when the worker dies (Linux prctl)."""
    import ctypes

    PR_SET_PDEATHSIG = 1
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)


def encode_task(suffix: str, data: bytes, options: list[str]) -> dict:
    """On a Dask worker: ``sgi encode`` of one mesh, given as its bytes, in a child process.

    The same child, options and file as this server's own encode (the mesh
    under a plain name, so no message carries its file's name), in the
    worker's scratch folder; the child dies with the worker (a closed cluster
    leaves no encode behind).  Returns ``{"status": "ok", "data": bytes,
    "seconds": float}`` or ``{"status": "error", "message": str}``.
    """
    import subprocess
    import tempfile
    import time

    try:
        from distributed import get_worker

        scratch = get_worker().local_directory
    except (ImportError, ValueError):  # outside a worker (the tests)
        scratch = None
    start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="sgi-server-encode-", dir=scratch) as tmp:
        mesh = Path(tmp) / f"input{suffix}"
        mesh.write_bytes(data)
        out = Path(tmp) / "model.sgi"
        argv = [sys.executable, "-m", "sgi.tools.cli", "encode", str(mesh), "-o", str(out)]
        proc = subprocess.run(
            [*argv, *options, "--quiet"],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            preexec_fn=_die_with_parent,
            check=False,
        )
        if proc.returncode != 0:
            lines = [ln for ln in proc.stderr.decode("utf-8", "replace").splitlines() if ln.strip()]
            last = lines[-1] if lines else ""
            reason = last.removeprefix("sgi: error: ").removeprefix("sgi encode: error: ")
            return {
                "status": "error",
                "message": f"sgi encode failed (status {proc.returncode}): "
                f"{reason or 'no message'}",
            }
        return {"status": "ok", "data": out.read_bytes(), "seconds": time.perf_counter() - start}


async def _dask_client(args, count: int, log):
    """``(cluster or None, client)``, asynchronous: a LocalCluster of --encode-workers
    processes, or the cluster of --scheduler."""
    import logging

    try:
        from distributed import Client, LocalCluster
    except ImportError:
        raise SGIError(
            "--encode-workers / --scheduler need Dask (pip install 'sgi-stream[catalog]')"
        ) from None
    if args.scheduler is not None:
        try:
            client = await Client(args.scheduler, asynchronous=True, timeout=DASK_TIMEOUT)
        except (OSError, TimeoutError) as exc:
            raise SGIError(f"--scheduler {printable(args.scheduler)}: {exc}") from None
        log(f"dask: {count} meshes to encode on {printable(args.scheduler)}")
        return None, client
    cluster = await LocalCluster(
        n_workers=args.encode_workers,
        threads_per_worker=1,
        processes=True,
        host="127.0.0.1",
        scheduler_port=0,
        dashboard_address=None,
        silence_logs=logging.ERROR,
        asynchronous=True,
    )
    try:
        client = await Client(cluster, asynchronous=True)
    except BaseException:
        await cluster.close()
        raise
    log(
        f"dask: {count} meshes to encode on a local cluster of {args.encode_workers} "
        f"worker processes ({cluster.scheduler_address})"
    )
    return cluster, client


async def encode_on_dask(deferred: list, args, config, log, warn, serve) -> int:
    """Encode the ``deferred`` ``(path, name)`` meshes as Dask tasks; ``serve(name, model)``
    each as soon as it is encoded and loaded.

    Largest mesh first.  Each result is written to the encode cache
    atomically, then loaded as any cached encode (:func:`load_model`).  A
    mesh whose encode or load fails is reported to ``warn`` and skipped.  One
    progress line per model.  Cancelled (the server stops), the client and
    the local cluster are closed with their workers, and the encodes running
    there with them.  Returns the number of models served.
    """
    import time

    from sgi.files import write_atomic

    if not deferred:
        return 0
    order = sorted(deferred, key=lambda item: (-item[0].stat().st_size, item[1]))
    start = time.perf_counter()
    cluster, client = await _dask_client(args, len(order), log)
    served = failed = 0
    try:
        from distributed import as_completed

        futures = {}
        for path, name in order:
            try:
                data = path.read_bytes()
            except OSError as exc:
                failed += 1
                warn(f"sgi-server: skipped {printable(path.name)}: {_skip_reason(exc)}")
                continue
            future = client.submit(
                encode_task,
                path.suffix.lower(),
                data,
                _encode_options(args),
                key=f"sgi-server-encode-{_cache_name(name)}-{os.urandom(4).hex()}",
                pure=False,
                retries=0,
            )
            futures[future] = (path, name)
        async for future in as_completed(list(futures)):
            path, name = futures.pop(future)
            shown = printable(path.name)
            done = f"[{served + failed + 1}/{len(order)}]"
            try:
                outcome = await future
            except Exception as exc:  # the task raised, or its worker died
                outcome = {"status": "error", "message": f"{type(exc).__name__}: {exc}"}
            try:
                if outcome["status"] != "ok":
                    raise SGIError(outcome["message"])
                out, _ = encode_cache_path(path, args)
                args.cache_dir.mkdir(parents=True, exist_ok=True)
                write_atomic(out, outcome["data"])
                model = await load_model(path, name, args, config, lambda line: None)
            except (SGIError, OSError, ValueError) as exc:
                failed += 1
                warn(f"sgi-server: {done} skipped {shown}: {_skip_reason(exc)}")
                continue
            served += 1
            serve(name, model)
            log(
                f"dask: {done} {shown}: encoded in {outcome['seconds']:.1f} s on its worker, "
                f"served ({time.perf_counter() - start:.1f} s in)"
            )
    finally:
        for thing in (client, cluster):
            if thing is not None:
                with contextlib.suppress(Exception):
                    await asyncio.wait_for(thing.close(), DASK_TIMEOUT)
    return served


async def load_model(path: Path, name: str, args, config, log):
    """One model file as a :class:`ServedModel`, its first-pass blocks precomputed."""
    from sgi.codec.container import read_container
    from sgi.transport.session.server import ServedModel
    from sgi.transport.streaming import StreamableModel

    sgi = path if path.suffix.lower() == ".sgi" else await encode_mesh(path, args, log)
    container = await asyncio.to_thread(read_container, sgi)
    model = await asyncio.to_thread(StreamableModel.from_container, name, container)
    served = ServedModel(model, config)
    digest = hashlib.sha256(sgi.read_bytes()).hexdigest()[:16]
    cache = served.cache(config.max_datagram)
    blocks_file = args.cache_dir / (
        f"{_cache_name(name)}-{digest}-blocks-v{CACHE_VERSION}-{cache.n_packets}x"
        f"{cache.packet_size}-{'eep' if config.equal else 'uep'}-{config.prior[0]:g}-"
        f"{config.prior[1]:g}.npz"
    )
    loaded = await asyncio.to_thread(cache.load, blocks_file) if blocks_file.exists() else 0
    blocks = await asyncio.to_thread(precompute_first_pass, served, config)
    if cache.computed:
        args.cache_dir.mkdir(parents=True, exist_ok=True)
        await asyncio.to_thread(cache.save, blocks_file)
    shown = printable(name)
    log(
        f"{shown}: {loaded} protected blocks from {blocks_file.name}"
        if loaded
        else f"{shown}: protected blocks cached in {blocks_file.name}"
    )
    log(
        f"{shown}: {len(model.units)} units, {int(model.sizes.sum())} layer bytes, "
        f"manifest {len(model.manifest)} bytes, {blocks} blocks precomputed"
    )
    return served


def precompute_first_pass(served, config) -> int:
    """Blocks of the first pass at the assumed channel (what every session starts with)."""
    from sgi.transport.streaming import channel_key

    cache = served.cache(config.max_datagram)
    pending = list(range(len(served.model.units)))
    count = 0
    while pending:
        block = cache.compute(cache.key(pending, channel_key(*config.prior), config.equal))
        sent = set(block.unit_ids)
        pending = [u for u in pending if u not in sent]
        count += 1
    return count


async def _load_everything(args, config, log, warn) -> dict:
    """Every servable model, those encoded on Dask included (``--workers N`` starts its
    workers once all are cached); :class:`SGIError` when none is."""
    deferred = [] if dask_mode(args) else None
    models = await load_models(args, config, log, warn, deferred)
    if deferred:
        await encode_on_dask(deferred, args, config, log, warn, models.__setitem__)
    if not models:
        raise SGIError(f"--models {printable(str(args.models))}: no model could be served")
    return models


#: The environment variable that hands the workers of ``--workers`` their cookie key (hex).
SECRET_ENV = "SGI_SERVER_SECRET"
#: Seconds a worker has to say it listens.
WORKER_START_TIMEOUT = 600.0


def worker_secret() -> bytes:
    """The cookie key a ``--workers`` parent gave this worker (32 bytes)."""
    try:
        secret = bytes.fromhex(os.environ[SECRET_ENV])
    except (KeyError, ValueError):
        raise SGIError(
            f"--reuse-port is for the workers of --workers ({SECRET_ENV} unset)"
        ) from None
    if len(secret) != 32:
        raise SGIError(f"{SECRET_ENV} must hold 32 bytes, not {len(secret)}")
    return secret


def _worker_argv(argv: list[str], args) -> list[str]:
    """This command line for one worker: no --workers, the shared port, --reuse-port.

    The session limits are shared out: each worker holds ``limit // N`` (at
    least 1), so the server as a whole still holds at most ``--max-sessions``,
    and one address at most ``--max-sessions-per-host`` (when N is at most
    that), wherever the kernel sends its datagrams.
    """
    # The parent encoded the catalog (on Dask too): the workers load the caches.
    replaced = (
        "--workers",
        "--port",
        "--max-sessions",
        "--max-sessions-per-host",
        "--encode-workers",
        "--scheduler",
    )
    out, skip = [], False
    for token in argv:
        if skip:
            skip = False
            continue
        if token in replaced:
            skip = True
            continue
        if token.startswith(tuple(f"{flag}=" for flag in replaced)):
            continue
        out.append(token)
    n = args.workers
    return [
        *out,
        "--port",
        str(args.port),
        "--max-sessions",
        str(max(1, args.max_sessions // n)),
        "--max-sessions-per-host",
        str(max(1, args.max_sessions_per_host // n)),
        "--reuse-port",
    ]


async def run_workers(args, argv: list[str]) -> int:
    """``--workers N``: load the models once (filling the caches), then N workers on one port.

    Each worker is ``sgi-server`` itself with the same options, bound with
    ``SO_REUSEPORT`` and given one cookie key through :data:`SECRET_ENV`, in a
    process group of its own that this process ends (SIGTERM, then SIGKILL)
    when it stops, when a worker fails to start, or when any worker exits.
    Prints one ``listening`` line (with ``workers``) once every worker
    listens, and at the end the sessions of all.
    """

    def warn(line: str) -> None:
        print(line, file=sys.stderr, flush=True)

    log = (lambda line: None) if args.quiet else warn
    loop = asyncio.get_running_loop()
    stop_requested = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop_requested.set)
    workers: list[asyncio.subprocess.Process] = []
    probe = None
    try:
        check_bind(args.host, args.port)
        config = _server_config(args)
        stopper = asyncio.create_task(stop_requested.wait())
        loading = asyncio.create_task(_load_everything(args, config, log, warn))
        await asyncio.wait({loading, stopper}, return_when=asyncio.FIRST_COMPLETED)
        if not loading.done():
            loading.cancel()
            await asyncio.gather(loading, return_exceptions=True)
            print(json.dumps({"stopped": True, "sessions": 0}), flush=True)
            return 0
        models = sorted(loading.result())
        port = args.port
        if port == 0:
            # One free port for all: held (SO_REUSEPORT) until every worker has bound it.
            family, _, _, _, address = socket.getaddrinfo(args.host, 0, type=socket.SOCK_DGRAM)[0]
            probe = socket.socket(family, socket.SOCK_DGRAM)
            probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
            probe.bind(address)
            port = probe.getsockname()[1]
        env = {**os.environ, SECRET_ENV: os.urandom(32).hex()}
        for _ in range(args.workers):
            workers.append(
                await asyncio.create_subprocess_exec(
                    sys.executable,
                    "-m",
                    "sgi.server.cli",
                    *_worker_argv(argv, argparse.Namespace(**{**vars(args), "port": port})),
                    stdin=asyncio.subprocess.DEVNULL,
                    stdout=asyncio.subprocess.PIPE,
                    env=env,
                    start_new_session=True,
                    preexec_fn=die_with_parent(),  # no worker outlives a kill -9
                )
            )
        for proc in workers:
            line = await asyncio.wait_for(proc.stdout.readline(), WORKER_START_TIMEOUT)
            try:
                listening = json.loads(line)["listening"]
            except (ValueError, KeyError, TypeError):
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(proc.wait(), CHILD_TERM_TIMEOUT)
                raise SGIError(
                    f"a worker did not start (status {proc.returncode}); its error is above"
                ) from None
        if probe is not None:
            probe.close()
            probe = None
        host = listening.rsplit(":", 1)[0]
        print(
            json.dumps({"listening": f"{host}:{port}", "models": models, "workers": len(workers)}),
            flush=True,
        )
        exits = [asyncio.create_task(proc.wait()) for proc in workers]
        done, _ = await asyncio.wait({stopper, *exits}, return_when=asyncio.FIRST_COMPLETED)
        failed = [p for p in workers if p.returncode not in (None, 0)]
        per_worker = []
        for proc in workers:
            if proc.returncode is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGTERM)
        for proc in workers:
            rest = await proc.stdout.read()
            await end_process_group(proc)
            count = 0
            for text in rest.decode("utf-8", "replace").splitlines():
                with contextlib.suppress(ValueError, TypeError, AttributeError):
                    count += int(json.loads(text).get("sessions", 0))
            per_worker.append(count)
        stopper.cancel()
        if failed and stopper not in done:
            raise SGIError(f"a worker exited with status {failed[0].returncode}")
        summary = {"stopped": True, "sessions": sum(per_worker), "per_worker": per_worker}
        print(json.dumps(summary), flush=True)
        return 0
    finally:
        if probe is not None:
            probe.close()
        for proc in workers:
            await end_process_group(proc)
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.remove_signal_handler(sig)


def _server_config(args):
    from sgi.transport.session.server import ServerConfig

    return ServerConfig(
        rate=args.rate / 8.0,
        n_packets=args.block_packets,
        max_datagram=args.datagram,
        prior=(args.assume_loss, args.assume_burst),
        adaptive=not args.no_adapt,
        equal=args.eep,
        repair=not args.no_repair,
        max_sessions=args.max_sessions,
        max_sessions_per_host=args.max_sessions_per_host,
        block_cache_bytes=args.block_cache_mb << 20,
    )


async def run(args) -> int:
    from sgi.transport.session.server import ServerEndpoint

    def warn(line: str) -> None:
        print(line, file=sys.stderr, flush=True)

    log = (lambda line: None) if args.quiet else warn
    config = _server_config(args)
    # Signals first: a stop during the (long) loading ends it cleanly too, and a
    # shell's background job, which inherits SIGINT ignored, still gets one.
    loop = asyncio.get_running_loop()
    stop_requested = asyncio.Event()
    server = None

    def request_stop() -> None:
        stop_requested.set()
        if server is not None:
            server.stop()

    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, request_stop)
    stopper = asyncio.create_task(stop_requested.wait())
    encoding = endpoint = None
    try:
        # Before the (long) loading: an address that cannot be bound fails at once.
        check_bind(args.host, args.port, args.reuse_port)
        deferred = [] if dask_mode(args) else None
        loading = asyncio.create_task(load_models(args, config, log, warn, deferred))
        await asyncio.wait({loading, stopper}, return_when=asyncio.FIRST_COMPLETED)
        if not loading.done():
            loading.cancel()  # ends an encode child, and waits for it
            await asyncio.gather(loading, return_exceptions=True)
            print(json.dumps({"stopped": True, "sessions": 0}), flush=True)
            return 0
        models = loading.result()
        if deferred:
            # The rest encode on Dask while we serve: each model is served when it is done.
            first_served = asyncio.Event()

            def serve(name, model) -> None:
                (models if endpoint is None else endpoint.models)[name] = model
                first_served.set()

            encoding = asyncio.create_task(encode_on_dask(deferred, args, config, log, warn, serve))
            encoding.add_done_callback(_report_encoding(warn))
            if not models:
                waiter = asyncio.create_task(first_served.wait())
                await asyncio.wait({waiter, encoding, stopper}, return_when=asyncio.FIRST_COMPLETED)
                waiter.cancel()
                if not models:
                    if encoding.done() and not encoding.cancelled() and encoding.exception():
                        raise encoding.exception()
                    if not stop_requested.is_set():
                        raise SGIError(
                            f"--models {printable(str(args.models))}: no model could be served"
                        )
                    print(json.dumps({"stopped": True, "sessions": 0}), flush=True)
                    return 0
        endpoint = ServerEndpoint(models, config, worker_secret() if args.reuse_port else None)
        from sgi.server.service import StreamServer

        server = StreamServer(endpoint, log=warn)
        started = loop.create_future()
        task = asyncio.create_task(
            server.serve(args.host, args.port, started, reuse_port=args.reuse_port)
        )
        # The bind may fail: then ``task`` ends (raising) and ``started`` is never set.
        await asyncio.wait({task, started}, return_when=asyncio.FIRST_COMPLETED)
        if not started.done():
            started.cancel()
            task.result()  # raises the bind's SGIError
        host, port = started.result()
        print(json.dumps({"listening": f"{host}:{port}", "models": sorted(models)}), flush=True)
        if stop_requested.is_set():
            server.stop()
        await task
    finally:
        stopper.cancel()
        if encoding is not None and not encoding.done():
            encoding.cancel()  # closes the Dask client and cluster, and the encodes there
            await asyncio.gather(encoding, return_exceptions=True)
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.remove_signal_handler(sig)
    print(json.dumps({"stopped": True, "sessions": server.closed.count}), flush=True)
    return 0


def _report_encoding(warn):
    """A done callback: the catalog's encodes stopped by an error (served models stay)."""

    def report(task: asyncio.Task) -> None:
        if not task.cancelled() and task.exception() is not None:
            warn(f"sgi-server: the encodes on Dask stopped: {_skip_reason(task.exception())}")

    return report


def check_bind(host: str, port: int, reuse_port: bool = False) -> None:
    """Raise :class:`SGIError` (one line) if UDP ``host:port`` cannot be bound now.

    A probe: the address is released at once and bound again to serve.
    Port 0 (any free port) is always bindable if the host is.
    """
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)
        family, _, _, _, address = infos[0]
        with socket.socket(family, socket.SOCK_DGRAM) as probe:
            if reuse_port:  # a worker of --workers: beside its siblings on the port
                probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
            probe.bind(address)
    except OSError as exc:
        reason = exc.strerror or str(exc)
        raise SGIError(f"cannot listen on {printable(host)}:{port}: {reason}") from None


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parser.parse_args(argv)
    try:
        _check(args)
        if args.reuse_port:
            worker_secret()  # a worker without its key fails before loading anything
        if args.workers > 1:
            return asyncio.run(run_workers(args, argv))
        return asyncio.run(run(args))
    except SGIError as exc:
        print(f"sgi-server: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
