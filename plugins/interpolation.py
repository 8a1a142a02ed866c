"""Interpolation plugins: parameter vectors at the times a player needs them.

A player holds decoded frames at their stream times (pts, in frame periods) and
renders at display times. Frame-rate conversion (a 25 fps stream shown at 50 or
60 fps) and loss concealment (a lost frame rebuilt from its neighbours, or
extrapolated when the buffer runs dry) both ask one question: the vector at
time ``q`` from vectors known at ``times``. An interpolator answers it.

====================  ===================================================
name                  vector at a query time
====================  ===================================================
``hold``              the last known vector at or before it (sample and hold)
``linear``            the straight line between the two known neighbours
``cubic``             the interpolating cubic B-spline (Unser 1999): on
                      uniform samples, the B-spline coefficients come from
                      Unser's recursive prefilter with mirror boundaries; on
                      samples with gaps, from the interpolating cubic spline
                      on those knots (de Boor's B-spline basis, natural ends)
``catmull-rom``       the Catmull-Rom cubic (centripetal parameterisation is
                      unneeded: times are scalars), tangents from the
                      neighbours' times, so it works across gaps too
====================  ===================================================

Writing a plugin
----------------
An interpolator is an object with ``name`` (str), ``support`` (int: how many
known samples on each side of a query it looks at; the player passes at least
that many) and ``interpolate(times, values, query) -> array``:

- ``times``: (n,) float64, strictly increasing, n >= 1; not necessarily uniform
  (lost frames leave gaps);
- ``values``: (n, d) float64, one vector per time (pose then c);
- ``query``: (m,) float64, any times; inside ``[times[0], times[-1]]`` the plugin
  interpolates, outside it extrapolates (the player clamps how far it asks);
- returns (m, d) float64, finite, and never changes its inputs.

Every plugin must return each known vector at its own time, reproduce a
constant signal, and return finite values; ``tests/test_interpolation.py`` runs
that contract over every registered plugin. Register a third-party one through
the ``facecast.interpolators`` entry-point group::

    [project.entry-points."facecast.interpolators"]
    smooth = "my_package.interp:Smooth"

Outside the known range every built-in except ``hold`` continues the line
through the last two samples (first two before the start): a cubic's end
polynomial diverges within a few frames, a line does not.

References
----------
M. Unser, "Splines: a perfect fit for signal and image processing", IEEE Signal
Processing Magazine 16(6), 22-38, 1999.
E. Catmull and R. Rom, "A class of local interpolating splines", in Computer
Aided Geometric Design, Academic Press, 1974.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from facecast.errors import PluginError
from facecast.plugins.registry import Registry

__all__ = ["Interpolator", "interpolators", "check_samples", "Hold", "Linear", "CubicBSpline",
           "CatmullRom", "bspline_coefficients"]


class Interpolator(Protocol):
    """What an interpolation plugin provides (see the module docstring)."""

    name: str
    support: int

    def interpolate(self, times: np.ndarray, values: np.ndarray, query: np.ndarray) -> np.ndarray:
        """Vectors (m, d) at ``query`` (m,) from ``values`` (n, d) known at ``times`` (n,)."""
        ...


def check_samples(times, values, query) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Validated float64 copies of an interpolator's inputs; PluginError naming the argument."""
    t = np.array(times, dtype=np.float64).reshape(-1)
    v = np.array(values, dtype=np.float64)
    q = np.array(query, dtype=np.float64).reshape(-1)
    if len(t) == 0:
        raise PluginError("interpolate: times is empty; at least one known sample is needed")
    if v.ndim != 2 or len(v) != len(t):
        raise PluginError(f"interpolate: values must be ({len(t)}, d), is {v.shape}")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(v)) and np.all(np.isfinite(q))):
        raise PluginError("interpolate: times, values and query must be finite")
    if np.any(np.diff(t) <= 0):
        raise PluginError("interpolate: times must be strictly increasing")
    return t, v, q


def _linear_outside(t: np.ndarray, v: np.ndarray, q: np.ndarray, out: np.ndarray) -> np.ndarray:
    """Continue the end lines outside [t0, tn] (in place); one sample: hold it."""
    if len(t) == 1:
        out[:] = v[0]
        return out
    lo, hi = q < t[0], q > t[-1]
    if lo.any():
        slope = (v[1] - v[0]) / (t[1] - t[0])
        out[lo] = v[0] + (q[lo] - t[0])[:, None] * slope
    if hi.any():
        slope = (v[-1] - v[-2]) / (t[-1] - t[-2])
        out[hi] = v[-1] + (q[hi] - t[-1])[:, None] * slope
    return out


@dataclass(frozen=True)
class Hold:
    """Sample and hold: the last vector known at or before the query (the first before it)."""

    name: str = "hold"
    support: int = 1

    def interpolate(self, times, values, query) -> np.ndarray:
        t, v, q = check_samples(times, values, query)
        # A tiny tolerance so a query computed as 3 * (1/3) * 3 lands on its sample.
        i = np.searchsorted(t, q + 1e-9, side="right") - 1
        return v[np.clip(i, 0, len(t) - 1)].copy()


@dataclass(frozen=True)
class Linear:
    """Piecewise-linear between the known neighbours."""

    name: str = "linear"
    support: int = 1

    def interpolate(self, times, values, query) -> np.ndarray:
        t, v, q = check_samples(times, values, query)
        out = np.empty((len(q), v.shape[1]))
        if len(t) == 1:
            out[:] = v[0]
            return out
        i = np.clip(np.searchsorted(t, q, side="right") - 1, 0, len(t) - 2)
        w = ((q - t[i]) / (t[i + 1] - t[i]))[:, None]
        out[:] = (1 - w) * v[i] + w * v[i + 1]
        return _linear_outside(t, v, q, out)


