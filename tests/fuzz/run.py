"""Run one fuzz target in a process of its own and report one JSON line.

``python tests/fuzz/run.py TARGET [--inputs N] [--seed S] [--engine mutate|atheris]``

The invariant checked per input: the target returns or raises
:class:`sgi.errors.SGIError` (anything else is a *crash*); it ends within
``--time-limit`` seconds (else a *hang*: ``SIGALRM`` at its default action
ends the process wherever it is, OpenJPEG included, and the launcher goes on
from the next input in a new process; the limit is wall-clock, so the input
is run again alone, not niced, and only a second timeout counts as a hang,
a first one alone as ``timeouts_not_reproduced``); the process's peak RSS stays below
``--rss-limit-mb`` (else *over_memory*, again the launcher restarts, so each
such input is counted on its own).  A crash, hang or over-memory input is
saved under ``--failures`` (and listed with its index: the seeded engine
regenerates input ``i`` of seed ``s`` exactly).

Engines: ``mutate`` (default) is :mod:`fuzz.mutate`, seeded and
reproducible; ``atheris`` is libFuzzer's coverage-guided search, if atheris
is installed, with libFuzzer's own ``-timeout`` and ``-rss_limit_mb``.

The line: ``{"check": "fuzz", "target", "engine", "inputs", "crashes",
"hangs", "over_memory", "peak_rss_mb", "baseline_rss_mb", "seconds",
"inputs_per_s", "rejected" (inputs refused with an SGIError), "warnings",
"failures": [...]}``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import mmap
import os
import resource
import signal
import struct
import subprocess
import sys
import tempfile
import time
import traceback
import warnings
from pathlib import Path

TESTS = Path(__file__).resolve().parents[1]
if str(TESTS) not in sys.path:
    sys.path.insert(0, str(TESTS))

#: Exit status of a worker that stopped at an over-memory input.
_OVER_MEMORY_EXIT = 3
#: Failures listed in the JSON line (all are counted).
_LISTED = 20
#: The worker's shared state: input index, crashes, rejected, warnings.
_STATE = struct.Struct("<4Q")


def _maxrss_mb() -> float:
    """``ru_maxrss``: cheap, an upper bound (Linux keeps the pre-exec image's, the launcher's)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _rss_mb() -> float:
    """This process's own peak RSS since its exec (``VmHWM``), in MiB."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    return _maxrss_mb()


def _save(folder: Path | None, target: str, kind: str, data: bytes) -> str | None:
    if folder is None:
        return None
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{target}-{kind}-{hashlib.sha1(data).hexdigest()[:12]}.bin"
    path.write_bytes(data)
    return str(path)


# --------------------------------------------------------------------------- the worker


def worker(args) -> int:
    """Run inputs ``start .. inputs-1`` of the seeded stream; one JSON line of what happened."""
    from fuzz.mutate import generate
    from fuzz.targets import get_target
    from sgi.errors import SGIError

    target = get_target(args.target)
    corpus = target.corpus()
    for data in corpus[:1]:  # warm the imports and caches before the baseline
        try:
            target.run(data)
        except SGIError:
            pass
    baseline = _rss_mb()
    # The index being run and the counts so far, for the launcher if this process dies.
    state = mmap.mmap(os.open(args.state, os.O_RDWR), _STATE.size) if args.state else None
    failures_dir = Path(args.failures) if args.failures else None
    counts = {"crashes": 0, "rejected": 0, "warnings": 0}
    failures: list[dict] = []
    first_warnings: list[str] = []

    def on_warning(message, category, filename, lineno, file=None, line=None):
        counts["warnings"] += 1
        text = f"{category.__name__}: {message} ({Path(filename).name}:{lineno})"
        if len(first_warnings) < 5 and text not in first_warnings:
            first_warnings.append(text)

    warnings.simplefilter("always")
    warnings.showwarning = on_warning
    signal.signal(signal.SIGALRM, signal.SIG_DFL)  # a hang ends the process, even inside C
    started = time.perf_counter()
    done, stopped = 0, None
    deadline = started + args.max_seconds if args.max_seconds else None
    for i, data in enumerate(generate(corpus, args.seed, args.inputs, target.extra)):
        if i < args.start:
            continue
        if deadline is not None and time.perf_counter() > deadline:
            break
        if state is not None:
            _STATE.pack_into(state, 0, i, counts["crashes"], counts["rejected"], counts["warnings"])
        signal.setitimer(signal.ITIMER_REAL, args.time_limit)
        try:
            target.run(data)
        except SGIError:
            counts["rejected"] += 1
        except BaseException as exc:  # noqa: BLE001 - anything but SGIError is the finding
            if isinstance(exc, KeyboardInterrupt):
                raise
            counts["crashes"] += 1
            if counts["crashes"] <= _LISTED:
                frame = traceback.extract_tb(exc.__traceback__)[-1]
                record = {
                    "kind": "crash",
                    "index": i,
                    "exception": f"{type(exc).__name__}: {str(exc)[:200]}",
                    "where": f"{Path(frame.filename).name}:{frame.lineno}",
                    "saved": _save(failures_dir, args.target, "crash", data),
                }
                print(json.dumps({"event": record}), flush=True)  # kept if this process dies
        finally:
            signal.setitimer(signal.ITIMER_REAL, 0)
        done += 1
        if _maxrss_mb() > args.rss_limit_mb and _rss_mb() > args.rss_limit_mb:
            failures.append(
                {
                    "kind": "over_memory",
                    "index": i,
                    "rss_mb": round(_rss_mb(), 1),
                    "saved": _save(failures_dir, args.target, "memory", data),
                }
            )
            stopped = i
            break
    seconds = time.perf_counter() - started
    print(
        json.dumps(
            {
                "inputs": done,
                **counts,
                "peak_rss_mb": round(_rss_mb(), 1),
                "baseline_rss_mb": round(baseline, 1),
                "seconds": round(seconds, 2),
                "failures": failures,
                "first_warnings": first_warnings,
            }
        ),
        flush=True,
    )
    return _OVER_MEMORY_EXIT if stopped is not None else 0


def atheris_worker(args) -> int:
    """libFuzzer through atheris on the same target; the seed corpus copied to a scratch dir."""
    import atheris

    from sgi.errors import SGIError

    with atheris.instrument_imports(include=["sgi"]):
        import sgi.codec.container  # noqa: F401
        import sgi.codec.jp2k  # noqa: F401
        import sgi.codec.model  # noqa: F401
        import sgi.transport.streaming  # noqa: F401
        import sgi.transport.wire  # noqa: F401
        from fuzz.targets import get_target
    target = get_target(args.target)

    def one(data: bytes) -> None:
        try:
            target.run(data)
        except SGIError:
            pass

    warnings.simplefilter("ignore")
    work = Path(args.work)
    live = work / "corpus"
    live.mkdir(parents=True, exist_ok=True)
    for i, data in enumerate(target.corpus()):
        (live / f"seed-{i}").write_bytes(data)
    argv = [
        sys.argv[0],
        str(live),
        f"-runs={args.inputs}",
        f"-seed={args.seed + 1}",
        f"-timeout={max(1, int(args.time_limit))}",
        f"-rss_limit_mb={args.rss_limit_mb}",
        "-max_len=65536",
        f"-artifact_prefix={args.failures or str(work)}/{args.target}-",
        "-print_final_stats=1",
    ]
    atheris.Setup(argv, one)
    atheris.Fuzz()
    return 0


# --------------------------------------------------------------------------- the launcher


def run_target(
    target: str,
    inputs: int,
    seed: int = 0,
    time_limit: float = 5.0,
    rss_limit_mb: float = 256.0,
    failures: Path | None = None,
    engine: str = "mutate",
    nice: int = 0,
    timeout: float | None = None,
    max_seconds: float | None = None,
) -> dict:
    """Fuzz ``target`` with ``inputs`` inputs in worker processes; the JSON line as a dict.

    A worker that dies on a hang (SIGALRM) or stops at an over-memory input is
    replaced by one that starts at the next input, so every input is tried.
    ``peak_rss_mb`` is the largest of the workers' own (``VmHWM``; for a
    worker killed by a hang, ``wait4``'s ``ru_maxrss``, an upper bound).
    """
    if engine == "atheris":
        return _run_atheris(target, inputs, seed, time_limit, rss_limit_mb, failures, nice, timeout)
    total = {"inputs": 0, "crashes": 0, "hangs": 0, "over_memory": 0, "rejected": 0, "warnings": 0}
    total["timeouts_not_reproduced"] = 0
    peak, baseline, seconds, listed, first_warnings = 0.0, None, 0.0, [], []
    start, workers = 0, 0
    with tempfile.NamedTemporaryFile() as state, tempfile.TemporaryFile("w+") as out:
        while start < inputs:
            state.seek(0)
            state.write(bytes(_STATE.size))
            state.flush()
            cmd = [sys.executable, __file__, target, "--worker", "--inputs", str(inputs)]
            cmd += ["--seed", str(seed), "--start", str(start), "--state", state.name]
            cmd += ["--time-limit", str(time_limit), "--rss-limit-mb", str(rss_limit_mb)]
            if failures is not None:
                cmd += ["--failures", str(failures)]
            if max_seconds is not None:
                cmd += ["--max-seconds", str(max(1.0, max_seconds - seconds))]
            if nice:
                cmd = ["nice", "-n", str(nice), *cmd]  # nice execs: the same process
            env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
            out.seek(0)
            out.truncate()
            with tempfile.TemporaryFile("w+") as err:
                proc = subprocess.Popen(cmd, stdout=out, stderr=err, env=env, text=True)
                _, status, usage = os.wait4(proc.pid, 0)
                proc.returncode = os.waitstatus_to_exitcode(status)
                err.seek(0)
                stderr = err.read()
            workers += 1
            out.seek(0)
            lines = [json.loads(ln) for ln in out.read().splitlines() if ln.startswith("{")]
            listed += [ln["event"] for ln in lines if "event" in ln]
            lines = [ln for ln in lines if "event" not in ln]
            if lines:
                result = lines[-1]
                for key in ("inputs", "crashes", "rejected", "warnings"):
                    total[key] += result[key]
                peak = max(peak, result["peak_rss_mb"])
                baseline = result["baseline_rss_mb"] if baseline is None else baseline
                seconds += result["seconds"]
                listed += result["failures"]
                first_warnings += [w for w in result["first_warnings"] if w not in first_warnings]
                if proc.returncode == _OVER_MEMORY_EXIT:
                    total["over_memory"] += 1
                    start = result["failures"][-1]["index"] + 1
                elif proc.returncode == 0:
                    break  # all inputs, or out of time
                else:
                    raise RuntimeError(f"fuzz worker failed ({proc.returncode}): {stderr[-2000:]}")
            elif proc.returncode == -signal.SIGALRM:
                state.seek(0)
                index, crashes, rejected, warned = _STATE.unpack(state.read(_STATE.size))
                total["inputs"] += index + 1 - start
                total["crashes"] += crashes
                total["rejected"] += rejected
                total["warnings"] += warned
                # Killed: only the kernel's figure, which may include the launcher's image.
                peak = max(peak, usage.ru_maxrss / 1024.0)
                seconds += time_limit  # at least (the worker's own clock died with it)
                data = _regenerate(target, seed, index)
                # The limit is wall-clock: a niced worker on a busy machine can miss it.
                # Run the input again alone, not niced; only a second timeout is a hang.
                again = _alone(target, seed, index, time_limit, rss_limit_mb, timeout)
                kind = "hang" if again == -signal.SIGALRM else "timeout_not_reproduced"
                total["hangs" if kind == "hang" else "timeouts_not_reproduced"] += 1
                listed.append(
                    {"kind": kind, "index": index, "saved": _save(failures, target, kind, data)}
                )
                start = index + 1
            else:
                raise RuntimeError(f"fuzz worker failed ({proc.returncode}): {stderr[-2000:]}")
    return {
        "check": "fuzz",
        "target": target,
        "engine": "mutate",
        "seed": seed,
        "inputs_requested": inputs,
        **total,
        "peak_rss_mb": peak,
        "baseline_rss_mb": baseline,
        "rss_limit_mb": rss_limit_mb,
        "time_limit_s": time_limit,
        "seconds": round(seconds, 2),
        "inputs_per_s": round(total["inputs"] / seconds, 1) if seconds else None,
        "workers": workers,
        "failures": listed[:_LISTED],
        "first_warnings": first_warnings[:5],
    }


def _alone(target, seed, index, time_limit, rss_limit_mb, timeout) -> int:
    """Exit status of a fresh worker that runs input ``index`` only."""
    cmd = [sys.executable, __file__, target, "--worker", "--inputs", str(index + 1)]
    cmd += ["--seed", str(seed), "--start", str(index)]
    cmd += ["--time-limit", str(time_limit), "--rss-limit-mb", str(rss_limit_mb)]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
    return subprocess.run(cmd, capture_output=True, env=env, timeout=timeout).returncode


def _regenerate(target: str, seed: int, index: int) -> bytes:
    from fuzz.mutate import generate
    from fuzz.targets import get_target

    t = get_target(target)
    for i, data in enumerate(generate(t.corpus(), seed, index + 1, t.extra)):
        if i == index:
            return data
    raise IndexError(index)


def _run_atheris(target, inputs, seed, time_limit, rss_limit_mb, failures, nice, timeout) -> dict:
    with tempfile.TemporaryDirectory(prefix=f"fuzz-{target}-") as work:
        cmd = [sys.executable, __file__, target, "--worker", "--engine", "atheris"]
        cmd += ["--inputs", str(inputs), "--seed", str(seed), "--work", work]
        cmd += ["--time-limit", str(time_limit), "--rss-limit-mb", str(int(rss_limit_mb))]
        if failures is not None:
            Path(failures).mkdir(parents=True, exist_ok=True)
            cmd += ["--failures", str(failures)]
        if nice:
            cmd = ["nice", "-n", str(nice), *cmd]
        env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
        started = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=timeout)
        seconds = time.perf_counter() - started
        stats = _libfuzzer_stats(proc.stderr)
        kind = _libfuzzer_failure(proc.stderr)
        return {
            "check": "fuzz",
            "target": target,
            "engine": "atheris",
            "seed": seed,
            "inputs": stats.get("stat::number_of_executed_units"),
            "crashes": int(kind == "crash"),
            "hangs": int(kind == "hang"),
            "over_memory": int(kind == "over_memory"),
            "peak_rss_mb": stats.get("stat::peak_rss_mb"),
            "rss_limit_mb": rss_limit_mb,
            "time_limit_s": time_limit,
            "seconds": round(seconds, 2),
            "exit": proc.returncode,
            "stopped_at_first_failure": kind is not None,
            "failure_tail": proc.stderr[-1500:] if kind else None,
        }


def _libfuzzer_stats(stderr: str) -> dict:
    out = {}
    for line in stderr.splitlines():
        if line.startswith("stat::"):
            key, _, value = line.partition(": ")
            out[key.strip()] = int(value.strip())
    return out


def _libfuzzer_failure(stderr: str) -> str | None:
    if "ERROR: libFuzzer: timeout" in stderr:
        return "hang"
    if "ERROR: libFuzzer: out-of-memory" in stderr:
        return "over_memory"
    if "Uncaught Python exception" in stderr or "ERROR: libFuzzer: deadly signal" in stderr:
        return "crash"
    return None


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("target")
    parser.add_argument("--inputs", type=int, default=2000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--engine", choices=("mutate", "atheris"), default="mutate")
    parser.add_argument("--time-limit", type=float, default=5.0, help="seconds per input")
    parser.add_argument("--rss-limit-mb", type=float, default=256.0)
    parser.add_argument("--failures", help="folder for crashing, hanging, over-memory inputs")
    parser.add_argument("--nice", type=int, default=0)
    parser.add_argument(
        "--max-seconds", type=float, help="stop early after this long (the line says how many ran)"
    )
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--start", type=int, default=0, help=argparse.SUPPRESS)
    parser.add_argument("--state", help=argparse.SUPPRESS)
    parser.add_argument("--work", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    from fuzz.targets import SELFTEST, TARGETS

    if args.target not in TARGETS and args.target != SELFTEST.name:
        parser.error(f"unknown target {args.target!r}; one of {', '.join(TARGETS)}")
    if args.worker:
        return atheris_worker(args) if args.engine == "atheris" else worker(args)
    failures = Path(args.failures) if args.failures else None
    result = run_target(
        args.target,
        args.inputs,
        args.seed,
        args.time_limit,
        args.rss_limit_mb,
        failures,
        args.engine,
        args.nice,
        max_seconds=args.max_seconds,
    )
    print(json.dumps(result), flush=True)
    return 0 if not (result["crashes"] or result["hangs"] or result["over_memory"]) else 1


if __name__ == "__main__":
    raise SystemExit(main())
