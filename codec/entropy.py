"""The entropy coder of the bitstream: an adaptive binary range coder and its binarisation.

A 32-bit range coder of binary decisions in the manner of LZMA's (Pavlov), with
16-bit probabilities that adapt by a fixed shift, and a minimal termination: a
packet ends with the fewest bytes that pin the final interval, and the decoder
reads missing bytes as zero. Integers are binarised as a zero flag, a sign, and
a magnitude split Rice-fashion into context-coded unary high bits and raw low
bits, with an Exp-Golomb escape for outliers.

Why this coder (measured on GRID, benchmarks/codec_notes.md): at 1-2 kbit/s most
quantised residuals are 0 and many components cost well under one bit a frame,
which no prefix code can reach (Rice and Exp-Golomb spend at least one bit per
value); the range coder with class-shared contexts came within 5 % of the
empirical entropy where the best per-component Exp-Golomb code was 30-70 % above.

References
----------
G. N. N. Martin, "Range encoding: an algorithm for removing redundancy from a
digitised message", Video & Data Recording Conference, 1979.
I. Pavlov, LZMA SDK, range coder (rc) of LZMA, 1999-2023.
D. Marpe, H. Schwarz and T. Wiegand, "Context-based adaptive binary arithmetic
coding in the H.264/AVC video compression standard", IEEE TCSVT 13(7), 2003.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

from facecast.codec.quantise import N_CLASSES, rice_bits
from facecast.errors import BitstreamError

PROB_BITS = 16
PROB_ONE = 1 << PROB_BITS          # probabilities are P(bit = 0) in units of 2**-16
PROB_HALF = PROB_ONE >> 1
ADAPT_SHIFT = 5                    # each decision moves p 1/32 of the way to what it saw
TOP = 1 << 24                      # renormalise (shift a byte out) below this range
MASK32 = 0xFFFFFFFF

UNARY_BINS = 8                     # context-coded high-part bins before the escape
ESCAPE_MAX_PREFIX = 20             # Exp-Golomb escape of a residual: at most this many zeros
BINS_PER_CLASS = 1 + UNARY_BINS    # the zero flag, then the unary bins

# Starting probability, P(bit = 0) * 2**16, of each class's zero flag and unary bins:
# a Laplacian of standard deviation 2**((n - 8) / 2) steps, quantised with a rounding
# offset of 0.35, clamped to [1/64, 63/64]. Normative: these integers, not the formula.
INIT_ZERO = (64512, 64512, 64512, 64512, 63878, 60668, 55112, 47675, 39399, 31323,
             24148, 18184, 13456, 9829, 7114, 5114, 3659, 2609, 1856, 1318,
             1024, 1024, 1024, 1024, 1024)
INIT_MORE = (64512, 64512, 64512, 64512, 64512, 64336, 61662, 56667, 49603, 41427,
             33222, 25786, 33222, 25786, 33222, 25786, 33222, 25786, 33222, 25786,
             33222, 25786, 33222, 25786, 33222)
assert len(INIT_ZERO) == len(INIT_MORE) == N_CLASSES


def class_contexts() -> list[int]:
    """The starting probabilities of one mode's residual contexts, class by class."""
    out = []
    for n in range(N_CLASSES):
        out.append(INIT_ZERO[n])
        out.extend([INIT_MORE[n]] * UNARY_BINS)
    return out


class RangeEncoder:
    """Binary decisions in, bytes out. ``finish()`` ends the packet."""

    __slots__ = ("low", "range", "out")

    def __init__(self) -> None:
        self.low = 0
        self.range = MASK32
        self.out = bytearray()

    def _carry(self) -> None:
        # low passed 2**32: add one to the number already written (it can never
        # overflow, because the coded value stays below 1).
        self.low &= MASK32
        out = self.out
        i = len(out) - 1
        while out[i] == 0xFF:
            out[i] = 0
            i -= 1
        out[i] += 1

    def bit(self, probs: list[int], i: int, bit: int) -> None:
        """Code ``bit`` with the adaptive probability ``probs[i]``, then adapt it."""
        p = probs[i]
        bound = (self.range >> PROB_BITS) * p
        if bit:
            self.low += bound
            self.range -= bound
            probs[i] = p - (p >> ADAPT_SHIFT)
            if self.low > MASK32:
                self._carry()
        else:
            self.range = bound
            probs[i] = p + ((PROB_ONE - p) >> ADAPT_SHIFT)
        while self.range < TOP:
            self.out.append(self.low >> 24)
            self.low = (self.low << 8) & MASK32
            self.range <<= 8

    def bypass(self, bit: int) -> None:
        """Code ``bit`` at probability one half, no adaptation."""
        self.fixed(bit, PROB_HALF)

    def fixed(self, bit: int, p: int) -> None:
        """Code ``bit`` at the constant probability ``p`` (P(0) in units of 2**-16): no context."""
        bound = (self.range >> PROB_BITS) * p
        if bit:
            self.low += bound
            self.range -= bound
            if self.low > MASK32:
                self._carry()
        else:
            self.range = bound
        while self.range < TOP:
            self.out.append(self.low >> 24)
            self.low = (self.low << 8) & MASK32
            self.range <<= 8

    def bypass_bits(self, value: int, n: int) -> None:
        """The ``n`` low bits of ``value``, most significant first."""
        for j in range(n - 1, -1, -1):
            self.bypass((value >> j) & 1)

    def finish(self) -> bytes:
        """The packet's bytes: what was shifted out plus the shortest termination."""
        n, value = termination(self.low, self.range)
        if value > MASK32:
            self._carry()
            value &= MASK32
        for j in range(n):
            self.out.append((value >> (24 - 8 * j)) & 0xFF)
        return bytes(self.out)


