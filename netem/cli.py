"""``sgi-netem``: a lossy UDP link between many clients and one server.

Example::

    sgi-netem --listen 127.0.0.1:9001 --upstream 127.0.0.1:9000 --loss 0.05 --burst 2 --seed 1

Every line on stdout is one JSON object: ``{"event": "listening", ...}`` once
bound (with the actual address, so ``--listen H:0`` can be used), then
``{"event": "stats", ...}`` every ``--stats-every`` seconds and
``{"event": "final", ...}`` on SIGINT or SIGTERM, each with, per direction
(``to_server``, ``to_client``), the packets that came in, those forwarded,
``lost`` by the Gilbert-Elliott channel, ``overflow`` (a full queue),
``refused`` (a full flow table), the measured ``loss_rate`` and ``mean_burst``,
and the configured model for comparison.

Each client and each direction has its own channel, all seeded from
``--seed`` (see :mod:`sgi.transport.forwarding`); ``--delay``, ``--jitter`` and
``--rate`` are one-way and apply to both directions, ``--loss-direction``
says which directions lose.

With ``--receivers 0.02,0.1,0.2`` it is a fan-out relay instead (the
multicast-like case, :mod:`sgi.transport.fanout`): one session with the
server, each datagram of it copied to a receiver per listening port (``--listen
H:P`` binds ``P``, ``P+1``, ...; the listening line lists them), receiver ``i``
through its own Gilbert-Elliott channel of loss ``i`` and ``--burst``; the
statistics are per receiver.  Loss only: no delay, jitter or rate.

    sgi-netem --listen 127.0.0.1:9001 --upstream 127.0.0.1:9000 --receivers 0.02,0.2 --burst 2
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import resource
import signal
import sys
from typing import Any

from sgi import __version__
from sgi.errors import SGIError
from sgi.netem.fanout import FanoutProxy
from sgi.netem.proxy import LossyProxy
from sgi.quantities import (
    argument_type,
    number_in,
    parse_duration,
    parse_host_port,
    parse_link_duration,
    parse_rate,
)
from sgi.transport.channel import GilbertElliott
from sgi.transport.fanout import FanoutConfig
from sgi.transport.forwarding import ForwardingConfig, LinkModel

PROG = "sgi-netem"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=PROG,
        description=(
            "Forward UDP both ways between many clients and one server, dropping with "
            "a seeded Gilbert-Elliott channel per client and direction; optional delay, "
            "jitter and rate limit. Prints JSON statistics on exit and every --stats-every."
        ),
    )
    parser.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    parser.add_argument(
        "--listen",
        required=True,
        type=argument_type(parse_host_port, "HOST:PORT"),
        metavar="H:P",
        help="address the clients send to (port 0: a free one, printed in the first JSON line)",
    )
    parser.add_argument(
        "--upstream",
        required=True,
        type=argument_type(parse_host_port, "HOST:PORT"),
        metavar="H:P",
        help="the server's address, where every client's datagrams are forwarded",
    )
    loss = parser.add_mutually_exclusive_group()
    loss.add_argument(
        "--loss",
        type=argument_type(number_in(float, 0.0, 1.0, "a probability"), "probability"),
        default=0.0,
        help="stationary loss rate, e.g. 0.05 (default 0: no loss)",
    )
    loss.add_argument(
        "--gemodel",
        nargs="+",
        metavar="PCT",
        help="netem's 'loss gemodel p [r [1-h [1-k]]]', in percent (tc's defaults for the rest)",
    )
    parser.add_argument(
        "--burst",
        type=float,
        default=None,
        help="mean loss-burst length in packets with --loss (default: independent losses)",
    )
    parser.add_argument(
        "--loss-direction",
        choices=("both", "to-server", "to-client"),
        default="both",
        help="which directions lose packets (default both, each with its own channel)",
    )
    parser.add_argument(
        "--delay",
        type=argument_type(parse_link_duration, "duration"),
        default=0.0,
        help="one-way delay with its unit, e.g. 20ms (a bare number, which tc reads as "
        "microseconds, is refused)",
    )
    parser.add_argument(
        "--jitter",
        type=argument_type(parse_link_duration, "duration"),
        default=0.0,
        help="uniform +-jitter on the delay; reorders datagrams (e.g. 5ms)",
    )
    parser.add_argument(
        "--rate",
        type=argument_type(parse_rate, "rate"),
        default=None,
        help="token-bucket rate per client and direction, e.g. 2Mbit",
    )
    parser.add_argument(
        "--bucket", type=int, default=1500, help="token-bucket depth in bytes (default 1500)"
    )
    parser.add_argument(
        "--limit",
        type=int,
        default=1000,
        help="datagrams held per client and direction; more are overflow drops (default 1000)",
    )
    parser.add_argument("--max-flows", type=int, default=1024, help="clients at once (1024)")
    parser.add_argument(
        "--idle-timeout",
        type=argument_type(parse_duration, "duration"),
        default=60.0,
        help="forget a client after this long without traffic (default 60s)",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of every channel (default 0)")
    parser.add_argument(
        "--receivers",
        metavar="LOSS,LOSS,...",
        help="fan-out relay: one server session copied to a receiver per port, each at its "
        "own loss rate (with --burst), e.g. 0.02,0.1,0.2",
    )
    parser.add_argument(
        "--join-wait",
        type=argument_type(parse_duration, "duration"),
        default=5.0,
        help="with --receivers: how long the first request waits for the other receivers "
        "(default 5s)",
    )
    parser.add_argument(
        "--stats-every",
        type=argument_type(parse_duration, "duration"),
        default=0.0,
        help="print statistics this often (default: only on exit)",
    )
    return parser


def channel_from_args(args: argparse.Namespace) -> GilbertElliott | None:
    """The channel ``--loss/--burst`` or ``--gemodel`` describe; None for no loss."""
    if args.gemodel is not None:
        if args.burst is not None:
            raise SGIError("--burst goes with --loss, not with --gemodel")
        if len(args.gemodel) > 4:
            raise SGIError("--gemodel takes at most 4 numbers: p r 1-h 1-k")
        return GilbertElliott.parse_netem("gemodel " + " ".join(args.gemodel))
    if args.loss == 0.0:
        if args.burst is not None:
            raise SGIError("--burst needs a --loss above 0")
        return None
    burst = 1.0 / (1.0 - args.loss) if args.burst is None else args.burst
    return GilbertElliott.from_loss_and_burst(args.loss, burst)


def fanout_config_from_args(args: argparse.Namespace) -> FanoutConfig:
    """The fan-out relay ``--receivers`` describes; SGIError for options it does not take."""
    for flag, value, default in (
        ("--loss", args.loss, 0.0),
        ("--gemodel", args.gemodel, None),
        ("--delay", args.delay, 0.0),
        ("--jitter", args.jitter, 0.0),
        ("--rate", args.rate, None),
    ):
        if value != default:
            raise SGIError(f"{flag} does not go with --receivers (each receiver's loss is listed)")
    if args.loss_direction == "to-server":
        raise SGIError("--receivers loses toward the receivers: --loss-direction both or to-client")
    try:
        rates = [float(x) for x in args.receivers.split(",")]
    except ValueError:
        raise SGIError(
            f"--receivers takes loss rates like 0.02,0.2, not {args.receivers!r}"
        ) from None
    channels = []
    for loss in rates:
        if not 0.0 <= loss < 1.0:
            raise SGIError(f"--receivers: loss rates must be in [0, 1), got {loss:g}")
        burst = 1.0 / (1.0 - loss) if args.burst is None else args.burst
        channels.append(None if loss == 0 else GilbertElliott.from_loss_and_burst(loss, burst))
    return FanoutConfig(
        tuple(channels),
        return_loss=args.loss_direction == "both",
        join_wait=args.join_wait,
        seed=args.seed,
    )


def config_from_args(args: argparse.Namespace) -> ForwardingConfig | FanoutConfig:
    if args.receivers is not None:
        return fanout_config_from_args(args)
    channel = channel_from_args(args)

    def model(lossy: bool) -> LinkModel:
        return LinkModel(
            channel=channel if lossy else None,
            delay=args.delay,
            jitter=args.jitter,
            rate=args.rate,
            bucket=args.bucket,
            limit=args.limit,
        )

    return ForwardingConfig(
        to_server=model(args.loss_direction in ("both", "to-server")),
        to_client=model(args.loss_direction in ("both", "to-client")),
        max_flows=args.max_flows,
        idle_timeout=args.idle_timeout,
        seed=args.seed,
    )


def _emit(record: dict[str, Any]) -> None:
    sys.stdout.write(json.dumps(record, allow_nan=False) + "\n")
    sys.stdout.flush()


def _allow_descriptors(wanted: int) -> None:
    """Raise the soft open-file limit toward ``wanted``: one upstream socket per client."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft != resource.RLIM_INFINITY and soft < wanted:
        target = wanted if hard == resource.RLIM_INFINITY else min(wanted, hard)
        with contextlib.suppress(ValueError, OSError):
            resource.setrlimit(resource.RLIMIT_NOFILE, (target, hard))


