"""Plugin registries (plugins/registry.py) and the reference-shape plugins' contract."""

from __future__ import annotations

import importlib.metadata
import sys
import types
from dataclasses import dataclass, field

import numpy as np
import pytest

from facecast.model.build import hull_area, make_reference
from facecast.model.procrustes import generalised_procrustes
from facecast.model.warp import signed_areas, triangulate
from facecast.errors import PluginError
from facecast.plugins import registry as registry_module
from facecast.plugins.reference import (
    CanonicalReference,
    MeanReference,
    ReferenceShape,
    check_params,
    reference_shapes,
)
from facecast.plugins.registry import PluginWarning, Registry
from facecast.corpus.synthetic import talker_shape


@dataclass(frozen=True)
class Widen:
    """A third-party reference: stretch the face sideways."""

    name: str = "widen"
    defaults: dict = field(default_factory=lambda: {"factor": 1.2})

    def make(self, mean_shape, factor=1.2):
        out = np.array(mean_shape, dtype=np.float64)
        out[:, 0] *= factor
        return out


class NoMake:
    name = "no-make"
    defaults = {}


class NoDefaults:
    name = "no-defaults"

    def make(self, mean_shape):
        return mean_shape


class Nameless:
    defaults = {}

    def make(self, mean_shape):
        return mean_shape


# --- the registry ----------------------------------------------------------------------

@pytest.mark.parametrize("plugin, member", [(NoMake(), "make"), (NoDefaults(), "defaults")],
                         ids=["make", "defaults"])
def test_registry_refuses_a_plugin_missing_a_protocol_member(fresh_registry, plugin, member):
    with pytest.raises(PluginError) as info:
        fresh_registry.register(plugin, source="package bad-plugin")
    message = str(info.value)
    assert repr(plugin.name) in message and member in message and "ReferenceShape" in message
    assert "package bad-plugin" in message
    assert plugin.name not in fresh_registry.names()


def test_registry_refuses_a_plugin_without_a_name(fresh_registry):
    with pytest.raises(PluginError, match="package anon.*name"):
        fresh_registry.register(Nameless(), source="package anon")


def test_registry_refuses_a_duplicate_name_naming_both_sources(fresh_registry):
    fresh_registry.register(Widen(), source="package first-one")
    with pytest.raises(PluginError) as info:
        fresh_registry.register(Widen(defaults={}), source="package second-one")
    message = str(info.value)
    assert "'widen'" in message and "package first-one" in message and "package second-one" in message
    assert fresh_registry.get("widen").defaults == {"factor": 1.2}   # the first one stays


def test_registry_unknown_name_lists_the_known_names(fresh_registry):
    fresh_registry.register(Widen())
    fresh_registry.register(MeanReference())
    with pytest.raises(PluginError) as info:
        fresh_registry.get("wobbly")
    message = str(info.value)
    assert "'wobbly'" in message and "mean" in message and "widen" in message
    assert isinstance(info.value, LookupError)


def test_registry_register_returns_the_plugin_and_iterates_by_name(fresh_registry):
    w, m = Widen(), MeanReference()
    assert fresh_registry.register(w) is w
    fresh_registry.register(m)
    assert fresh_registry.names() == ["mean", "widen"]
    assert list(fresh_registry) == [m, w]


# --- entry points --------------------------------------------------------------------

@pytest.fixture()
def plugin_module(monkeypatch):
    """An importable third-party module, ``facecast_test_plugin``, holding plugins."""
    module = types.ModuleType("facecast_test_plugin")
    module.Widen = Widen
    module.widen_instance = Widen(name="widen-instance")
    module.NoMake = NoMake
    monkeypatch.setitem(sys.modules, "facecast_test_plugin", module)
    return module


def fake_entry_points(monkeypatch, group, specs):
    """Make ``importlib.metadata.entry_points`` offer ``specs`` [(name, value)] in ``group``."""
    calls = []

    def entry_points(**kwargs):
        calls.append(kwargs)
        if kwargs.get("group") != group:
            return []
        return [importlib.metadata.EntryPoint(name, value, group) for name, value in specs]

    monkeypatch.setattr(registry_module.importlib.metadata, "entry_points", entry_points)
    return calls