def termination(low: int, rng: int) -> tuple[int, int]:
    """(n, V): the fewest whole bytes n, and the value V in [low, low + rng) they give.

    V has its low 32 - 8n bits zero, so only its top n bytes are written; a
    decoder reads the missing ones as zero. V may be 2**32 or more (a carry).
    """
    for n in range(5):
        unit = 1 << (32 - 8 * n)
        value = -(-low // unit) * unit
        if value < low + rng:
            return n, value
    raise AssertionError("unreachable: n = 4 always fits")  # pragma: no cover


class RangeDecoder:
    """Bytes in, binary decisions out, reading ``data[start:end]``.

    Bytes past ``end`` read as zero, but only the few the termination rule allows:
    a decoder that would shift past the end knows the packet is truncated and
    stops (so garbage costs work in proportion to its length, never a hang).
    """

    __slots__ = ("data", "pos", "end", "code", "range", "shifted", "field")

    def __init__(self, data: bytes, start: int, end: int, field: str = "packet") -> None:
        self.data, self.end, self.field = data, end, field
        self.pos = start + 4
        window = bytes(data[start:min(start + 4, end)]).ljust(4, b"\0")
        self.code = int.from_bytes(window, "big")
        self.range = MASK32
        self.shifted = 0                  # bytes the encoder had shifted out so far
        if self.code >= self.range:
            # A real encoder's value always lies inside its first interval.
            raise BitstreamError(f"{field}: payload does not start inside the coder's interval")

    def _shift(self) -> None:
        if self.pos - 4 >= self.end:
            raise BitstreamError(f"{self.field}: truncated (the payload ran past the packet's end)")
        pos = self.pos
        byte = self.data[pos] if pos < self.end else 0
        self.pos = pos + 1
        self.code = ((self.code << 8) | byte) & MASK32
        self.range <<= 8

    def bit(self, probs: list[int], i: int) -> int:
        p = probs[i]
        bound = (self.range >> PROB_BITS) * p
        if self.code < bound:
            self.range = bound
            probs[i] = p + ((PROB_ONE - p) >> ADAPT_SHIFT)
            bit = 0
        else:
            self.code -= bound
            self.range -= bound
            probs[i] = p - (p >> ADAPT_SHIFT)
            bit = 1
        while self.range < TOP:
            self._shift()
        return bit

    def bypass(self) -> int:
        """A decision at probability one half."""
        return self.fixed(PROB_HALF)

    def fixed(self, p: int) -> int:
        """A decision at the constant probability ``p``: no context read or adapted."""
        bound = (self.range >> PROB_BITS) * p
        if self.code < bound:
            self.range = bound
            bit = 0
        else:
            self.code -= bound
            self.range -= bound
            bit = 1
        while self.range < TOP:
            self._shift()
        return bit

    def bypass_bits(self, n: int) -> int:
        value = 0
        for _ in range(n):
            value = (value << 1) | self.bypass()
        return value

    def finish(self, start: int) -> None:
        """Check that the packet ends exactly where the termination rule says it must."""
        consumed = self.pos - 4 - start             # bytes the encoder shifted out
        window = bytes(self.data[self.pos - 4:min(self.pos, self.end)]).ljust(4, b"\0")
        low = (int.from_bytes(window, "big") - self.code) & MASK32
        n, value = termination(low, self.range)
        if self.end - start != consumed + n or (value & MASK32) != int.from_bytes(window, "big"):
            raise BitstreamError(
                f"{self.field}: length {self.end - start} bytes, but its contents end after "
                f"{consumed + n} (truncated, padded or corrupt)")


# ---------------------------------------------------------------- binarisation


def encode_residual(enc: RangeEncoder, probs: list[int], base: int, k: int, v: int) -> None:
    """A quantised residual: zero flag, sign, Rice-split magnitude, escape.

    ``probs[base]`` is the class's zero flag, ``probs[base + 1 + j]`` its j-th unary bin;
    ``k`` the class's raw low bits (quantise.rice_bits).
    """
    if v == 0:
        enc.bit(probs, base, 0)
        return
    enc.bit(probs, base, 1)
    enc.bypass(1 if v < 0 else 0)
    m = abs(v) - 1
    high = m >> k
    for j in range(UNARY_BINS):
        if high > j:
            enc.bit(probs, base + 1 + j, 1)
        else:
            enc.bit(probs, base + 1 + j, 0)
            break
    else:
        encode_exp_golomb(enc, high - UNARY_BINS)
    if k:
        enc.bypass_bits(m, k)


def decode_residual(dec: RangeDecoder, probs: list[int], base: int, k: int, field: str) -> int:
    if not dec.bit(probs, base):
        return 0
    negative = dec.bypass()
    high = 0
    while high < UNARY_BINS and dec.bit(probs, base + 1 + high):
        high += 1
    if high == UNARY_BINS:
        high += decode_exp_golomb(dec, ESCAPE_MAX_PREFIX, field)
    m = (high << k) | dec.bypass_bits(k) if k else high
    return -(m + 1) if negative else m + 1


def encode_exp_golomb(enc: RangeEncoder, value: int) -> None:
    """Order-0 Exp-Golomb of ``value`` >= 0 in bypass bits: n zeros, then value + 1 in n + 1 bits."""
    n = (value + 1).bit_length() - 1
    enc.bypass_bits(0, n)
    enc.bypass_bits(value + 1, n + 1)


def decode_exp_golomb(dec: RangeDecoder, max_prefix: int, field: str) -> int:
    n = 0
    while not dec.bypass():
        n += 1
        if n > max_prefix:
            raise BitstreamError(f"{field}: Exp-Golomb prefix longer than {max_prefix} bits")
    return ((1 << n) | dec.bypass_bits(n)) - 1


def encode_exp_golomb_k(enc: RangeEncoder, value: int, k: int) -> None:
    """Order-k Exp-Golomb: order-0 of ``value >> k``, then its k low bits."""
    encode_exp_golomb(enc, value >> k)
    enc.bypass_bits(value, k)


def decode_exp_golomb_k(dec: RangeDecoder, k: int, max_prefix: int, field: str) -> int:
    high = decode_exp_golomb(dec, max_prefix, field)
    return (high << k) | dec.bypass_bits(k)


def encode_signed(enc: RangeEncoder, value: int) -> None:
    """A signed integer as Exp-Golomb of its zigzag (0, -1, 1, -2, ... -> 0, 1, 2, 3, ...)."""
    encode_exp_golomb(enc, 2 * value if value >= 0 else -2 * value - 1)


def decode_signed(dec: RangeDecoder, max_prefix: int, field: str) -> int:
    z = decode_exp_golomb(dec, max_prefix, field)
    return z >> 1 if not z & 1 else -((z + 1) >> 1)


def encode_tree(enc: RangeEncoder, probs: list[int], base: int, value: int, bits: int) -> None:
    """``bits``-bit ``value`` through a binary tree of 2**bits - 1 contexts at ``base``."""
    node = 1
    for j in range(bits - 1, -1, -1):
        b = (value >> j) & 1
        enc.bit(probs, base + node - 1, b)
        node = 2 * node + b


def decode_tree(dec: RangeDecoder, probs: list[int], base: int, bits: int) -> int:
    node = 1
    for _ in range(bits):
        node = 2 * node + dec.bit(probs, base + node - 1)
    return node - (1 << bits)


# ---------------------------------------------------------------- the measured alternative


def exp_golomb_bits(values: Iterable[int], k: int) -> int:
    """Bits of signed ``values`` as order-``k`` Exp-Golomb codes of their zigzag.

    The prefix-code alternative the range coder was measured against
    (benchmarks/codec_notes.md); not part of the bitstream.
    """
    total = 0
    for v in values:
        z = 2 * v if v >= 0 else -2 * v - 1
        total += 2 * ((z >> k) + 1).bit_length() - 1 + k
    return total


def ideal_bits(values: Iterable[int]) -> float:
    """The empirical entropy of ``values`` times their count: what a static code could reach."""
    counts: dict[int, int] = {}
    n = 0
    for v in values:
        counts[v] = counts.get(v, 0) + 1
        n += 1
    return -sum(c * math.log2(c / n) for c in counts.values())


__all__ = ["RangeEncoder", "RangeDecoder", "termination", "class_contexts", "encode_residual",
           "decode_residual", "encode_exp_golomb", "decode_exp_golomb", "encode_exp_golomb_k",
           "decode_exp_golomb_k", "encode_signed",
           "decode_signed", "encode_tree", "decode_tree", "exp_golomb_bits", "ideal_bits",
           "rice_bits"]


# ---------------------------------------------------------------- costs, for the encoder's choices

# -log2 of a probability p / 2**16, tabulated by p >> 4 (what an encoder needs to
# weigh a decision's bits against its distortion; not part of the bitstream).
_COST = [16.0] + [-math.log2((i + 0.5) / 4096) for i in range(1, 4096)]


def residual_bits(probs: list[int], base: int, k: int, v: int) -> float:
    """About how many bits ``encode_residual`` would spend on ``v`` now (contexts unchanged)."""
    cost = _COST
    p = probs[base]
    if v == 0:
        return cost[p >> 4]
    bits = cost[(PROB_ONE - p) >> 4] + 1.0 + k
    high = (abs(v) - 1) >> k
    for j in range(UNARY_BINS):
        p = probs[base + 1 + j]
        if high > j:
            bits += cost[(PROB_ONE - p) >> 4]
        else:
            return bits + cost[p >> 4]
    e = high - UNARY_BINS
    return bits + 2 * (e + 1).bit_length() - 1
