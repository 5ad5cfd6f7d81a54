"""A seeded mutation fuzzer: every input is a function of ``(seed, index)`` and the corpus.

:func:`generate` yields inputs made from the seed corpus by one to four
stacked mutations drawn from :data:`BYTE_MUTATIONS` (and any the target adds,
such as :func:`msgpack_tree`): bit flips, interesting bytes, truncations,
insertions, deletions, duplications, splices with another seed, and edits of
what looks like a length field (u8/u16/u32, either endianness, set to 0, 1,
the buffer's length +- 1, a power of two, all ones).  Inputs are capped at
:data:`MAX_INPUT` bytes (64 KB: the memory target's input size).
"""

from __future__ import annotations

import random
from collections.abc import Callable, Iterator, Sequence

import msgpack

#: Largest input a mutation may produce (bytes).
MAX_INPUT = 64 * 1024

Mutation = Callable[[random.Random, bytearray, Sequence[bytes]], bytearray]

_INTERESTING_BYTES = (0x00, 0x01, 0x7F, 0x80, 0xFF, 0xFE, 0x40, 0x20)
_INTERESTING_INTS = (0, 1, 2, 3, 7, 8, 16, 31, 32, 64, 127, 128, 255, 256, 1023, 1024, 4095, 4096)
_INTERESTING_INTS += (8191, 8192, 8193, 16384, 32767, 32768, 65535, 65536, 1 << 20, 1 << 24)
_INTERESTING_INTS += ((1 << 31) - 1, 1 << 31, (1 << 32) - 1)


def _flip_bit(rng, data, _):
    if data:
        i = rng.randrange(len(data))
        data[i] ^= 1 << rng.randrange(8)
    return data


def _set_byte(rng, data, _):
    if data:
        data[rng.randrange(len(data))] = rng.choice(_INTERESTING_BYTES + (rng.randrange(256),))
    return data


def _truncate(rng, data, _):
    return data[: rng.randrange(len(data) + 1)]


def _delete(rng, data, _):
    if data:
        i = rng.randrange(len(data))
        del data[i : i + rng.choice((1, 2, 4, rng.randrange(1, 64)))]
    return data


def _insert(rng, data, _):
    i = rng.randrange(len(data) + 1)
    n = rng.choice((1, 2, 4, 8, rng.randrange(1, 256)))
    fill = rng.choice((bytes(n), b"\xff" * n, rng.randbytes(n)))
    data[i:i] = fill
    return data


def _duplicate(rng, data, _):
    if data:
        i = rng.randrange(len(data))
        j = min(len(data), i + rng.randrange(1, 512))
        k = rng.randrange(len(data) + 1)
        data[k:k] = data[i:j]
    return data


def _splice(rng, data, corpus):
    other = rng.choice(corpus)
    if not other:
        return data
    i = rng.randrange(len(data) + 1)
    j = rng.randrange(len(other) + 1)
    return data[:i] + bytearray(other[j:])


def _overwrite_from(rng, data, corpus):
    other = rng.choice(corpus)
    if not data or not other:
        return data
    n = rng.randrange(1, min(len(other), 64) + 1)
    j = rng.randrange(len(other) - n + 1)
    i = rng.randrange(len(data))
    data[i : i + n] = other[j : j + n]
    return data


def _length_field(rng, data, _):
    """Write an interesting integer where a length or count might be."""
    width = rng.choice((1, 2, 2, 4, 4))
    if len(data) < width:
        return data
    i = rng.randrange(len(data) - width + 1)
    limit = 1 << (8 * width)
    old = int.from_bytes(data[i : i + width], "big")
    value = rng.choice(
        (
            *_INTERESTING_INTS,
            len(data),
            len(data) - 1,
            len(data) + 1,
            old + 1,
            old - 1,
            old * 2,
            old // 2,
            limit - 1,
        )
    )
    order = rng.choice(("big", "big", "little"))
    data[i : i + width] = (value % limit).to_bytes(width, order)
    return data


BYTE_MUTATIONS: tuple[Mutation, ...] = (
    _flip_bit,
    _flip_bit,
    _set_byte,
    _truncate,
    _delete,
    _insert,
    _duplicate,
    _splice,
    _overwrite_from,
    _length_field,
    _length_field,
)


# --------------------------------------------------------------------------- msgpack trees


