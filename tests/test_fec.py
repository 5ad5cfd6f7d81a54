"""Reed-Solomon across packets: same code as reedsolo, exact erasure recovery, PET layout."""

from itertools import combinations

import numpy as np
import pytest
import reedsolo

from sgi.errors import FECError
from sgi.transport import fec


def naive_gf_matmul(a, x):
    """Reference product over GF(256): one table lookup per term, XOR-summed."""
    return np.bitwise_xor.reduce(fec.GF_MUL[a[:, :, None], x[None, :, :]], axis=1)


def test_field_tables_form_gf256():
    nonzero = np.arange(1, 256, dtype=np.uint8)
    # 2 generates the multiplicative group: 255 distinct powers.
    assert np.unique(fec.GF_EXP[:255]).size == 255
    assert np.all(fec.gf_mul(nonzero, fec.gf_inv(nonzero)) == 1)
    assert np.array_equal(fec.GF_MUL, fec.GF_MUL.T)
    rng = np.random.default_rng(0)
    a, b, c = rng.integers(0, 256, (3, 1000), dtype=np.uint8)
    assert np.array_equal(fec.gf_mul(fec.gf_mul(a, b), c), fec.gf_mul(a, fec.gf_mul(b, c)))
    # Distributivity over XOR, the field's addition.
    assert np.array_equal(fec.gf_mul(a, b ^ c), fec.gf_mul(a, b) ^ fec.gf_mul(a, c))
    # Same field as reedsolo's default tables.
    codec = reedsolo.RSCodec(4)
    assert list(fec.GF_EXP[:255]) == list(codec.gf_exp[:255])


@pytest.mark.parametrize("nsym", [1, 2, 16, 100, 254])
def test_generator_polynomial_is_reedsolos(nsym):
    assert list(fec.rs_generator_poly(nsym)) == list(reedsolo.rs_generator_poly(nsym))


@pytest.mark.parametrize(("k", "nsym"), [(1, 1), (4, 3), (48, 16), (100, 155), (239, 16), (1, 254)])
def test_codewords_are_byte_identical_to_reedsolo(k, nsym):
    rng = np.random.default_rng(k * 1000 + nsym)
    data = rng.integers(0, 256, (k, 5), dtype=np.uint8)
    data[:, 0] = 0  # the all-zero message
    data[:, 1] = 255
    ours = fec.rs_encode(data, nsym)
    assert ours.shape == (k + nsym, 5)
    codec = reedsolo.RSCodec(nsym)
    for c in range(data.shape[1]):
        assert bytes(ours[:, c]) == bytes(codec.encode(bytes(data[:, c])))


def test_no_parity_is_the_identity():
    data = np.arange(30, dtype=np.uint8).reshape(10, 3)
    assert np.array_equal(fec.rs_encode(data, 0), data)


@pytest.mark.parametrize("shape", [(1, 1, 1), (3, 5, 7), (16, 48, 1200), (5, 9, 13), (2, 2, 0)])
def test_bit_sliced_matmul_equals_table_product(shape):
    p, q, c = shape
    rng = np.random.default_rng(sum(shape))
    a = rng.integers(0, 256, (p, q), dtype=np.uint8)
    a[0, :] = 0  # an all-zero row must give zeros
    x = rng.integers(0, 256, (q, c), dtype=np.uint8)
    assert np.array_equal(fec.gf_matmul(a, x), naive_gf_matmul(a, x))


def test_matrix_inverse():
    rng = np.random.default_rng(3)
    for n in (1, 2, 7, 40):
        while True:
            a = rng.integers(0, 256, (n, n), dtype=np.uint8)
            try:
                inv = fec.gf_matrix_inverse(a)
                break
            except FECError:
                continue
        assert np.array_equal(fec.gf_matmul(a, inv), np.eye(n, dtype=np.uint8))
        assert np.array_equal(fec.gf_matmul(inv, a), np.eye(n, dtype=np.uint8))
    singular = np.array([[1, 2], [2, 4]], dtype=np.uint8)  # row 2 = 2 * row 1
    with pytest.raises(FECError, match="singular"):
        fec.gf_matrix_inverse(singular)


def test_every_erasure_pattern_of_a_small_code_decodes():
    n, k = 7, 4
    rng = np.random.default_rng(4)
    data = rng.integers(0, 256, (k, 11), dtype=np.uint8)
    codewords = fec.rs_encode(data, n - k)
    for kept in combinations(range(n), k):
        received = np.zeros(n, dtype=bool)
        received[list(kept)] = True
        garbled = np.where(received[:, None], codewords, 0xAA)
        assert np.array_equal(fec.rs_erasure_decode(garbled, received, k), data), kept
    received = np.zeros(n, dtype=bool)
    received[: k - 1] = True
    with pytest.raises(FECError, match="3 of 7 symbols received, need 4"):
        fec.rs_erasure_decode(codewords, received, k)


@pytest.mark.parametrize(("n", "k"), [(64, 48), (255, 200), (255, 1), (10, 10)])
def test_random_erasures_of_large_codes_decode(n, k):
    rng = np.random.default_rng(n + k)
    data = rng.integers(0, 256, (k, 37), dtype=np.uint8)
    codewords = fec.rs_encode(data, n - k)
    for _ in range(5):
        received = np.zeros(n, dtype=bool)
        received[rng.choice(n, k, replace=False)] = True
        garbled = np.where(received[:, None], codewords, rng.integers(0, 256, codewords.shape))
        assert np.array_equal(fec.rs_erasure_decode(garbled, received, k), data)


