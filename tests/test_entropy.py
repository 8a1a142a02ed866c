"""The range coder and its binarisation: round trips, termination, known answers, costs."""

from __future__ import annotations

import math
import random

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from facecast.codec import entropy
from facecast.codec.entropy import (BINS_PER_CLASS, RangeDecoder, RangeEncoder, class_contexts,
                                    decode_residual, encode_residual, termination)
from facecast.codec.quantise import N_CLASSES, rice_bits
from facecast.errors import BitstreamError

# (class, index); the encoder keeps indices within +-2**20 (spec: "An encoder must").
residual = st.tuples(st.integers(0, N_CLASSES - 1),
                     st.one_of(st.integers(-3, 3), st.integers(-5000, 5000),
                               st.integers(-(1 << 20), 1 << 20)))


def encode_values(items):
    probs, enc = class_contexts(), RangeEncoder()
    for klass, v in items:
        encode_residual(enc, probs, klass * BINS_PER_CLASS, rice_bits(klass), v)
    return enc.finish()


def decode_values(data, classes):
    probs, dec = class_contexts(), RangeDecoder(data, 0, len(data))
    out = [decode_residual(dec, probs, k * BINS_PER_CLASS, rice_bits(k), "v") for k in classes]
    dec.finish(0)
    return out


@given(st.lists(residual, max_size=80))
@settings(max_examples=150, deadline=None)
def test_residuals_round_trip_and_end_exactly(items):
    data = encode_values(items)
    assert decode_values(data, [k for k, _ in items]) == [v for _, v in items]


@given(st.lists(st.tuples(st.integers(0, 65535), st.integers(0, 40)), max_size=40))
@settings(max_examples=100, deadline=None)
def test_exp_golomb_and_signed_round_trip(values):
    enc = RangeEncoder()
    for v, k in values:
        entropy.encode_exp_golomb_k(enc, v, k % 9)
        entropy.encode_signed(enc, v - 32768)
        entropy.encode_tree(enc, [32768] * 15, 0, v & 15, 4)
    data = enc.finish()
    dec = RangeDecoder(data, 0, len(data))
    for v, k in values:
        assert entropy.decode_exp_golomb_k(dec, k % 9, 40, "x") == v
        assert entropy.decode_signed(dec, 40, "x") == v - 32768
        assert entropy.decode_tree(dec, [32768] * 15, 0, 4) == v & 15
    dec.finish(0)


def test_known_answer():
    """Pins the coder: these decisions give exactly these bytes (spec/bitstream.md)."""
    items = [(8, 0), (8, 1), (8, -2), (12, 7), (0, 0), (20, -300), (24, 100000), (3, 0)]
    assert encode_values(items).hex() == KNOWN_BYTES


KNOWN_BYTES = "7452e6a0c1c95838c2"


def test_nothing_coded_is_no_bytes():
    assert RangeEncoder().finish() == b""
    RangeDecoder(b"", 0, 0).finish(0)


@given(st.integers(0, (1 << 32) - 1), st.integers(1 << 24, (1 << 32) - 1))
def test_termination_is_the_shortest(low, rng):
    n, value = termination(low, rng)
    assert low <= value < low + rng
    assert value % (1 << (32 - 8 * n)) == 0
    if n:  # one byte fewer cannot land in the interval
        unit = 1 << (32 - 8 * (n - 1))
        assert -(-low // unit) * unit >= low + rng


def test_probabilities_stay_inside_their_range():
    probs, enc = [65535, 1], RangeEncoder()
    for _ in range(2000):
        enc.bit(probs, 0, 0)
        enc.bit(probs, 1, 1)
    assert 0 < probs[1] and probs[0] < 65536


def test_a_decoder_that_runs_past_the_end_stops():
    data = encode_values([(24, 1 << 20)] * 20)
    with pytest.raises(BitstreamError, match="truncated"):
        decode_values(data[: len(data) // 2], [24] * 20)


def test_a_byte_too_many_is_rejected():
    data = encode_values([(8, 3), (9, -1)])
    with pytest.raises(BitstreamError, match="length"):
        decode_values(data + b"\x01", [8, 9])


@given(st.binary(max_size=64), st.lists(st.integers(0, N_CLASSES - 1), min_size=1, max_size=40))
@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
def test_random_bytes_raise_only_the_codecs_error(data, classes):
    try:
        decode_values(data, classes)
    except BitstreamError:
        pass


def test_cost_estimate_matches_the_coder():
    rng = random.Random(0)
    items = [(k, int(rng.gauss(0, 2 ** ((k - 8) / 2)))) for k in rng.choices(range(4, 20), k=3000)]
    probs, enc, estimate = class_contexts(), RangeEncoder(), 0.0
    for klass, v in items:
        base = klass * BINS_PER_CLASS
        estimate += entropy.residual_bits(probs, base, rice_bits(klass), v)
        encode_residual(enc, probs, base, rice_bits(klass), v)
    actual = 8 * len(enc.finish())
    assert abs(estimate - actual) / actual < 0.01


def test_the_range_coder_beats_exp_golomb_where_it_matters():
    """The measured choice (codec_notes.md): at low rate, residuals are mostly zero."""
    rng = random.Random(1)
    for spread, klass in ((0.3, 5), (0.7, 7), (2.0, 10)):
        values = [int(round(rng.gauss(0, spread))) for _ in range(4000)]
        coded = 8 * len(encode_values([(klass, v) for v in values]))
        best_eg = min(entropy.exp_golomb_bits(values, k) for k in range(6))
        ideal = entropy.ideal_bits(values)
        assert coded < best_eg
        assert coded < 1.08 * ideal + 64
    assert math.isclose(entropy.ideal_bits([0, 1] * 8), 16.0)
