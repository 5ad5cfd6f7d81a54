"""``sgi-server``: stream every model in a directory over UDP to many clients at once."""

from __future__ import annotations

import argparse
import asyncio
import hashlib
import json
import signal
import sys
from pathlib import Path

from sgi.errors import SGIError
from sgi.files import MESH_SUFFIXES, cache_dir
from sgi.quantities import argument_type, number_in, parse_rate
from sgi.transport.wire import DEFAULT_MAX_DATAGRAM, MAX_UDP_PAYLOAD

# The codec and the sessions (numpy, scipy, OpenJPEG) are imported when serving
# starts, so --help and argument errors answer at once.

#: Version of the on-disk encode cache; bump when the encode options change meaning.
CACHE_VERSION = 1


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
            "SIGTERM closes every session and exits."
        ),
    )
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
        default=1.0,
        help="budget of meshes encoded at start, bits per top-layer pixel (default 1.0)",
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
        "(default: the split of least d_H)",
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
        "--max-sessions",
        type=argument_type(number_in(int, 1, 100000), "sessions"),
        default=256,
        help="concurrent sessions at most (default 256; more get a busy error)",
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
    files = model_files(models)
    if not files:
        raise SGIError(f"--models {args.models}: no .sgi or mesh files")


def model_files(directory: Path) -> list[Path]:
    suffixes = {*MESH_SUFFIXES, ".sgi"}
    return sorted(p for p in directory.iterdir() if p.is_file() and p.suffix.lower() in suffixes)


def _encode_options(args) -> list[str]:
    options = ["--res", *args.res, "--bpp", str(args.bpp), "--tile-size", str(args.tile_size)]
    if args.split is not None:
        options += ["--split", *map(str, args.split)]
    return options


async def encode_mesh(path: Path, args, log) -> Path:
    """The mesh's .sgi from the cache, or encoded by ``sgi encode`` in a child process."""
    options = _encode_options(args)
    digest = hashlib.sha256(path.read_bytes())
    digest.update(json.dumps([CACHE_VERSION, options]).encode())
    out = args.cache_dir / f"{path.stem}-{digest.hexdigest()[:16]}.sgi"
    if out.exists():
        log(f"{path.name}: cached encode {out}")
        return out
    args.cache_dir.mkdir(parents=True, exist_ok=True)
    log(f"{path.name}: encoding ({' '.join(options)})")
    proc = await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        "sgi.tools.cli",
        "encode",
        str(path),
        "-o",
        str(out),
        *options,
        stdout=asyncio.subprocess.DEVNULL,
        stderr=asyncio.subprocess.DEVNULL if args.quiet else None,
    )
    if await proc.wait() != 0:
        raise SGIError(f"{path.name}: sgi encode failed (status {proc.returncode})")
    return out


async def load_models(args, config, log) -> dict:
    """Every model in ``--models``, cut into units; first-pass blocks precomputed."""
    from sgi.codec.container import read_container
    from sgi.transport.session.server import ServedModel
    from sgi.transport.streaming import StreamableModel

    files = model_files(Path(args.models))
    models: dict[str, ServedModel] = {}
    for i, path in enumerate(files, 1):
        log(f"model {i}/{len(files)}: {path.name}")
        sgi = path if path.suffix.lower() == ".sgi" else await encode_mesh(path, args, log)
        container = await asyncio.to_thread(read_container, sgi)
        model = await asyncio.to_thread(StreamableModel.from_container, path.stem, container)
        if path.stem in models:
            raise SGIError(f"two models are named {path.stem!r}")
        served = models[path.stem] = ServedModel(model, config)
        digest = hashlib.sha256(sgi.read_bytes()).hexdigest()[:16]
        cache = served.cache(config.max_datagram)
        blocks_file = args.cache_dir / (
            f"{path.stem}-{digest}-blocks-v{CACHE_VERSION}-{cache.n_packets}x{cache.packet_size}"
            f"-{'eep' if config.equal else 'uep'}-{config.prior[0]:g}-{config.prior[1]:g}.npz"
        )
        loaded = await asyncio.to_thread(cache.load, blocks_file) if blocks_file.exists() else 0
        blocks = await asyncio.to_thread(precompute_first_pass, served, config)
        if cache.computed:
            args.cache_dir.mkdir(parents=True, exist_ok=True)
            await asyncio.to_thread(cache.save, blocks_file)
        log(
            f"{path.stem}: {loaded} protected blocks from {blocks_file.name}"
            if loaded
            else f"{path.stem}: protected blocks cached in {blocks_file.name}"
        )
        log(
            f"{path.stem}: {len(model.units)} units, {int(model.sizes.sum())} layer bytes, "
            f"manifest {len(model.manifest)} bytes, {blocks} blocks precomputed"
        )
    return models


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


async def run(args) -> int:
    from sgi.transport.session.server import ServerConfig, ServerEndpoint

    log = (lambda line: None) if args.quiet else (lambda t: print(t, file=sys.stderr, flush=True))
    config = ServerConfig(
        rate=args.rate / 8.0,
        n_packets=args.block_packets,
        max_datagram=args.datagram,
        prior=(args.assume_loss, args.assume_burst),
        adaptive=not args.no_adapt,
        equal=args.eep,
        max_sessions=args.max_sessions,
    )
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
    loading = asyncio.create_task(load_models(args, config, log))
    stopper = asyncio.create_task(stop_requested.wait())
    await asyncio.wait({loading, stopper}, return_when=asyncio.FIRST_COMPLETED)
    if not loading.done():
        loading.cancel()
        print(json.dumps({"stopped": True, "sessions": 0}), flush=True)
        return 0
    stopper.cancel()
    models = loading.result()
    endpoint = ServerEndpoint(models, config)
    from sgi.server.service import StreamServer

    server = StreamServer(endpoint, log=lambda line: print(line, file=sys.stderr, flush=True))
    started = loop.create_future()
    task = asyncio.create_task(server.serve(args.host, args.port, started))
    host, port = await started
    print(json.dumps({"listening": f"{host}:{port}", "models": sorted(models)}), flush=True)
    if stop_requested.is_set():
        server.stop()
    await task
    print(json.dumps({"stopped": True, "sessions": len(server.sessions_closed)}), flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        _check(args)
        return asyncio.run(run(args))
    except SGIError as exc:
        print(f"sgi-server: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