def test_entry_point_plugins_are_found(monkeypatch, fresh_registry, plugin_module):
    calls = fake_entry_points(monkeypatch, fresh_registry.group, [
        ("widen", "facecast_test_plugin:Widen"),                       # a class: instantiated
        ("widen-instance", "facecast_test_plugin:widen_instance")])    # an instance: as is
    fresh_registry.register(MeanReference())
    assert calls == []                                                 # lazy: nothing yet
    assert fresh_registry.names() == ["mean", "widen", "widen-instance"]
    assert isinstance(fresh_registry.get("widen"), Widen)
    assert fresh_registry.get("widen-instance") is plugin_module.widen_instance
    assert calls == [{"group": fresh_registry.group}]                  # once, cached
    fresh_registry.get("mean")
    assert len(calls) == 1


def test_entry_point_duplicate_of_a_built_in_names_both(monkeypatch, fresh_registry, plugin_module):
    plugin_module.mean_clone = Widen(name="mean")
    fake_entry_points(monkeypatch, fresh_registry.group, [("mean", "facecast_test_plugin:mean_clone")])
    fresh_registry.register(MeanReference())
    with pytest.warns(PluginWarning, match="'mean'"), pytest.raises(PluginError) as info:
        fresh_registry.get("mean")
    message = str(info.value)
    assert "'mean'" in message and "built-in" in message
    assert "entry point mean = facecast_test_plugin:mean_clone" in message


def test_entry_point_missing_a_member_is_named(monkeypatch, fresh_registry, plugin_module):
    fake_entry_points(monkeypatch, fresh_registry.group, [("no-make", "facecast_test_plugin:NoMake")])
    with pytest.warns(PluginWarning, match="no-make"), \
            pytest.raises(PluginError, match="'no-make'.*facecast_test_plugin:NoMake.*make"):
        fresh_registry.get("no-make")


def test_entry_point_that_fails_to_import_is_named(monkeypatch, fresh_registry, plugin_module):
    fake_entry_points(monkeypatch, fresh_registry.group,
                      [("ghost", "facecast_no_such_module_anywhere:Plugin")])
    with pytest.warns(PluginWarning, match="ghost"), \
            pytest.raises(PluginError, match="ghost = facecast_no_such_module_anywhere:Plugin.*failed"):
        fresh_registry.get("ghost")


def test_an_entry_point_plugin_builds_a_model(monkeypatch, plugin_module, train_corpus):
    """End to end: a third-party reference found by entry point is used by the builder."""
    from facecast.model import build as build_module
    from facecast.model.build import build_model

    registry = Registry("reference shape", ReferenceShape, "facecast.reference_shapes")
    for plugin in reference_shapes:
        registry.register(plugin)
    fake_entry_points(monkeypatch, registry.group, [("widen", "facecast_test_plugin:Widen")])
    monkeypatch.setattr(build_module, "reference_shapes", registry)
    clip = type(train_corpus)(train_corpus.root, train_corpus.clips[:1])
    model, _ = build_model(clip, variance=0.9, reference="widen",
                           reference_params={"factor": 1.5}, progress=False)
    assert model.meta["reference"] == {"name": "widen", "params": {"factor": 1.5}}
    pts = model.reference.points
    extent = pts.max(axis=0) - pts.min(axis=0)
    assert extent[0] / extent[1] > 1.3                              # it really is wider


# --- the reference-shape contract, for every registered plugin ---------------------

PLUGINS = list(reference_shapes)


def _mean_shape() -> np.ndarray:
    rng = np.random.default_rng(0)
    shapes = np.stack([talker_shape(rng.uniform(0.1, 1), rng.uniform(0.3, 1), rng.uniform(-0.4, 0.4))
                       for _ in range(20)])
    return generalised_procrustes(shapes)[0]


