"""``sgi encode DIR -o OUTDIR``: every mesh of a folder encoded as one Dask task each.

A catalog is a folder of meshes (the suffixes of :data:`sgi.files.MESH_SUFFIXES`).
Each mesh becomes one task on a Dask cluster (``dask.distributed``): an
embedded ``LocalCluster`` of ``--workers`` processes with one thread each by
default, or the cluster whose scheduler ``--scheduler tcp://HOST:PORT`` names.
A task runs the single-file ``sgi encode`` (the function the command line
passes in, :func:`sgi.tools.encode.run`, with the same options) and nothing
else, so a catalog's file is the file ``sgi encode MESH -o X.sgi`` writes.

Why the mesh travels as bytes and the file comes back as bytes: a real
cluster's workers need not share a file system with the machine that runs
``sgi encode`` (the compose profile ``dask`` gives them none).  The worker
writes the mesh into its own scratch folder under the same name, encodes it
there and returns the ``.sgi`` bytes with the summary; this process writes
``OUTDIR/<stem>.sgi`` atomically (:func:`sgi.files.write_atomic`), so a reader
sees a whole file or none, whatever stops the run.

Tasks are submitted largest mesh first (the longest encodes start first, so
the last worker to finish is not the one that drew the biggest mesh last), at
most :data:`IN_FLIGHT_PER_WORKER` per worker at a time, so a catalog of
thousands of meshes never holds more than a few of them in memory.

A mesh the encoder refuses (an :class:`~sgi.errors.SGIError` on the worker)
or whose task fails (any other exception, a worker that died) is reported in
one line and skipped; the rest are written.  Exit status: 0 when every mesh
was encoded, 1 when some failed, 2 for bad arguments (checked before any
cluster starts), 128 + the signal's number after SIGINT or SIGTERM, which
close the client and the embedded cluster with its worker processes first.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from sgi.errors import SGIError
from sgi.files import MESH_SUFFIXES, check_output_dir, write_atomic
from sgi.progress import Progress
from sgi.quantities import parse_scheduler

#: Tasks handed to the cluster per worker before the first comes back: two
#: keep a worker busy while its next mesh travels, and bound the meshes held.
IN_FLIGHT_PER_WORKER = 2
#: Seconds to connect to a --scheduler, and to close the cluster at the end.
CONNECT_TIMEOUT = 30.0
CLOSE_TIMEOUT = 30.0
#: Options of the catalog itself, not passed to the single-file encode.
CATALOG_OPTIONS = ("scheduler", "workers")


def add_arguments(parser) -> None:
    """``--scheduler`` and ``--workers``, for ``sgi encode DIR -o OUTDIR``."""
    parser.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="MESH a directory: run the encodes on the Dask cluster of this scheduler "
        "(tcp://HOST:PORT; its workers need the catalog extra, pip install 'sgi-stream[catalog]')"
        " instead of a local one",
    )
    parser.add_argument(
        "--workers",
        type=int,
        metavar="N",
        help="MESH a directory: worker processes of the local Dask cluster, one thread each "
        "(default: the cores this process may use, at most one per mesh)",
    )


def refuse_catalog_options(args) -> None:
    """A single-file encode refuses the catalog's options (before any work)."""
    for name in CATALOG_OPTIONS:
        if getattr(args, name, None) is not None:
            raise SGIError(f"--{name}: only when MESH is a directory of meshes")


@dataclass(frozen=True)
class CatalogEntry:
    """One mesh of the catalog and the file it becomes."""

    mesh: Path
    output: Path
    size: int

    @property
    def name(self) -> str:
        return self.mesh.stem


def catalog_entries(directory: str | os.PathLike, out_dir: Path) -> list[CatalogEntry]:
    """The meshes directly in ``directory`` (not hidden), largest first; :class:`SGIError`
    if there are none or two would write the same ``<stem>.sgi``."""
    directory = Path(directory)
    try:
        files = sorted(
            p
            for p in directory.iterdir()
            if p.suffix.lower() in MESH_SUFFIXES and not p.name.startswith(".") and p.is_file()
        )
    except OSError as exc:
        raise SGIError(f"{directory}: {exc.strerror or exc}") from None
    if not files:
        raise SGIError(f"{directory}: no mesh files ({', '.join(MESH_SUFFIXES)})")
    by_stem: dict[str, Path] = {}
    for path in files:
        other = by_stem.setdefault(path.stem, path)
        if other is not path:
            raise SGIError(
                f"{directory}: {other.name} and {path.name} would both write {path.stem}.sgi"
            )
    entries = [CatalogEntry(p, out_dir / f"{p.stem}.sgi", p.stat().st_size) for p in files]
    return sorted(entries, key=lambda e: (-e.size, e.name))


