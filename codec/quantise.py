"""The numbers both ends of the bitstream share: step sizes, predictors, context classes.

Everything here is normative (spec/bitstream.md, "Quantisers"): an encoder and a
decoder that disagree on one bit of these tables drift apart, because prediction
runs on reconstructed values. So every value is an exact binary64 constant or an
integer, and every computation is a single IEEE 754 operation in a stated order.
"""

from __future__ import annotations

import math

import numpy as np

# A step code q in 0..255 stands for STEP_MANTISSA[q % 8] * 2**(q // 8 - STEP_EXPONENT_BIAS):
# eighth-octave steps from 2**-16 to 2**15.9. Literal hex, not 2 ** (j / 8), so that
# no implementation depends on its libm's pow.
STEP_MANTISSA = tuple(float.fromhex(h) for h in (
    "0x1.0000000000000p+0", "0x1.172b83c7d517bp+0", "0x1.306fe0a31b715p+0",
    "0x1.4bfdad5362a27p+0", "0x1.6a09e667f3bcdp+0", "0x1.8ace5422aa0dbp+0",
    "0x1.ae89f995ad3adp+0", "0x1.d5818dcfba487p+0"))
STEP_EXPONENT_BIAS = 16
STEP_CODES = 256

# Temporal predictor coefficients, by 2-bit code: predicted = rho * previous reconstruction.
RHO = (0.0, 0.5, 0.75, 1.0)
# How much narrower (in half-octaves of spread) a predicted residual is than the
# component itself, by rho code: roughly log2 sqrt(1 - rho^2) for a first-order
# autoregressive source, and 2 octaves for rho = 1 (slowly drifting components).
# Only the entropy coder's starting probabilities depend on it.
RHO_CLASS_SHIFT = (0, 0, -1, -4)

# Context classes: class n covers residuals whose spread (standard deviation in
# steps) is about 2**((n - CLASS_ZERO) / 2).
N_CLASSES = 25
CLASS_ZERO = 8

# The decoder's reconstruction offset: a nonzero index v reconstructs at
# (v - sign(v) * offset_code / 64) steps; offset codes 0..32 (0 to half a step).
OFFSET_UNIT = 64
MAX_OFFSET_CODE = 32


def step_size(code: int) -> float:
    """The step of step code ``code`` (0..255)."""
    return math.ldexp(STEP_MANTISSA[code & 7], (code >> 3) - STEP_EXPONENT_BIAS)


STEP_TABLE = np.array([step_size(q) for q in range(STEP_CODES)])


def nearest_step_code(step: float) -> int:
    """The step code whose step is nearest to ``step`` in log scale (an encoder's choice)."""
    if not step > 0 or not math.isfinite(step):
        raise ValueError(f"step: must be a positive finite number, got {step!r}")
    return int(np.clip(np.round(8 * (math.log2(step) + STEP_EXPONENT_BIAS)), 0, STEP_CODES - 1))


def rice_bits(klass: int) -> int:
    """Low bits of a residual's magnitude sent raw in class ``klass``: about log2(spread) - 1."""
    z = klass - CLASS_ZERO
    return max(0, (z >> 1) - 1)


def class_of_variance(variance: float, step: float) -> int:
    """The context class of a component of this variance quantised with this step.

    The largest class n with step**2 * 2**(n - CLASS_ZERO) <= variance, or 0. Exact:
    one rounded product and power-of-two scalings.
    """
    base = step * step
    for n in range(N_CLASSES - 1, 0, -1):
        if math.ldexp(base, n - CLASS_ZERO) <= variance:
            return n
    return 0


def predicted_class(intra_class: int, rho_code: int) -> int:
    """The context class of a component's predicted residuals, from its intra class."""
    return min(max(intra_class + RHO_CLASS_SHIFT[rho_code], 0), N_CLASSES - 1)


def class_of_spread(spread: float) -> int:
    """The class nearest a residual spread in steps (an encoder's choice, for pose)."""
    if not spread > 0:
        return 0
    return int(np.clip(np.floor(2 * math.log2(spread) + 0.5) + CLASS_ZERO, 0, N_CLASSES - 1))


def reconstruct(predicted: np.ndarray, indices: np.ndarray, steps: np.ndarray,
                offset: float) -> np.ndarray:
    """predicted + (v - sign(v) * offset) * step, elementwise in binary64, in this order.

    The one place both the encoder and the decoder compute a reconstruction, so
    they cannot drift apart.
    """
    v = indices.astype(np.float64)
    return predicted + (v - np.sign(v) * offset) * steps
