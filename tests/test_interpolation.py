"""Interpolation plugins: one contract over every registered plugin, and known answers for each."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import ndimage

from facecast.errors import PluginError
from facecast.plugins.interpolation import (CatmullRom, CubicBSpline, Hold, Interpolator, Linear,
                                            bspline_coefficients, interpolators)
from facecast.plugins.registry import Registry

PLUGINS = list(interpolators)


def _samples(seed=0, n=9, d=5, gaps=False):
    rng = np.random.default_rng(seed)
    times = np.arange(n, dtype=np.float64)
    if gaps:
        times = np.cumsum(rng.integers(1, 4, size=n)).astype(np.float64)
    return times, rng.normal(size=(n, d))


# ---------------------------------------------------------------- the contract


@pytest.mark.parametrize("plugin", PLUGINS, ids=lambda p: p.name)
@pytest.mark.parametrize("gaps", [False, True], ids=["uniform", "gaps"])
def test_contract_exact_at_known_samples(plugin, gaps):
    times, values = _samples(gaps=gaps)
    np.testing.assert_allclose(plugin.interpolate(times, values, times), values, atol=1e-9)


@pytest.mark.parametrize("plugin", PLUGINS, ids=lambda p: p.name)
def test_contract_reproduces_a_constant_everywhere(plugin):
    times, _ = _samples(gaps=True)
    values = np.tile([1.5, -2.0, 0.25], (len(times), 1))
    query = np.linspace(times[0] - 3, times[-1] + 3, 41)
    np.testing.assert_allclose(plugin.interpolate(times, values, query), np.tile(values[0], (41, 1)),
                               atol=1e-9)


@pytest.mark.parametrize("plugin", PLUGINS, ids=lambda p: p.name)
def test_contract_shapes_finiteness_and_inputs_untouched(plugin):
    times, values = _samples(gaps=True)
    t0, v0 = times.copy(), values.copy()
    query = np.array([times[0] - 2.5, times[3] + 0.3, times[-1] + 1.7])
    out = plugin.interpolate(times, values, query)
    assert out.shape == (3, values.shape[1]) and np.all(np.isfinite(out))
    np.testing.assert_array_equal(times, t0)
    np.testing.assert_array_equal(values, v0)
    # One or two known samples are enough for every plugin.
    for n in (1, 2):
        out = plugin.interpolate(times[:n], values[:n], query)
        assert out.shape == (3, values.shape[1]) and np.all(np.isfinite(out))
    assert isinstance(plugin.support, int) and plugin.support >= 1


@pytest.mark.parametrize("plugin", PLUGINS, ids=lambda p: p.name)
def test_contract_bad_input_is_a_plugin_error(plugin):
    with pytest.raises(PluginError, match="increasing"):
        plugin.interpolate([0.0, 0.0], np.zeros((2, 1)), [0.5])
    with pytest.raises(PluginError, match="values"):
        plugin.interpolate([0.0, 1.0], np.zeros((3, 1)), [0.5])
    with pytest.raises(PluginError, match="empty"):
        plugin.interpolate([], np.zeros((0, 1)), [0.5])


OVERSHOOT = 3.0


@pytest.mark.parametrize("plugin", PLUGINS, ids=lambda p: p.name)
@settings(max_examples=25, deadline=None)
@given(data=st.data())
def test_contract_property_inside_between_bounds_of_neighbourhood(plugin, data):
    """Inside the known range, no plugin overshoots the samples by more than a cubic can.

    With gaps, an interpolating cubic can swing well past its samples: the natural cubic
    spline through knots whose spacing varies 8-fold (steps 0.5-4, as drawn here)
    overshot by up to 2.34 times the samples' span in 6,000 random cases (a unit impulse
    after a 4-frame gap: -1.0066 at 6.5). OVERSHOOT is that, with room."""
    n = data.draw(st.integers(1, 8))
    steps = data.draw(st.lists(st.floats(0.5, 4.0), min_size=n, max_size=n))
    times = np.cumsum(steps)
    values = np.array(data.draw(st.lists(st.floats(-10, 10), min_size=n, max_size=n)))[:, None]
    q = data.draw(st.floats(float(times[0]), float(times[-1])))
    out = plugin.interpolate(times, values, [q])
    span = values.max() - values.min()
    assert np.all(np.isfinite(out))
    assert values.min() - OVERSHOOT * span - 1e-9 <= out[0, 0] <= values.max() + OVERSHOOT * span + 1e-9


# ---------------------------------------------------------------- known answers


def test_linear_reproduces_lines_and_the_cubics_reproduce_lines_and_smooth_curves():
    times = np.array([0.0, 1.0, 2.0, 4.0, 5.0, 6.0])        # a gap between 2 and 4
    line = (3.0 * times - 1.0)[:, None]
    query = np.linspace(-1.0, 7.0, 33)
    for plugin in (Linear(), CubicBSpline(), CatmullRom()):
        np.testing.assert_allclose(plugin.interpolate(times, line, query)[:, 0], 3.0 * query - 1.0,
                                   atol=1e-9, err_msg=plugin.name)
    # A smooth signal across a gap: the cubics beat the line, the line beats hold.
    signal = np.exp(0.3 * times)[:, None]
    q = np.array([2.5, 3.0, 3.5])
    truth = np.exp(0.3 * q)
    err = {p.name: np.abs(p.interpolate(times, signal, q)[:, 0] - truth).max()
           for p in (Hold(), Linear(), CubicBSpline(), CatmullRom())}
    assert err["cubic"] < err["linear"] < err["hold"]
    assert err["catmull-rom"] < err["linear"]


def test_hold_repeats_the_last_known_sample():
    times, values = np.array([0.0, 1.0, 3.0]), np.array([[1.0], [2.0], [3.0]])
    out = Hold().interpolate(times, values, [0.5, 1.0, 2.9, 7.0, -1.0])
    np.testing.assert_array_equal(out[:, 0], [1.0, 2.0, 2.0, 3.0, 1.0])


def test_bspline_coefficients_match_scipy_mirror_prefilter():
    rng = np.random.default_rng(3)
    for n in (2, 3, 5, 16):
        s = rng.normal(size=(n, 4))
        np.testing.assert_allclose(bspline_coefficients(s),
                                   ndimage.spline_filter1d(s, order=3, axis=0, mode="mirror"), atol=1e-12)


def test_cubic_on_uniform_samples_is_scipys_cubic_spline_with_mirror_ends():
    rng = np.random.default_rng(4)
    values = rng.normal(size=(12, 2))
    times = 10.0 + 0.5 * np.arange(12)              # any uniform spacing and origin
    q = np.linspace(times[0], times[-1], 57)
    ref = np.stack([ndimage.map_coordinates(values[:, j], [(q - 10.0) / 0.5], order=3, mode="mirror")
                    for j in range(2)], axis=1)
    np.testing.assert_allclose(CubicBSpline().interpolate(times, values, q), ref, atol=1e-12)


def test_catmull_rom_midpoint_formula_on_uniform_samples():
    # Uniform Catmull-Rom at s = 1/2: (-p0 + 9 p1 + 9 p2 - p3) / 16.
    p = np.array([[1.0], [4.0], [2.0], [7.0]])
    out = CatmullRom().interpolate(np.arange(4.0), p, [1.5])
    assert out[0, 0] == pytest.approx((-1 + 36 + 18 - 7) / 16)


# ---------------------------------------------------------------- the registry


def test_registry_has_the_four_built_ins():
    assert {"hold", "linear", "cubic", "catmull-rom"} <= set(interpolators.names())
    with pytest.raises(PluginError, match="known: .*cubic"):
        interpolators.get("sinc")


def test_registry_checks_third_party_plugins():
    fresh = Registry("interpolator", Interpolator, "facecast.tests.interpolators")

    class NoSupport:
        name = "broken"

        def interpolate(self, times, values, query):
            return values

    with pytest.raises(PluginError, match="broken.*support"):
        fresh.register(NoSupport())
    fresh.register(Linear())
    with pytest.raises(PluginError, match="registered twice"):
        fresh.register(Linear(), source="elsewhere")