MEAN_SHAPE = _mean_shape()
UNITS = {"model-frame": MEAN_SHAPE, "pixels": MEAN_SHAPE * 150.0 + [80.0, 60.0]}


def test_the_built_in_plugins_are_registered():
    assert {"mean", "canonical"} <= set(reference_shapes.names())


@pytest.mark.parametrize("plugin", PLUGINS, ids=[p.name for p in PLUGINS])
class TestReferenceShapeContract:

    def test_has_the_protocol_members(self, plugin):
        assert isinstance(plugin.name, str) and plugin.name
        assert reference_shapes.get(plugin.name) is plugin
        assert all(isinstance(v, float) for v in plugin.defaults.values())
        assert callable(plugin.make)

    @pytest.mark.parametrize("units", list(UNITS))
    def test_make_returns_finite_68_by_2(self, plugin, units):
        out = np.asarray(plugin.make(UNITS[units].copy(), **plugin.defaults))
        assert out.shape == (68, 2) and np.all(np.isfinite(out))

    def test_make_is_deterministic_and_leaves_its_input_alone(self, plugin):
        given = MEAN_SHAPE.copy()
        a = plugin.make(given, **plugin.defaults)
        b = plugin.make(given, **plugin.defaults)
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(given, MEAN_SHAPE)
        assert a is not given

    @pytest.mark.parametrize("units", list(UNITS))
    def test_defaults_keep_the_mean_triangulation_unfolded(self, plugin, units):
        mean = UNITS[units]
        triangles = triangulate(mean)
        out = np.asarray(plugin.make(mean.copy(), **plugin.defaults), dtype=np.float64)
        assert np.all(signed_areas(out, triangles) > 0)

    def test_builder_places_it_at_the_requested_area(self, plugin):
        ref, params = make_reference(MEAN_SHAPE, plugin.name, None, area=4000.0)
        assert params == dict(plugin.defaults)
        assert abs(hull_area(ref.points) - 4000.0) < 1.0
        assert ref.points.min() >= 3.99

    def test_check_params_rejects_unknown_parameters(self, plugin):
        with pytest.raises(PluginError) as info:
            check_params(plugin, {"no_such_parameter": 1.0})
        message = str(info.value)
        assert repr(plugin.name) in message and "'no_such_parameter'" in message

    def test_check_params_merges_over_the_defaults(self, plugin):
        assert check_params(plugin, None) == dict(plugin.defaults)
        for key in plugin.defaults:
            merged = check_params(plugin, {key: 2})
            assert merged[key] == 2.0 and isinstance(merged[key], float)


# --- the canonical plugin ------------------------------------------------------------

def test_canonical_with_enlarge_one_is_the_mean():
    np.testing.assert_allclose(CanonicalReference().make(MEAN_SHAPE, enlarge=1.0), MEAN_SHAPE,
                               atol=0)


def test_canonical_magnifies_mouth_and_eyes_about_their_centres():
    out = CanonicalReference().make(MEAN_SHAPE, enlarge=1.5)
    for idx in (range(36, 42), range(42, 48), range(48, 68)):
        before, after = MEAN_SHAPE[list(idx)], out[list(idx)]
        np.testing.assert_allclose(after.mean(axis=0), before.mean(axis=0), atol=0.02)
        grow = (np.linalg.norm(after - after.mean(0), axis=1).mean()
                / np.linalg.norm(before - before.mean(0), axis=1).mean())
        assert 1.25 < grow < 1.5


@pytest.mark.parametrize("enlarge", [0.5, 3.5, float("nan")])
def test_canonical_refuses_enlarge_out_of_range(enlarge):
    with pytest.raises(PluginError, match="enlarge"):
        CanonicalReference().make(MEAN_SHAPE, enlarge=enlarge)


def test_canonical_needs_68_points():
    with pytest.raises(PluginError, match="68"):
        CanonicalReference().make(MEAN_SHAPE[:60])