def _mutate_value(rng: random.Random, value):
    """A changed copy of one msgpack value (the kind may change too)."""
    choice = rng.randrange(10)
    if choice == 0:
        return rng.choice(
            (None, True, False, 0, -1, 1.5, float("nan"), float("inf"), "", b"", [], {})
        )
    if isinstance(value, bool) or choice == 1:
        return rng.choice((not value, 0, 1, "true", None))
    if isinstance(value, int):
        return rng.choice(
            (*_INTERESTING_INTS, -value, value + 1, value - 1, value * 2, -(1 << 63), (1 << 64) - 1)
        )
    if isinstance(value, float):
        return rng.choice((-value, value * 1e300, 0.0, -0.0, float("nan"), float("-inf"), 1e-320))
    if isinstance(value, str):
        return rng.choice(("", value * 2, value[:-1], "\u00e9" + value, "x" * 300, "sections"))
    if isinstance(value, bytes):
        return rng.choice(
            (b"", value[: len(value) // 2], value + rng.randbytes(8), bytes(len(value)))
        )
    if isinstance(value, list):
        out = list(value)
        if out and rng.random() < 0.5:
            i = rng.randrange(len(out))
            if rng.random() < 0.5:
                del out[i]
            else:
                out.insert(rng.randrange(len(out) + 1), out[i])
        else:
            out.append(rng.choice((0, -1, "x", [], [0, 0, 0])))
        return out
    if isinstance(value, dict):
        out = dict(value)
        if out and rng.random() < 0.6:
            del out[rng.choice(list(out))]
        else:
            out[rng.choice(("extra", "sections", "layers", 0, b"k"))] = rng.choice((0, [], {}, "v"))
        return out
    return None


def _leaves(value, path=()):
    yield path, value
    if isinstance(value, dict):
        for k, v in value.items():
            yield from _leaves(v, (*path, k))
    elif isinstance(value, list):
        for i, v in enumerate(value):
            yield from _leaves(v, (*path, i))


def mutate_tree(rng: random.Random, tree, edits: int = 1):
    """``tree`` (msgpack values) with ``edits`` values, chosen uniformly among all, changed."""
    for _ in range(edits):
        nodes = list(_leaves(tree))
        path, value = rng.choice(nodes)
        new = _mutate_value(rng, value)
        if not path:
            tree = new
            continue
        parent = tree
        for key in path[:-1]:
            parent = parent[key]
        parent[path[-1]] = new
    return tree


def msgpack_tree(rng: random.Random, data: bytearray, _corpus) -> bytearray:
    """If ``data`` is one msgpack value, change one to three of its values and re-encode it."""
    try:
        tree = msgpack.unpackb(bytes(data), raw=False, strict_map_key=False)
    except Exception:  # not msgpack (any more): leave it to the byte mutations
        return data
    tree = mutate_tree(rng, tree, rng.choice((1, 1, 2, 3)))
    try:
        return bytearray(msgpack.packb(tree, use_bin_type=True))
    except Exception:  # e.g. an int beyond 64 bits
        return data


# --------------------------------------------------------------------------- the stream


def mutate(
    rng: random.Random,
    seed: bytes,
    corpus: Sequence[bytes],
    extra: Sequence[Mutation] = (),
    max_size: int = MAX_INPUT,
) -> bytes:
    """One mutant of ``seed``: one to four stacked mutations from the byte set and ``extra``."""
    data = bytearray(seed)
    pool = BYTE_MUTATIONS + tuple(extra) * 3
    for _ in range(rng.choice((1, 1, 1, 2, 2, 3, 4))):
        data = rng.choice(pool)(rng, data, corpus)
        if len(data) > max_size:
            del data[max_size:]
    return bytes(data)


def generate(
    corpus: Sequence[bytes],
    seed: int,
    count: int,
    extra: Sequence[Mutation] = (),
    max_size: int = MAX_INPUT,
) -> Iterator[bytes]:
    """``count`` inputs: the corpus itself first, then mutants, all from ``random.Random(seed)``.

    Input ``i`` depends only on ``(corpus, seed, i)``: a failure is
    reproduced by regenerating the stream up to its index.
    """
    if not corpus:
        raise ValueError("a fuzz target needs at least one seed input")
    rng = random.Random(seed)
    for i in range(count):
        if i < len(corpus):
            yield bytes(corpus[i])[:max_size]
        else:
            yield mutate(rng, rng.choice(corpus), corpus, extra, max_size)