def test_erasure_decoding_agrees_with_reedsolo():
    n, k = 20, 12
    rng = np.random.default_rng(5)
    data = rng.integers(0, 256, (k, 1), dtype=np.uint8)
    codeword = fec.rs_encode(data, n - k)[:, 0]
    lost = [0, 3, 4, 11, 12, 19, 7, 8]
    received = np.ones(n, dtype=bool)
    received[lost] = False
    damaged = codeword.copy()
    damaged[lost] = 0
    theirs, _, _ = reedsolo.RSCodec(n - k).decode(bytes(damaged), erase_pos=lost)
    ours = fec.rs_erasure_decode(damaged[:, None], received, k)[:, 0]
    assert bytes(ours) == bytes(theirs) == bytes(data[:, 0])


def test_columns_needed():
    assert fec.columns_needed([100, 100, 0, 7], [10, 7, 3, 0]).tolist() == [10, 15, 0, 0]


def random_layers(rng, sizes):
    return [rng.integers(0, 256, s, dtype=np.uint8).tobytes() for s in sizes]


def test_any_w_packets_recover_a_layer_and_w_minus_1_do_not():
    n, m = 12, 40
    sizes, w = [30, 55, 70], [3, 6, 9]
    plan = fec.plan_block(sizes, w, n, m)
    assert plan.columns == (10, 10, 8)
    assert plan.column_offsets == (0, 10, 20)
    assert plan.parity_rows == (9, 6, 3)
    rng = np.random.default_rng(6)
    layers = random_layers(rng, sizes)
    block = fec.pack_block(plan, layers)
    assert block.shape == (n, m)
    assert np.all(block[:, sum(plan.columns) :] == 0)
    for count in range(n + 1):
        for _ in range(4):
            received = np.zeros(n, dtype=bool)
            received[rng.choice(n, count, replace=False)] = True
            garbled = np.where(received[:, None], block, 0x5A).astype(np.uint8)
            out, ok = fec.unpack_block(plan, garbled, received)
            assert ok.tolist() == [count >= wi for wi in w]
            for i in range(3):
                assert out[i] == (layers[i] if count >= w[i] else None)


def test_source_bytes_are_systematic_and_row_major():
    plan = fec.plan_block([10], [4], 6, 3)
    block = fec.pack_block(plan, [bytes(range(1, 11))])
    assert block[:4, :3].ravel().tolist() == list(range(1, 11)) + [0, 0]


def test_unsent_and_empty_layers():
    plan = fec.plan_block([0, 20, 20], [5, 4, 0], 8, 10)
    assert plan.columns == (0, 5, 0)
    layers = [b"", bytes(20), bytes(range(20))]
    block = fec.pack_block(plan, layers)
    out, ok = fec.unpack_block(plan, block, np.ones(8, dtype=bool))
    assert out == [b"", bytes(20), None]
    assert ok.tolist() == [True, True, False]


def test_corrupt_packets_count_as_lost():
    n, m, w = 10, 16, 6
    rng = np.random.default_rng(7)
    plan = fec.plan_block([90], [w], n, m)
    layer = random_layers(rng, [90])
    block = fec.pack_block(plan, layer)
    checksums = fec.packet_checksums(block)
    received = np.zeros(n, dtype=bool)
    received[[0, 2, 3, 5, 7, 9]] = True  # exactly w packets
    damaged = block.copy()
    damaged[2, 5] ^= 0x01  # one flipped bit in a received source packet
    # Without the checksum the decoder would hand back wrong bytes...
    wrong, _ = fec.unpack_block(plan, damaged, received)
    assert wrong[0] is not None and wrong[0] != layer[0]
    # ...with it, the packet is an erasure and the layer is (correctly) not decodable.
    intact = fec.mark_corrupt_as_lost(damaged, received, checksums)
    assert intact.tolist() == [i in (0, 3, 5, 7, 9) for i in range(n)]
    out, ok = fec.unpack_block(plan, damaged, intact)
    assert out == [None] and not ok[0]
    # One more intact packet and it decodes exactly despite the corrupt one.
    intact[1] = True
    out, ok = fec.unpack_block(plan, damaged, intact)
    assert out == layer and ok[0]


def test_plan_rejects_what_does_not_fit():
    with pytest.raises(FECError, match="need 21 columns but packets hold 20 bytes"):
        fec.plan_block([100, 11], [10, 1], 10, 20)
    with pytest.raises(FECError, match="exceed 10 packets"):
        fec.plan_block([10], [11], 10, 20)
    with pytest.raises(FECError, match="1..255 packets"):
        fec.plan_block([10], [1], 256, 20)
    with pytest.raises(FECError, match="no Reed-Solomon code"):
        fec.rs_encode(np.zeros((200, 1), dtype=np.uint8), 56)
    plan = fec.plan_block([10], [2], 4, 5)
    with pytest.raises(FECError, match="layer 0 has 9 bytes, plan says 10"):
        fec.pack_block(plan, [bytes(9)])