async def run(
    config: ForwardingConfig | FanoutConfig,
    listen: tuple[str, int],
    upstream: tuple[str, int],
    stats_every: float = 0.0,
) -> int:
    """Forward until SIGINT or SIGTERM; print the listening line, stats and the final line.

    A :class:`FanoutConfig` makes it the fan-out relay: ``listen`` is then a
    list of addresses, one per receiver.
    """
    fanout = isinstance(config, FanoutConfig)
    if not fanout:
        _allow_descriptors(config.max_flows + 64)
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    for signum in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(signum, stop.set)
    proxy = (FanoutProxy if fanout else LossyProxy)(config, listen, upstream)
    await proxy.start()
    started = loop.time()
    bound = proxy.listen_addresses if fanout else [proxy.listen_address]
    names = [f"{a[0]}:{a[1]}" for a in bound]
    _emit(
        {
            "event": "listening",
            "listen": names if fanout else names[0],
            "upstream": f"{upstream[0]}:{upstream[1]}",
            "seed": config.seed,
            **({"receivers": config.receivers} if fanout else {}),
        }
    )
    stopping = asyncio.ensure_future(stop.wait())
    try:
        while not stopping.done():
            await asyncio.wait(
                {stopping, proxy.failed},
                timeout=stats_every if stats_every > 0 else None,
                return_when=asyncio.FIRST_COMPLETED,
            )
            if proxy.failed.done():
                break
            if not stopping.done():
                _emit({"event": "stats", "elapsed": loop.time() - started, **proxy.report()})
    finally:
        stopping.cancel()
        failure = proxy.failed.exception() if proxy.failed.done() else None
        await proxy.close()
    _emit({"event": "final", "elapsed": loop.time() - started, **proxy.report()})
    if failure is not None:  # a bug, not bad input: say so and fail
        print(f"{PROG}: forwarding stopped: {failure!r}", file=sys.stderr)
        return 1
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        config = config_from_args(args)
        return asyncio.run(run(config, args.listen, args.upstream, args.stats_every))
    except SGIError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
