"""Every parser a peer's bytes or a file reach, fuzzed: it parses or raises SGIError.

The fast version of the campaign (``python -m bench.reliability --inputs N``
runs the long one): each target gets a few thousand seeded mutants of its
corpus (tests/corpus/<target>/) in a worker process of its own, with a
per-input time limit and the memory target (no input of <= 64 KB takes the
process above 256 MB).  The decode targets (a JPEG 2000 decode an input) get
fewer.  Every corpus file, the regression inputs of fixed crashes included,
goes through its target here too.
"""

from __future__ import annotations

import random

import pytest
from fuzz.mutate import MAX_INPUT, generate, msgpack_tree
from fuzz.run import run_target
from fuzz.targets import CORPUS, SELFTEST, TARGETS, fix_crcs

from sgi.errors import SGIError

pytestmark = pytest.mark.timeout(300)

FAST_INPUTS = 3000
DECODE_INPUTS = 25


@pytest.mark.parametrize("name", sorted(TARGETS))
def test_target_parses_or_raises_the_project_error(name, tmp_path):
    target = TARGETS[name]
    inputs = DECODE_INPUTS if target.cost == "decode" else FAST_INPUTS
    result = run_target(name, inputs, seed=1, failures=tmp_path)
    assert result["failures"] == []
    assert (result["crashes"], result["hangs"], result["over_memory"]) == (0, 0, 0)
    assert result["inputs"] == inputs
    assert result["peak_rss_mb"] < 256
    # The mutants reach the parser's insides: some are refused, some accepted
    # (a session target refuses by counting, never by raising).
    assert result["rejected"] < inputs
    assert (result["rejected"] == 0) if target.strict else (result["rejected"] > 0)


@pytest.mark.parametrize("name", sorted(TARGETS))
def test_every_corpus_input_holds_the_invariant(name):
    target = TARGETS[name]
    corpus = target.corpus()
    assert corpus, f"no seeds in {target.corpus_dir}"
    for data in corpus:
        assert len(data) <= MAX_INPUT
        try:
            target.run(data)
        except SGIError:
            pass


KNOWN = [(name, p) for name, t in sorted(TARGETS.items()) for p in t.known()]


@pytest.mark.xfail(
    reason="open findings reported to the lead; rename known-* to regress-* once fixed"
)
@pytest.mark.parametrize(("name", "path"), KNOWN, ids=[f"{n}-{p.stem}" for n, p in KNOWN])
def test_known_crashes_are_still_open(name, path):
    try:
        TARGETS[name].run(path.read_bytes())
    except SGIError:
        pass


def test_the_seeds_are_accepted_and_the_corpus_is_small():
    for name, target in TARGETS.items():
        seeds = sorted(target.corpus_dir.glob("seed-*.bin"))
        assert seeds, name
        target.run(seeds[0].read_bytes())  # a real datagram, manifest or file: it parses
    total = sum(p.stat().st_size for p in CORPUS.rglob("*.bin"))
    assert total < 1 << 20


def test_runner_catches_a_crash_a_hang_and_a_memory_hog(tmp_path):
    # The self-test target's seeds 1, 2, 3 crash, hang and allocate 300 MB.
    result = run_target(SELFTEST.name, 8, seed=0, time_limit=3.0, failures=tmp_path)
    kinds = {(f["kind"], f["index"]) for f in result["failures"] if "index" in f}
    assert {("crash", 1), ("hang", 2), ("over_memory", 3)} <= kinds
    assert result["inputs"] == 8
    assert result["peak_rss_mb"] > 256
    saved = {f["kind"]: f["saved"] for f in result["failures"]}
    assert open(saved["crash"], "rb").read() == b"crash"
    assert open(saved["hang"], "rb").read() == b"hang"


def test_mutants_are_reproducible_and_bounded():
    corpus = [b"\x00" * 100, b"abc" * 50]
    first = list(generate(corpus, 5, 500))
    assert first == list(generate(corpus, 5, 500))
    assert first[:2] == corpus
    assert first != list(generate(corpus, 6, 500))
    assert all(len(d) <= MAX_INPUT for d in generate([bytes(MAX_INPUT)], 1, 300))
    assert len(set(first)) > 400


def test_msgpack_tree_edits_keep_it_msgpack():
    import msgpack

    rng = random.Random(0)
    data = bytearray(msgpack.packb({"a": [1, 2, {"b": "x"}], "c": b"\x00"}))
    changed = 0
    for _ in range(200):
        out = msgpack_tree(rng, bytearray(data), [])
        msgpack.unpackb(bytes(out), strict_map_key=False)
        changed += out != data
    assert changed > 150


def test_fix_crcs_makes_a_mutated_file_pass_its_crcs():
    from sgi.codec.container import Container

    sgi = TARGETS["container"].corpus()[0]
    damaged = bytearray(sgi)
    damaged[len(sgi) - 100] ^= 0x10  # in the last section
    with pytest.raises(SGIError, match="CRC"):
        Container.parse(bytes(damaged))
    fixed = Container.parse(fix_crcs(bytes(damaged)))
    assert fixed.header == Container.parse(sgi).header