# ---------------------------------------------------------------- cubic B-spline

_POLE = np.sqrt(3.0) - 2.0          # the cubic B-spline prefilter's pole (Unser 1999, Box 2)


def bspline_coefficients(samples: np.ndarray) -> np.ndarray:
    """Cubic B-spline coefficients c with sum_k c[k] beta3(i - k) = samples[i] (mirror ends).

    Unser's recursive filter: the direct B-spline transform is the IIR filter
    6 / ((1 - z1 z^-1)(1 - z1 z)), z1 = sqrt(3) - 2, run causally then
    anti-causally along axis 0, with the mirror-symmetric extension of the
    samples giving the initial values exactly (Unser 1999, Box 2).
    """
    s = np.array(samples, dtype=np.float64)
    n = len(s)
    if n == 1:
        return s.copy()
    z = _POLE
    c = s * 6.0
    # Causal initial value: sum_k z^k c[k] over the mirrored signal of period 2n - 2.
    powers = z ** np.arange(n)
    mirrored = z ** (2 * n - 2 - np.arange(n))
    c0 = (c.T @ (powers + mirrored)).T - c[n - 1] * z ** (n - 1)
    c0 = (c0 - c[0] * z ** (2 * n - 2)) / (1.0 - z ** (2 * n - 2))
    cp = np.empty_like(c)
    cp[0] = c0
    for k in range(1, n):
        cp[k] = c[k] + z * cp[k - 1]
    cm = np.empty_like(c)
    cm[n - 1] = (z / (z * z - 1.0)) * (cp[n - 1] + z * cp[n - 2])
    for k in range(n - 2, -1, -1):
        cm[k] = z * (cm[k + 1] - cp[k])
    return cm


def _beta3(x: np.ndarray) -> np.ndarray:
    """The centred cubic B-spline."""
    a = np.abs(x)
    return np.where(a < 1, 2.0 / 3.0 - a * a + a ** 3 / 2.0,
                    np.where(a < 2, (2.0 - a) ** 3 / 6.0, 0.0))


def _mirror(k: np.ndarray, n: int) -> np.ndarray:
    if n == 1:
        return np.zeros_like(k)
    period = 2 * n - 2
    k = np.mod(k, period)
    return np.where(k < n, k, period - k)


@dataclass(frozen=True)
class CubicBSpline:
    """The interpolating cubic B-spline (Unser 1999); see the module docstring."""

    name: str = "cubic"
    support: int = 2

    def interpolate(self, times, values, query) -> np.ndarray:
        t, v, q = check_samples(times, values, query)
        out = np.empty((len(q), v.shape[1]))
        if len(t) < 3:
            return Linear().interpolate(t, v, q)
        inside = (q >= t[0]) & (q <= t[-1])
        steps = np.diff(t)
        if np.allclose(steps, steps[0], rtol=1e-9, atol=1e-12):
            # Uniform samples: Unser's direct transform, then sum_k c[k] beta3(x - k).
            coef = bspline_coefficients(v)
            x = (q[inside] - t[0]) / steps[0]
            base = np.floor(x).astype(np.int64)
            acc = np.zeros((len(x), v.shape[1]))
            for offset in (-1, 0, 1, 2):
                k = base + offset
                acc += _beta3(x - k)[:, None] * coef[_mirror(k, len(t))]
            out[inside] = acc
        else:
            # Gaps: the interpolating cubic spline on these knots, in de Boor's B-spline basis.
            from scipy.interpolate import make_interp_spline
            out[inside] = make_interp_spline(t, v, k=3, bc_type="natural")(q[inside])
        return _linear_outside(t, v, q, out)


@dataclass(frozen=True)
class CatmullRom:
    """Cubic Hermite segments with Catmull-Rom tangents (non-uniform times, finite differences)."""

    name: str = "catmull-rom"
    support: int = 2

    def interpolate(self, times, values, query) -> np.ndarray:
        t, v, q = check_samples(times, values, query)
        n = len(t)
        out = np.empty((len(q), v.shape[1]))
        if n < 3:
            return Linear().interpolate(t, v, q)
        # Tangent at each knot: the slope between its neighbours (one-sided at the ends).
        m = np.empty_like(v)
        m[1:-1] = (v[2:] - v[:-2]) / (t[2:] - t[:-2])[:, None]
        m[0] = (v[1] - v[0]) / (t[1] - t[0])
        m[-1] = (v[-1] - v[-2]) / (t[-1] - t[-2])
        i = np.clip(np.searchsorted(t, q, side="right") - 1, 0, n - 2)
        h = (t[i + 1] - t[i])[:, None]
        s = (q - t[i])[:, None] / h
        h00, h10 = 2 * s ** 3 - 3 * s ** 2 + 1, s ** 3 - 2 * s ** 2 + s
        h01, h11 = -2 * s ** 3 + 3 * s ** 2, s ** 3 - s ** 2
        out[:] = h00 * v[i] + h10 * h * m[i] + h01 * v[i + 1] + h11 * h * m[i + 1]
        return _linear_outside(t, v, q, out)


interpolators: Registry[Interpolator] = Registry("interpolator", Interpolator, "facecast.interpolators")
for _plugin in (Hold(), Linear(), CubicBSpline(), CatmullRom()):
    interpolators.register(_plugin)