def default_workers(meshes: int) -> int:
    """Worker processes of the local cluster: one per core this process may use, at most
    one per mesh."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cores = os.cpu_count() or 1
    return max(1, min(cores, meshes))


def encode_task(encode: Callable, options: dict, name: str, data: bytes, shown: str) -> dict:
    """On a worker: the single-file ``encode(args)`` of one mesh, given as its bytes.

    ``options`` are the parsed ``sgi encode`` options less the mesh, the output
    and the catalog's own; ``shown`` is the mesh's path where the client
    read it, which messages name instead of the worker's copy.  Returns
    ``{"status": "ok", "summary": dict, "data": bytes, "seconds": float}``,
    or ``{"status": "error", "message": str}`` for a mesh the encoder
    refuses; any other exception propagates to the client, which reports it.
    """
    try:
        from distributed import get_worker

        scratch = get_worker().local_directory  # removed with the worker
    except (ImportError, ValueError):  # called outside a worker (the tests)
        scratch = None
    start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="sgi-encode-", dir=scratch) as tmp:
        mesh = Path(tmp) / name
        mesh.write_bytes(data)
        output = Path(tmp) / f"{mesh.stem}.sgi"
        args = argparse.Namespace(**options, mesh=str(mesh), output=str(output))
        try:
            summary = encode(args)
        except SGIError as exc:
            return {"status": "error", "message": one_line(str(exc).replace(str(mesh), shown))}
        return {
            "status": "ok",
            "summary": summary,
            "data": output.read_bytes(),
            "seconds": time.perf_counter() - start,
        }


def one_line(text: str) -> str:
    """The first line of a message, never empty."""
    return (text.strip().splitlines() or ["no message"])[0]


class Stopped(BaseException):
    """SIGINT or SIGTERM arrived: close the cluster, exit with 128 + ``signum``."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _stop(signum, frame):
    raise Stopped(signum)


def run(args, check: Callable, encode: Callable):
    """``sgi encode DIR -o OUTDIR``: returns ``(None, exit status)``.

    ``check(args)`` validates (and completes) the single-file options, raising
    :class:`SGIError`; ``encode(args)`` is the single-file encode each task
    runs.  With ``--json``, one JSON line per mesh on stdout as it completes.
    """
    check(args)
    out_dir = check_output_dir(args.output)
    entries = catalog_entries(args.mesh, out_dir)
    if args.scheduler is not None:
        parse_scheduler(args.scheduler)
        if args.workers is not None:
            raise SGIError("--workers: the cluster of --scheduler has its own workers")
    elif args.workers is not None and not 1 <= args.workers <= 256:
        raise SGIError(f"--workers must be 1..256, not {args.workers}")
    options = {k: v for k, v in vars(args).items() if k not in (*CATALOG_OPTIONS, "func")}
    for k in ("mesh", "output"):
        options.pop(k)
    options.update(quiet=True, json=False)  # progress per model comes from here
    progress = Progress("catalog", enabled=not args.quiet)
    previous = {s: signal.signal(s, _stop) for s in (signal.SIGINT, signal.SIGTERM)}
    cluster = client = stopped = None
    report = CatalogReport(entries, progress, args.json)
    try:
        cluster, client = _connect(args, len(entries), progress)
        report.run(client, encode, options)
    except Stopped as stop:
        stopped = stop
    finally:
        # A second Ctrl-C while the cluster closes must not leave its workers behind.
        for s in previous:
            signal.signal(s, signal.SIG_IGN)
        _close(client, cluster)
        for s, handler in previous.items():
            signal.signal(s, handler)
    if stopped is not None:
        print(
            f"sgi encode: interrupted ({stopped}): {report.written} of {len(entries)} written, "
            "the cluster closed",
            file=sys.stderr,
        )
        return None, 128 + stopped.signum
    progress.done(
        f"{report.written} of {len(entries)} meshes encoded in {out_dir}"
        + (f", {len(report.failed)} failed ({', '.join(report.failed)})" if report.failed else "")
    )
    return None, 1 if report.failed else 0


