"""Reed-Solomon erasure coding across packets: the PET layout of the paper's Fig. 9.

A *transmission block* is ``N`` packets of ``M`` bytes, seen as an ``(N, M)``
byte matrix whose row ``j`` is packet ``j``.  Every column is one codeword of a
shortened Reed-Solomon code over GF(2^8).  Layer ``i`` owns a contiguous range
of columns; in those columns its bytes fill the first ``w_i`` rows (row-major,
zero-padded in the last row) and the remaining ``N - w_i`` rows carry parity.
So any ``w_i`` received packets recover layer ``i`` exactly, whichever they are
(priority encoding transmission, Albanese et al.; Mohr, Riskin and Ladner).

The code is reedsolo's: ``reedsolo.RSCodec(nsym)`` with its defaults (primitive
polynomial 0x11d, generator 2, first consecutive root ``fcr = 0``), systematic,
message first and ``nsym`` parity symbols after it.  A column of ``w`` source
bytes encoded here is byte-identical to ``RSCodec(N - w).encode(column)``; the
tests check it.  reedsolo itself is pure Python and far too slow for whole
blocks, so this module re-implements the same code with numpy:

* the code is linear, so a codeword is ``G^T @ message`` for the systematic
  generator ``G = [I | P]``, and the parity matrix ``P`` is built once per
  ``(w, nsym)`` from the remainders ``x^t mod g(x)``;
* a product ``A @ X`` over GF(256) is evaluated bit-sliced: multiplying by a
  constant is GF(2)-linear, so ``c * x`` is the XOR of ``x * 2^b`` over the set
  bits ``b`` of ``c``.  The eight multiples ``X * 2^b`` of the whole data matrix
  cost seven vectorized "xtime" passes, after which every output row is one
  ``bitwise_xor.reduce`` over a fixed set of rows, on ``uint64`` words;
* erasure decoding solves only for the missing source rows: with ``e`` of them
  lost, an ``e x e`` system from ``e`` received parity rows is inverted once per
  erasure pattern (and cached), and the resulting ``e x w`` matrix is applied
  to all columns at once with the same bit-sliced product.

Checksums are left to the wire layer, which carries one CRC-32 per datagram:
:func:`packet_checksums` computes it and :func:`mark_corrupt_as_lost` turns a
mismatch into an erasure, so a corrupt packet is never decoded as data.
"""

from __future__ import annotations

import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from sgi.errors import FECError

#: Primitive polynomial of GF(2^8), reedsolo's default (x^8 + x^4 + x^3 + x^2 + 1).
GF_PRIMITIVE_POLY = 0x11D

#: Largest codeword length, so the largest number of packets in a block.
MAX_PACKETS = 255


def _build_tables() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    exp = np.zeros(510, dtype=np.uint8)
    log = np.zeros(256, dtype=np.int64)
    x = 1
    for i in range(255):
        exp[i] = x
        log[x] = i
        x <<= 1
        if x & 0x100:
            x ^= GF_PRIMITIVE_POLY
    exp[255:] = exp[:255]
    mul = exp[(log[:, None] + log[None, :]) % 255]
    mul[0, :] = 0
    mul[:, 0] = 0
    for t in (exp, log, mul):
        t.flags.writeable = False
    return exp, log, mul


#: ``GF_EXP[i] = 2^i`` for ``i`` in 0..509 (doubled so sums of two logs index it).
#: ``GF_LOG[x]`` for ``x`` in 1..255 (``GF_LOG[0]`` is meaningless).
#: ``GF_MUL[a, b] = a * b`` in GF(256), ``(256, 256) uint8``.
GF_EXP, GF_LOG, GF_MUL = _build_tables()


