"""Rebuild the seed corpus from real files and the datagrams of a real stream.

``python tests/fuzz/make_corpus.py [--sgi spot.sgi]``

* The ``.sgi``: Spot encoded by ``sgi encode`` as the streaming tests encode it
  (:data:`stream_helpers.SPOT_ENCODE`, 3 layers, 64/64/128 pixels, 32-pixel
  tiles), unless ``--sgi`` names files (the committed corpus: today's compact
  file, version 3, streamed, and a full version-1 file of the same encode).
* The datagrams: the real server endpoint streams that model to real client
  sessions (the sans-I/O state machines of :mod:`sgi.transport.session`, on
  :class:`stream_helpers.Network`'s explicit clock) at 10 % loss both ways,
  plus a request for an unknown model; every datagram either side parses is
  captured, and a few of each type (the first, the last, the longest, the
  shortest) are kept.

Seeds are written as ``seed-*.bin``; regression inputs (``regress-*.bin``,
inputs that once crashed) are left alone.  Total size stays well below 1 MB.
"""

from __future__ import annotations

import argparse
import random
import sys
import tempfile
from collections import defaultdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fuzz.targets import (  # noqa: E402
    CONTEXT,
    CORPUS,
    TARGETS,
    frame_payload,
    records_input,
    units_input,
)

_TYPE_TARGETS = {
    1: "request",
    2: "challenge",
    3: "echo",
    4: "manifest_chunk",
    5: "data",
    6: "report",
    7: "close",
    8: "close_ack",
    9: "error",
}


def capture_stream(model) -> list[bytes]:
    """Every datagram either side parsed while ``model`` streamed to four clients at 10 % loss."""
    from stream_helpers import Network

    from sgi.transport import wire
    from sgi.transport.session.client import ClientSession
    from sgi.transport.session.server import ServerConfig, ServerEndpoint

    seen: list[bytes] = []
    real_parse = wire.parse_datagram

    def recording(data):
        seen.append(bytes(data))
        return real_parse(data)

    wire.parse_datagram = recording
    try:
        endpoint = ServerEndpoint(
            {"spot": model}, ServerConfig(rate=200_000, n_packets=8, max_datagram=600), b"k" * 32
        )
        clients = [
            ClientSession("spot", 0.0, connection_id=100 + i, max_datagram=600, deadline=30.0)
            for i in range(2)
        ]
        clients.append(ClientSession("nosuch", 0.0, connection_id=999, deadline=5.0))
        clients.append(
            ClientSession("spot", 0.0, connection_id=300, max_datagram=600, repair=False)
        )
        rng = random.Random(7)
        Network(
            endpoint,
            clients,
            lose_down=lambda i: rng.random() < 0.1,
            lose_up=lambda i: i > 3 and rng.random() < 0.1,
        ).run(until=60.0)
    finally:
        wire.parse_datagram = real_parse
    return seen


def pick(datagrams: list[bytes], k: int = 6) -> list[bytes]:
    """A few distinct datagrams: first, last, longest, shortest, then evenly spaced ones."""
    chosen: list[bytes] = []
    for d in (datagrams[0], datagrams[-1], max(datagrams, key=len), min(datagrams, key=len)):
        if d not in chosen:
            chosen.append(d)
    step = max(1, len(datagrams) // k)
    for d in datagrams[::step]:
        if len(chosen) >= k:
            break
        if d not in chosen:
            chosen.append(d)
    return chosen


def _write(folder: Path, items: list[bytes]) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for old in folder.glob("seed-*.bin"):
        old.unlink()
    for i, data in enumerate(items):
        (folder / f"seed-{i:02d}.bin").write_bytes(data)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--sgi",
        type=Path,
        nargs="+",
        help=".sgi files, the first streamed, all container seeds (default: encode Spot)",
    )
    args = parser.parse_args(argv)

    from sgi.codec.container import Container
    from sgi.transport.streaming import StreamableModel

    with tempfile.TemporaryDirectory() as scratch:
        paths = args.sgi
        if paths is None:
            from stream_helpers import encode_spot

            paths = [encode_spot(Path(scratch))]
        files = [p.read_bytes() for p in paths]
    sgi_bytes = files[0]
    container = Container.parse(sgi_bytes)
    model = StreamableModel.from_container("spot", container)

    CONTEXT.mkdir(parents=True, exist_ok=True)
    (CONTEXT / "manifest.bin").write_bytes(model.manifest)
    (CONTEXT / "units.bin").write_bytes(b"".join(u.data for u in model.units))

    by_type: dict[int, list[bytes]] = defaultdict(list)
    captured = capture_stream(model)
    for d in captured:
        by_type[d[3]].append(d)
    whole = []
    for ptype, name in _TYPE_TARGETS.items():
        chosen = pick(by_type[ptype]) if by_type[ptype] else []
        if not chosen:
            raise SystemExit(f"the stream had no {name} datagram")
        _write(CORPUS / name, [frame_payload(d) for d in chosen])
        whole += chosen[:2]
    _write(CORPUS / "datagram", whole)

    # The sessions: client 100's datagrams each way, in order, cut to fit 60 kB.
    mine = [d for d in captured if int.from_bytes(d[5:13], "big") == 100]
    down = [d for d in mine if d[3] in (2, 4, 5, 7, 8, 9)]
    up = [d for d in mine if d[3] in (1, 3, 6, 7, 8)]
    for name, seq in (("client_session", down), ("server_endpoint", up)):
        seeds = []
        for cut in (len(seq), 12, 4):
            records, size = [], 0
            for d in seq[:cut]:
                if size + len(d) + 3 > 60_000:
                    break
                records.append((0, d))
                size += len(d) + 3
            seeds.append(records_input(records))
        _write(CORPUS / name, seeds)

    _write(CORPUS / "manifest", [model.manifest])
    _write(CORPUS / "container", files)
    _write(CORPUS / "container_crc", files)

    units = [u.data for u in model.units]
    n = len(units)
    rng = random.Random(3)
    # Everything; then the side units and main headers (tile < 0) with some tile-parts.
    always = [u.tile < 0 for u in model.units]
    presents = [
        [True] * n,
        [a or i % 2 == 0 for i, a in enumerate(always)],
        [a or rng.random() < 0.7 for a in always],
        [a and u.layer == 0 or u.layer == 0 for a, u in zip(always, model.units, strict=True)],
    ]
    _write(CORPUS / "jp2k_units", [units_input(p, units) for p in presents])

    total = sum(p.stat().st_size for p in CORPUS.rglob("*.bin"))
    print(
        f"corpus: {len(list(CORPUS.rglob('*.bin')))} files, {total} bytes, {len(TARGETS)} targets"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