def _connect(args, meshes: int, progress: Progress):
    """``(cluster or None, client)``: the embedded LocalCluster, or the --scheduler's."""
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        raise SGIError("MESH a directory: needs Dask (pip install 'sgi-stream[catalog]')") from None
    if args.scheduler is not None:
        try:
            client = Client(args.scheduler, timeout=CONNECT_TIMEOUT)
        except (OSError, TimeoutError) as exc:
            raise SGIError(f"--scheduler {args.scheduler}: {one_line(str(exc))}") from None
        n = len(client.scheduler_info().get("workers", {}))
        progress.note(f"catalog: {meshes} meshes on {args.scheduler} ({n} workers now)")
        return None, client
    workers = args.workers or default_workers(meshes)
    cluster = LocalCluster(
        n_workers=workers,
        threads_per_worker=1,
        processes=True,
        host="127.0.0.1",
        scheduler_port=0,
        dashboard_address=None,
        silence_logs=logging.ERROR,
    )
    try:
        client = Client(cluster)
    except BaseException:
        cluster.close(timeout=CLOSE_TIMEOUT)
        raise
    progress.note(
        f"catalog: {meshes} meshes on a local cluster of {workers} worker processes "
        f"({cluster.scheduler_address})"
    )
    return cluster, client


def _close(client, cluster) -> None:
    """Close the client, then the embedded cluster and its worker processes."""
    for thing in (client, cluster):
        if thing is not None:
            try:
                thing.close(timeout=CLOSE_TIMEOUT)
            except Exception as exc:  # closing must go on to the cluster
                print(f"sgi encode: closing {type(thing).__name__}: {exc}", file=sys.stderr)


class CatalogReport:
    """Submits the catalog's tasks in a bounded window and reports each as it completes."""

    def __init__(self, entries: list[CatalogEntry], progress: Progress, as_json: bool):
        self.entries = entries
        self.progress = progress
        self.as_json = as_json
        self.written = 0
        self.failed: list[str] = []
        self.start = time.perf_counter()

    def run(self, client, encode: Callable, options: dict) -> None:
        from distributed import as_completed

        workers = max(1, len(client.scheduler_info().get("workers", {})))
        window = max(2, IN_FLIGHT_PER_WORKER * workers)
        pending = list(self.entries)
        futures = {}

        def submit(entry: CatalogEntry):
            try:
                data = entry.mesh.read_bytes()
            except OSError as exc:
                self._failed(entry, f"{entry.mesh}: {exc.strerror or exc}")
                return None
            future = client.submit(
                encode_task,
                encode,
                options,
                entry.mesh.name,
                data,
                str(entry.mesh),
                key=f"sgi-encode-{entry.name}-{os.urandom(4).hex()}",
                pure=False,
                retries=0,
            )
            futures[future] = entry
            return future

        running = as_completed()
        while pending and running.count() < window:
            future = submit(pending.pop(0))
            if future is not None:
                running.add(future)
        for future in running:
            entry = futures.pop(future)
            try:
                outcome = future.result()
            except Exception as exc:  # the task raised, or its worker died
                outcome = {"status": "error", "message": f"{type(exc).__name__}: {exc}"}
            future.release()
            if outcome["status"] == "ok":
                self._written(entry, outcome)
            else:
                self._failed(entry, one_line(outcome["message"]))
            while pending and running.count() < window:
                nxt = submit(pending.pop(0))
                if nxt is not None:
                    running.add(nxt)

    def _count(self) -> str:
        return f"[{self.written + len(self.failed)}/{len(self.entries)}]"

    def _written(self, entry: CatalogEntry, outcome: dict) -> None:
        entry.output.parent.mkdir(parents=True, exist_ok=True)
        write_atomic(entry.output, outcome["data"])
        self.written += 1
        summary = dict(outcome["summary"], mesh=str(entry.mesh), output=str(entry.output))
        self.progress.note(
            f"catalog: {self._count()} {entry.name}: {summary['kind'].upper()} "
            f"{summary['file_bytes']} bytes, d_r {summary['d_r']:.3e}, d_H {summary['d_H']:.3e} "
            f"({outcome['seconds']:.1f} s on its worker, "
            f"{time.perf_counter() - self.start:.1f} s in)"
        )
        record = {"status": "ok", "name": entry.name, "task_seconds": outcome["seconds"]}
        self._emit({**record, **summary})

    def _failed(self, entry: CatalogEntry, message: str) -> None:
        self.failed.append(entry.name)
        self.progress.note(f"catalog: {self._count()} {entry.name}: skipped: {message}")
        self._emit(
            {"status": "error", "name": entry.name, "mesh": str(entry.mesh), "message": message}
        )

    def _emit(self, record: dict) -> None:
        if self.as_json:
            from sgi.tools.cli import _jsonable

            sys.stdout.write(json.dumps(_jsonable(record), allow_nan=False) + "\n")
            sys.stdout.flush()
