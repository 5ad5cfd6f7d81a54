"""The server's block caches under one byte budget (issue 15): every model, every datagram size."""

from __future__ import annotations

import threading

import numpy as np
import pytest
from stream_helpers import Network, synthetic_container

from sgi.errors import SGIError
from sgi.transport.session.client import ClientSession
from sgi.transport.session.server import (
    ServedModel,
    ServerConfig,
    ServerEndpoint,
    served_datagram_size,
)
from sgi.transport.streaming import BlockBudget, BlockCache, StreamableModel, channel_key

pytestmark = pytest.mark.timeout(120)

CONFIG = dict(rate=100_000, n_packets=8, max_datagram=1200)


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    container = synthetic_container(tmp_path_factory.mktemp("block-cache"))
    return StreamableModel.from_container("spot", container)


def _cached(served: list[ServedModel]) -> tuple[int, int]:
    """``(blocks, bytes)`` kept by every cache of ``served``, counted from the blocks."""
    blocks = [b for s in served for c in s._caches.values() for b in c._blocks.values()]
    return len(blocks), sum(b.packets.nbytes for b in blocks)


def _first_pass(cache: BlockCache, channel, units: int | None = None) -> int:
    """Compute the blocks of a first pass at ``channel`` as a session asks for them (of
    the first ``units`` units, all if None); their bytes."""
    pending, nbytes = list(range(len(cache.model.units)))[:units], 0
    while pending:
        block = cache.compute(cache.key(pending, channel, False))
        nbytes += block.packets.nbytes
        pending = [u for u in pending if u not in set(block.unit_ids)]
    return nbytes


def test_every_datagram_size_and_channel_stays_within_the_budget(model):
    budget = 32 * 1024
    config = ServerConfig(**CONFIG, block_cache_bytes=budget)
    served = [ServedModel(model, config), ServedModel(model, config)]  # two models, one budget
    sizes = sorted({served_datagram_size(a, config.max_datagram) for a in range(256, 1261)})
    assert len(sizes) >= 15
    channels = [channel_key(0.05, 2.0), channel_key(0.2, 1.25), channel_key(0.45, 4.0)]
    built = 0
    for channel in channels:
        for size in sizes:
            for one in served:
                built += _first_pass(one.cache(size), channel, units=12)
                blocks, nbytes = _cached(served)
                assert nbytes <= budget
                assert nbytes == config.block_budget.nbytes  # the count is the blocks'
                assert blocks == len(config.block_budget)
    assert built > 10 * budget  # without the budget all of it would be kept
    assert _cached(served)[1] > budget // 2  # and the budget is used, not emptied


def test_least_recently_used_goes_first_across_caches(model):
    config = ServerConfig(**CONFIG, block_cache_bytes=8 * 1200 * 4)
    small, large = ServedModel(model, config).cache(400), ServedModel(model, config).cache(1200)
    keys = [(small, small.key(range(i, 40), (0.05, 2.0), False)) for i in range(3)]
    for cache, key in keys:
        cache.compute(key)
    assert all(c.get(k) is not None for c, k in keys)
    kept = keys[0]
    big = []
    for i in range(40):
        kept[0].get(kept[1])  # used all along: stays
        key = large.key(range(i, 40), (0.1, 2.0), False)
        large.compute(key)
        big.append(key)
        assert config.block_budget.nbytes <= config.block_cache_bytes
    assert kept[0].get(kept[1]) is not None
    assert all(c.get(k) is None for c, k in keys[1:])  # not used since: out first
    assert large.get(big[-1]) is not None and large.get(big[0]) is None


def test_a_normal_session_still_gets_cache_hits_after_a_hostile_fill(model):
    config = ServerConfig(**CONFIG, block_cache_bytes=256 * 1024)
    served = ServedModel(model, config)
    endpoint = ServerEndpoint({"spot": served}, config, b"s" * 32)

    def stream(connection_id: int):
        start = 100.0 * connection_id  # one endpoint, its clock going on
        client = ClientSession("spot", start, connection_id=connection_id, max_datagram=1200)
        Network(endpoint, [client], now=start).run(until=start + 60.0)
        assert client.complete
        return served.cache(1200).computed

    first = stream(1)
    assert first >= 2
    assert stream(2) == first  # the second stream's blocks were all hits
    for size in range(256, 1200, 64):  # hostile: every size, several channels
        for loss in (0.0, 0.2, 0.4):
            _first_pass(served.cache(size), channel_key(loss, 2.0), units=12)
    assert _cached([served])[1] <= config.block_cache_bytes
    again = stream(3)  # evicted by the fill: computed once more, then hits again
    assert stream(4) == again


def test_disk_round_trip_loads_within_the_budget(model, tmp_path):
    cache = BlockCache(model, 8, 1141)
    for loss in range(0, 50, 10):
        _first_pass(cache, channel_key(loss / 100, 2.0), units=24)
    assert cache.save(tmp_path / "blocks.npz") == len(cache._blocks) >= 10
    everything = cache.budget.nbytes
    budget = BlockBudget(everything // 3)
    again = BlockCache(model, 8, 1141, budget)
    assert again.load(tmp_path / "blocks.npz") == len(cache._blocks)  # read, then trimmed
    kept = sum(b.packets.nbytes for b in again._blocks.values())
    assert 0 < kept <= everything // 3 and kept == budget.nbytes
    for key, block in again._blocks.items():  # the last saved are kept, and intact
        np.testing.assert_array_equal(block.packets, cache._blocks[key].packets)
    assert list(again._blocks)[-1] == list(cache._blocks)[-1]


def test_threads_computing_at_once_keep_the_count_and_the_bound(model):
    budget = BlockBudget(24 * 1024)
    caches = [BlockCache(model, 8, size, budget) for size in (341, 661, 1141)]
    errors = []

    def work(cache: BlockCache, offset: int):
        try:
            for loss in range(offset, 50, 5):
                _first_pass(cache, channel_key(loss / 100, 1.5), units=16)
                for other in caches:  # the event loop's reads, meanwhile
                    for key in list(other._blocks)[:4]:
                        other.get(key)
        except Exception as error:  # noqa: BLE001 - reported below
            errors.append(error)

    threads = [threading.Thread(target=work, args=(c, i)) for i, c in enumerate(caches)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert not errors
    kept = sum(b.packets.nbytes for c in caches for b in c._blocks.values())
    assert kept <= budget.limit and kept <= budget.nbytes
    assert sum(c.computed for c in caches) * 8 * 341 > 4 * budget.limit


def test_a_budget_smaller_than_a_block_is_refused():
    with pytest.raises(SGIError, match="block cache"):
        ServerConfig(**CONFIG, block_cache_bytes=8 * 1200 - 1)
    assert ServerConfig(**CONFIG).block_budget is not ServerConfig(**CONFIG).block_budget


def test_sgi_server_takes_the_budget_in_mib(tmp_path):
    from sgi.server.cli import _server_config, build_parser
    from sgi.transport.streaming import DEFAULT_BLOCK_CACHE_BYTES

    parser = build_parser()
    default = _server_config(parser.parse_args(["--models", str(tmp_path)]))
    assert default.block_cache_bytes == default.block_budget.limit == DEFAULT_BLOCK_CACHE_BYTES
    args = parser.parse_args(["--models", str(tmp_path), "--block-cache-mb", "3"])
    assert _server_config(args).block_budget.limit == 3 * 2**20
    with pytest.raises(SystemExit):
        parser.parse_args(["--models", str(tmp_path), "--block-cache-mb", "0"])