def gf_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Elementwise product in GF(256) of two broadcastable ``uint8`` arrays."""
    return GF_MUL[np.asarray(a, dtype=np.uint8), np.asarray(b, dtype=np.uint8)]


def gf_inv(a: np.ndarray) -> np.ndarray:
    """Elementwise multiplicative inverse of nonzero ``uint8`` elements."""
    a = np.asarray(a, dtype=np.uint8)
    if np.any(a == 0):
        raise FECError("0 has no inverse in GF(256)")
    return GF_EXP[(255 - GF_LOG[a]) % 255]


def gf_matrix_inverse(a: np.ndarray) -> np.ndarray:
    """Inverse of a square matrix over GF(256) by Gauss-Jordan elimination.

    Parameters
    ----------
    a : (n, n) uint8

    Returns
    -------
    (n, n) uint8
        ``a^-1``, so that ``gf_matmul(a, a^-1)`` is the identity.

    Raises
    ------
    FECError
        If ``a`` is singular.
    """
    a = np.asarray(a, dtype=np.uint8)
    n = a.shape[0]
    if a.shape != (n, n):
        raise FECError(f"expected a square matrix, got shape {a.shape}")
    work = np.concatenate([a, np.eye(n, dtype=np.uint8)], axis=1)
    for col in range(n):
        nonzero = np.flatnonzero(work[col:, col])
        if nonzero.size == 0:
            raise FECError("matrix is singular over GF(256)")
        pivot = col + nonzero[0]
        if pivot != col:
            work[[col, pivot]] = work[[pivot, col]]
        work[col] = GF_MUL[GF_EXP[255 - GF_LOG[work[col, col]]], work[col]]
        factors = work[:, col].copy()
        factors[col] = 0
        # Row reduction of every other row at once: row ^= factor * pivot_row.
        work ^= GF_MUL[factors[:, None], work[col][None, :]]
    return work[:, n:].copy()


# Schedules of a 255-symbol code can reach megabytes, so keep only recent ones:
# the block's encoders plus the erasure patterns of the last few blocks.
@lru_cache(maxsize=128)
def _xor_schedule(a_bytes: bytes, rows: int, cols: int) -> tuple[np.ndarray, ...]:
    """For each output row, the rows of the bit-sliced operand to XOR together."""
    a = np.frombuffer(a_bytes, dtype=np.uint8).reshape(rows, cols)
    bits = (a[:, None, :] >> np.arange(8, dtype=np.uint8)[None, :, None]) & 1
    # Operand row ``b * cols + j`` holds ``X[j] * 2^b``.
    flat = bits.reshape(rows, 8 * cols).astype(bool)
    return tuple(np.flatnonzero(row) for row in flat)


def _xtime_words(v: np.ndarray) -> np.ndarray:
    """Multiply every byte packed in ``uint64`` words by 2 in GF(256)."""
    high = (v >> np.uint64(7)) & np.uint64(0x0101010101010101)
    return ((v << np.uint64(1)) & np.uint64(0xFEFEFEFEFEFEFEFE)) ^ (high * np.uint64(0x1D))


def gf_matmul(a: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Matrix product ``a @ x`` over GF(256), for many columns at once.

    Parameters
    ----------
    a : (p, q) uint8
        Usually small (a generator or decoding matrix).
    x : (q, C) uint8
        Usually wide (one column per codeword).

    Returns
    -------
    (p, C) uint8
    """
    a = np.ascontiguousarray(a, dtype=np.uint8)
    x = np.asarray(x, dtype=np.uint8)
    p, q = a.shape
    if x.ndim != 2 or x.shape[0] != q:
        raise FECError(f"cannot multiply a {a.shape} matrix by a {x.shape} one")
    c = x.shape[1]
    words = -(-c // 8)
    if p == 0 or q == 0 or c == 0:
        return np.zeros((p, c), dtype=np.uint8)
    padded = np.zeros((q, 8 * words), dtype=np.uint8)
    padded[:, :c] = x
    sliced = np.empty((8, q, words), dtype=np.uint64)
    sliced[0] = padded.view(np.uint64)
    for b in range(1, 8):
        sliced[b] = _xtime_words(sliced[b - 1])
    sliced = sliced.reshape(8 * q, words)
    out = np.zeros((p, words), dtype=np.uint64)
    for r, terms in enumerate(_xor_schedule(a.tobytes(), p, q)):
        if terms.size:
            np.bitwise_xor.reduce(sliced[terms], axis=0, out=out[r])
    return out.view(np.uint8)[:, :c]


@lru_cache(maxsize=256)
def rs_generator_poly(nsym: int) -> np.ndarray:
    """reedsolo's generator ``g(x) = prod_{i<nsym} (x - 2^i)``.

    Returns
    -------
    (nsym + 1,) uint8
        Coefficients, highest degree first (``g[0] == 1``), read-only.
    """
    g = np.ones(1, dtype=np.uint8)
    for i in range(nsym):
        root = GF_EXP[i]
        # (x + root) * g: shift g up one degree and add root * g.
        g = np.concatenate([g, [0]]).astype(np.uint8) ^ np.concatenate(
            [[0], GF_MUL[root, g]]
        ).astype(np.uint8)
    g.flags.writeable = False
    return g


@lru_cache(maxsize=1024)
def rs_parity_matrix(k: int, nsym: int) -> np.ndarray:
    """Parity part ``P`` of the systematic generator ``[I | P]`` of RS(k + nsym, k).

    Row ``j`` is the parity of the unit message ``e_j``: message byte ``j`` is the
    coefficient of ``x^(k-1-j)``, so its parity is ``x^(nsym+k-1-j) mod g(x)``.

    Returns
    -------
    (k, nsym) uint8
        Read-only.  ``parity = P^T @ message`` over GF(256).
    """
    _check_code(k, nsym)
    g = rs_generator_poly(nsym)
    remainders = np.zeros((k, nsym), dtype=np.uint8)
    if nsym:
        r = g[1:].copy()  # x^nsym mod g, since g is monic and -1 == 1
        for t in range(k):
            remainders[t] = r
            top = r[0]
            r = np.concatenate([r[1:], [0]]).astype(np.uint8) ^ GF_MUL[top, g[1:]]
    # remainders[t] is x^(nsym + t) mod g; message row j has t = k - 1 - j.
    p = remainders[::-1].copy()
    p.flags.writeable = False
    return p


def _check_code(k: int, nsym: int) -> None:
    if k < 1 or nsym < 0 or k + nsym > MAX_PACKETS:
        raise FECError(
            f"no Reed-Solomon code with {k} source and {nsym} parity symbols "
            f"(need k >= 1, nsym >= 0, k + nsym <= {MAX_PACKETS})"
        )


def rs_encode(data: np.ndarray, nsym: int) -> np.ndarray:
    """Systematic Reed-Solomon encoding of many columns at once.

    Parameters
    ----------
    data : (k, C) uint8
        Column ``c`` is one message of ``k`` bytes.
    nsym : int
        Parity symbols per column.

    Returns
    -------
    (k + nsym, C) uint8
        Column ``c`` equals ``reedsolo.RSCodec(nsym).encode(bytes(data[:, c]))``.
    """
    data = np.asarray(data, dtype=np.uint8)
    if data.ndim != 2:
        raise FECError(f"expected a (k, C) byte matrix, got shape {data.shape}")
    k = data.shape[0]
    p = rs_parity_matrix(k, nsym)
    out = np.empty((k + nsym, data.shape[1]), dtype=np.uint8)
    out[:k] = data
    out[k:] = gf_matmul(p.T, data)
    return out


@lru_cache(maxsize=256)
def _decoding_plan(k: int, nsym: int, received: bytes) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(missing, used, matrix)``: ``data[missing] = matrix @ codeword[used]``."""
    mask = np.frombuffer(received, dtype=bool)
    missing = np.flatnonzero(~mask[:k])
    e = missing.size
    present_source = np.flatnonzero(mask[:k])
    parity_rows = k + np.flatnonzero(mask[k:])[:e]
    if parity_rows.size < e:
        raise FECError(f"{int(mask.sum())} of {k + nsym} symbols received, need {k}")
    if e == 0:
        return missing, present_source, np.zeros((0, k), dtype=np.uint8)
    p = rs_parity_matrix(k, nsym)
    # Received parity y_q = sum_j P[j, q] d_j.  Split off the known rows:
    # y_q ^ sum_{j present} P[j, q] d_j = sum_{j missing} P[j, q] d_j.
    q = parity_rows - k
    square = p[missing][:, q].T  # (e, e): row = parity equation, col = unknown
    inverse = gf_matrix_inverse(square)
    known = p[present_source][:, q].T  # (e, k - e)
    matrix = np.concatenate([inverse, gf_matmul(inverse, known)], axis=1)
    used = np.concatenate([parity_rows, present_source])
    for t in (missing, used, matrix):
        t.flags.writeable = False
    return missing, used, matrix


def rs_erasure_decode(codewords: np.ndarray, received: np.ndarray, k: int) -> np.ndarray:
    """Recover the ``k`` source rows from any ``k`` received rows of a codeword matrix.

    Parameters
    ----------
    codewords : (n, C) uint8
        Rows at positions where ``received`` is False are ignored (may be garbage).
    received : (n,) bool
    k : int
        Source symbols per column; ``n - k`` is the number of parity symbols.

    Returns
    -------
    (k, C) uint8
        The messages, exactly.

    Raises
    ------
    FECError
        If fewer than ``k`` rows were received.
    """
    codewords = np.asarray(codewords, dtype=np.uint8)
    received = np.asarray(received, dtype=bool)
    n = codewords.shape[0]
    if codewords.ndim != 2 or received.shape != (n,):
        raise FECError(
            f"codewords {codewords.shape} and received mask {received.shape} do not match"
        )
    _check_code(k, n - k)
    if int(received.sum()) < k:
        raise FECError(f"{int(received.sum())} of {n} symbols received, need {k}")
    missing, used, matrix = _decoding_plan(k, n - k, received.tobytes())
    data = codewords[:k].copy()
    if missing.size:
        data[missing] = gf_matmul(matrix, codewords[used])
    return data


# --------------------------------------------------------------------------- layout


def columns_needed(layer_sizes: Sequence[int], source_rows: Sequence[int]) -> np.ndarray:
    """Columns of the block each layer occupies: ``ceil(size_i / w_i)``.

    Parameters
    ----------
    layer_sizes : (l,) int
        Bytes of each layer.
    source_rows : (l,) int
        ``w_i``; 0 means the layer is not sent (it then takes no columns).

    Returns
    -------
    (l,) int64
    """
    sizes = np.asarray(layer_sizes, dtype=np.int64)
    w = np.asarray(source_rows, dtype=np.int64)
    if sizes.shape != w.shape or sizes.ndim != 1:
        raise FECError(f"{sizes.shape} layer sizes but {w.shape} source-row counts")
    if np.any(sizes < 0) or np.any(w < 0):
        raise FECError("layer sizes and source-row counts must be non-negative")
    cols = np.zeros_like(sizes)
    sent = w > 0
    cols[sent] = -(-sizes[sent] // w[sent])
    return cols


@dataclass(frozen=True)
class BlockPlan:
    """Where each layer lives in an ``(n_packets, packet_size)`` block.

    Attributes
    ----------
    n_packets, packet_size : int
        ``N`` and ``M``.
    layer_sizes : tuple of int
        Bytes per layer.
    source_rows : tuple of int
        ``w_i``: packets needed to recover layer ``i`` (0: not sent).
    columns : tuple of int
        Columns per layer, ``ceil(size_i / w_i)``.
    """

    n_packets: int
    packet_size: int
    layer_sizes: tuple[int, ...]
    source_rows: tuple[int, ...]
    columns: tuple[int, ...]

    @property
    def column_offsets(self) -> tuple[int, ...]:
        """First column of each layer (layers are laid out left to right)."""
        return tuple(int(c) for c in np.concatenate([[0], np.cumsum(self.columns)[:-1]]))

    @property
    def parity_rows(self) -> tuple[int, ...]:
        """``N - w_i`` per sent layer (the paper's channel rate ``r_i``), 0 if not sent."""
        return tuple(self.n_packets - w if w else 0 for w in self.source_rows)

    @property
    def used_bytes(self) -> int:
        """Source plus parity bytes actually occupied, ``N * sum(columns)``."""
        return self.n_packets * int(sum(self.columns))


def plan_block(
    layer_sizes: Sequence[int],
    source_rows: Sequence[int],
    n_packets: int,
    packet_size: int,
) -> BlockPlan:
    """Lay layers out in one block so that any ``w_i`` packets recover layer ``i``.

    Parameters
    ----------
    layer_sizes : (l,) int
        Bytes per layer.
    source_rows : (l,) int
        ``w_i`` in ``1..n_packets``, or 0 for a layer that is not sent.
    n_packets : int
        ``N <= 255``.
    packet_size : int
        ``M``, payload bytes per packet.

    Raises
    ------
    FECError
        If a ``w_i`` is out of range or the layers do not fit in ``M`` columns.
    """
    if not 1 <= n_packets <= MAX_PACKETS:
        raise FECError(f"a block has 1..{MAX_PACKETS} packets, not {n_packets}")
    if packet_size < 1:
        raise FECError(f"packet size must be positive, not {packet_size}")
    w = np.asarray(source_rows, dtype=np.int64)
    if np.any(w > n_packets):
        raise FECError(f"source rows {tuple(w.tolist())} exceed {n_packets} packets")
    cols = columns_needed(layer_sizes, source_rows)
    if cols.sum() > packet_size:
        raise FECError(
            f"layers need {int(cols.sum())} columns but packets hold {packet_size} bytes"
        )
    return BlockPlan(
        n_packets=int(n_packets),
        packet_size=int(packet_size),
        layer_sizes=tuple(int(s) for s in layer_sizes),
        source_rows=tuple(int(x) for x in w),
        columns=tuple(int(c) for c in cols),
    )


def pack_block(plan: BlockPlan, layers: Sequence[bytes]) -> np.ndarray:
    """Encode the layers into the block's packets.

    Parameters
    ----------
    plan : BlockPlan
    layers : sequence of bytes-like
        One per layer, of exactly ``plan.layer_sizes[i]`` bytes (unsent layers
        are ignored).

    Returns
    -------
    (N, M) uint8
        Row ``j`` is the payload of packet ``j``.  Unused columns are zero.
    """
    if len(layers) != len(plan.layer_sizes):
        raise FECError(f"plan has {len(plan.layer_sizes)} layers, got {len(layers)}")
    block = np.zeros((plan.n_packets, plan.packet_size), dtype=np.uint8)
    for i, (payload, offset) in enumerate(zip(layers, plan.column_offsets, strict=True)):
        w, cols, size = plan.source_rows[i], plan.columns[i], plan.layer_sizes[i]
        src = np.frombuffer(bytes(payload), dtype=np.uint8)
        if src.size != size:
            raise FECError(f"layer {i} has {src.size} bytes, plan says {size}")
        if w == 0 or cols == 0:
            continue
        message = np.zeros(w * cols, dtype=np.uint8)
        message[:size] = src
        block[:, offset : offset + cols] = rs_encode(message.reshape(w, cols), plan.n_packets - w)
    return block


def unpack_block(
    plan: BlockPlan, packets: np.ndarray, received: np.ndarray
) -> tuple[list[bytes | None], np.ndarray]:
    """Recover every layer that the received packets allow.

    Parameters
    ----------
    plan : BlockPlan
    packets : (N, M) uint8
        Rows of lost packets are ignored.
    received : (N,) bool
        Which packets arrived intact (see :func:`mark_corrupt_as_lost`).

    Returns
    -------
    layers : list of bytes or None
        Layer ``i`` exactly, or None if fewer than ``w_i`` packets arrived or the
        layer was not sent.  An empty layer is always ``b""``.
    decoded : (l,) bool
        ``layers[i] is not None``.
    """
    packets = np.asarray(packets, dtype=np.uint8)
    received = np.asarray(received, dtype=bool)
    if packets.shape != (plan.n_packets, plan.packet_size):
        raise FECError(
            f"expected ({plan.n_packets}, {plan.packet_size}) packets, got {packets.shape}"
        )
    if received.shape != (plan.n_packets,):
        raise FECError(f"expected {plan.n_packets} received flags, got {received.shape}")
    count = int(received.sum())
    out: list[bytes | None] = []
    for i, offset in enumerate(plan.column_offsets):
        w, cols, size = plan.source_rows[i], plan.columns[i], plan.layer_sizes[i]
        if size == 0:
            out.append(b"")
        elif w == 0 or count < w:
            out.append(None)
        else:
            data = rs_erasure_decode(packets[:, offset : offset + cols], received, w)
            out.append(data.tobytes()[:size])
    return out, np.array([x is not None for x in out], dtype=bool)


def packet_checksums(packets: np.ndarray) -> np.ndarray:
    """CRC-32 (zlib's) of every packet payload.

    Parameters
    ----------
    packets : (N, M) uint8

    Returns
    -------
    (N,) uint32
    """
    packets = np.ascontiguousarray(packets, dtype=np.uint8)
    return np.array([zlib.crc32(row) for row in packets], dtype=np.uint32)


def mark_corrupt_as_lost(
    packets: np.ndarray, received: np.ndarray, checksums: np.ndarray
) -> np.ndarray:
    """Received flags with every packet whose CRC-32 does not match turned into an erasure.

    Parameters
    ----------
    packets : (N, M) uint8
    received : (N,) bool
    checksums : (N,) uint32
        The checksums the sender computed with :func:`packet_checksums`.

    Returns
    -------
    (N,) bool
        ``received & (packet_checksums(packets) == checksums)``.
    """
    received = np.asarray(received, dtype=bool)
    checksums = np.asarray(checksums, dtype=np.uint32)
    if checksums.shape != received.shape:
        raise FECError(f"{checksums.shape} checksums for {received.shape} packets")
    return received & (packet_checksums(packets) == checksums)
