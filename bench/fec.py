"""Reed-Solomon erasure-code throughput: common.fec against zfec (and reedsolo) in one run.

    python -m bench.fec [--packets 64] [--source 48] [--size 1200] [--repeats 30]

Throughput is MB/s of *source* data (``k * M`` bytes per block), median over
repeats.  Decoding is timed for two erasure patterns of ``N - k`` lost packets:
``random`` (seeded) and ``worst`` (every loss a source packet, so all ``N - k``
missing rows must be rebuilt), each with the decoding matrix cached (the same
pattern again) and ``cold`` (cache cleared before every repeat, i.e. a fresh
``e x e`` inversion per block).  zfec uses a different (Vandermonde-derived)
code, so only speed is compared; correctness of both is checked on every run.
reedsolo (pure Python) is timed on a few columns and scaled.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np
import reedsolo

from sgi.transport import fec


def _median_seconds(fn, repeats: int, before=None) -> float:
    fn()  # warm-up (tables, caches, allocator)
    times = []
    for _ in range(repeats):
        if before is not None:
            before()
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def _clear_decoder_caches() -> None:
    """Forget every erasure pattern's matrix and XOR schedule, as for a new pattern."""
    fec._decoding_plan.cache_clear()
    fec._xor_schedule.cache_clear()


def _rate(source_bytes: int, seconds: float) -> float:
    return round(source_bytes / seconds / 1e6, 2)


def run(n: int, k: int, size: int, repeats: int, seed: int, reedsolo_columns: int) -> dict:
    import zfec

    rng = np.random.default_rng(seed)
    nsym = n - k
    data = rng.integers(0, 256, (k, size), dtype=np.uint8)
    source_bytes = k * size
    result: dict = {
        "config": {
            "packets": n,
            "source_packets": k,
            "packet_size": size,
            "repeats": repeats,
            "seed": seed,
            "zfec": zfec.__version__,
            "numpy": np.__version__,
        },
        "unit": "MB/s of source data (1e6 bytes/s), median over repeats",
    }

    # ----------------------------------------------------------------- encode
    codewords = fec.rs_encode(data, nsym)
    blocks = tuple(data[j].tobytes() for j in range(k))
    encoder = zfec.Encoder(k, n)
    parity_nums = tuple(range(k, n))
    zfec_parity = encoder.encode(blocks, parity_nums)
    ours_enc = _median_seconds(lambda: fec.rs_encode(data, nsym), repeats)
    zfec_enc = _median_seconds(lambda: encoder.encode(blocks, parity_nums), repeats)
    result["encode"] = {
        "ours": _rate(source_bytes, ours_enc),
        "zfec": _rate(source_bytes, zfec_enc),
        "ratio_ours_over_zfec": round(zfec_enc / ours_enc, 3),
    }

    # ----------------------------------------------------------------- decode
    zfec_all = list(blocks) + list(zfec_parity)
    decoder = zfec.Decoder(k, n)
    patterns = {
        "random": np.sort(rng.choice(n, nsym, replace=False)),
        "worst": np.arange(nsym),
    }
    result["decode"] = {}
    for name, lost in patterns.items():
        received = np.ones(n, dtype=bool)
        received[lost] = False
        garbled = codewords.copy()
        garbled[lost] = 0
        if not np.array_equal(fec.rs_erasure_decode(garbled, received, k), data):
            raise AssertionError(f"common.fec failed to decode the {name} pattern")
        nums = tuple(int(i) for i in np.flatnonzero(received)[:k])
        shares = tuple(zfec_all[i] for i in nums)
        if b"".join(decoder.decode(shares, nums)) != data.tobytes():
            raise AssertionError(f"zfec failed to decode the {name} pattern")

        def ours(garbled=garbled, received=received):
            return fec.rs_erasure_decode(garbled, received, k)

        ours_cached = _median_seconds(ours, repeats)
        ours_cold = _median_seconds(ours, repeats, before=_clear_decoder_caches)
        zfec_dec = _median_seconds(
            lambda shares=shares, nums=nums: decoder.decode(shares, nums), repeats
        )
        result["decode"][name] = {
            "lost_source_packets": int((lost < k).sum()),
            "ours_cached_matrix": _rate(source_bytes, ours_cached),
            "ours_cold": _rate(source_bytes, ours_cold),
            "zfec": _rate(source_bytes, zfec_dec),
            "ratio_cached_over_zfec": round(zfec_dec / ours_cached, 3),
            "ratio_cold_over_zfec": round(zfec_dec / ours_cold, 3),
        }

    # ------------------------------------------------- reedsolo, a few columns
    codec = reedsolo.RSCodec(nsym)
    cols = min(reedsolo_columns, size)
    columns = [data[:, c].tobytes() for c in range(cols)]
    t0 = time.perf_counter()
    encoded = [codec.encode(col) for col in columns]
    rs_enc = time.perf_counter() - t0
    lost = [int(i) for i in patterns["random"]]
    damaged = []
    for cw in encoded:
        cw = bytearray(cw)
        for i in lost:
            cw[i] = 0
        damaged.append(cw)
    t0 = time.perf_counter()
    decoded = [codec.decode(cw, erase_pos=lost)[0] for cw in damaged]
    rs_dec = time.perf_counter() - t0
    if [bytes(d) for d in decoded] != columns:
        raise AssertionError("reedsolo failed to decode")
    if [bytes(e) for e in encoded] != [codewords[:, c].tobytes() for c in range(cols)]:
        raise AssertionError("reedsolo's codewords differ from common.fec's")
    result["reedsolo_pure_python"] = {
        "columns_timed": cols,
        "encode": _rate(k * cols, rs_enc),
        "decode_random": _rate(k * cols, rs_dec),
    }

    target = 1.0 / 3.0
    ratios = [result["encode"]["ratio_ours_over_zfec"]] + [
        d["ratio_cold_over_zfec"] for d in result["decode"].values()
    ]
    result["target_ratio"] = round(target, 3)
    result["meets_target"] = bool(min(ratios) >= target)
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.fec", description=__doc__.split("\n")[0])
    parser.add_argument("--packets", type=int, default=64, help="N, packets per block")
    parser.add_argument("--source", type=int, default=48, help="k, source packets")
    parser.add_argument("--size", type=int, default=1200, help="M, bytes per packet")
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--reedsolo-columns", type=int, default=20)
    args = parser.parse_args(argv)
    print(
        f"bench.fec: N={args.packets} k={args.source} M={args.size}, {args.repeats} repeats",
        file=sys.stderr,
    )
    out = run(args.packets, args.source, args.size, args.repeats, args.seed, args.reedsolo_columns)
    json.dump(out, sys.stdout, indent=2)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
