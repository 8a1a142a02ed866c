"""The registry's entry-point loop: one failing third-party plugin never hides the others.

Each entry point loads in its own try. A failure (it does not import, its class
raises, it does not fit the Protocol, its name is taken) is kept in
``registry.failures`` and announced by one ``PluginWarning`` naming the entry
point, its value and the reason; ``get`` of its name is a ``PluginError`` saying
the same; every other plugin loads. (The contract suites of each plugin kind are
in test_plugins.py, test_interpolation.py, test_segments.py, test_degradations.py
and test_outputs.py.)
"""

from __future__ import annotations

import importlib.metadata
import sys
import types
import warnings
from typing import Protocol

import pytest
from cli_helpers import run_cli

from facecast.errors import PluginError
from facecast.plugins import registry as registry_module
from facecast.plugins.registry import PluginWarning, Registry

GROUP = "facecast.tests.greeters"


class Greeter(Protocol):
    name: str

    def greet(self) -> str:
        ...


class Hello:
    name = "hello"

    def greet(self):
        return "hello"


class Hola:
    name = "hola"

    def greet(self):
        return "hola"


class NoGreet:                      # does not fit the Protocol
    name = "mute"


class Explodes:                     # its constructor raises
    name = "boom"

    def __init__(self):
        raise RuntimeError("no licence file")

    def greet(self):
        return "boom"


@pytest.fixture()
def plugins(monkeypatch):
    """An importable third-party module, ``facecast_test_greeters``, holding plugins."""
    module = types.ModuleType("facecast_test_greeters")
    for cls in (Hello, Hola, NoGreet, Explodes):
        setattr(module, cls.__name__, cls)
    module.other_hello = Hello()
    monkeypatch.setitem(sys.modules, "facecast_test_greeters", module)
    return module


def offer(monkeypatch, specs, group=GROUP):
    """Make ``importlib.metadata.entry_points(group=group)`` offer ``specs`` [(name, value)], in order."""
    def entry_points(**kwargs):
        if kwargs.get("group") != group:
            return []
        return [importlib.metadata.EntryPoint(name, value, group) for name, value in specs]

    monkeypatch.setattr(registry_module.importlib.metadata, "entry_points", entry_points)


@pytest.fixture()
def greeters() -> Registry:
    registry = Registry("greeter", Greeter, GROUP)
    registry.register(Hello())
    return registry


# Bad plugins of every kind, each with the entry point's name and what its failure must say.
BAD = {
    "import": (("ghost", "facecast_no_such_module_anywhere:Plugin"), "ModuleNotFoundError"),
    "attribute": (("typo", "facecast_test_greeters:Helo"), "AttributeError"),
    "constructor": (("boom", "facecast_test_greeters:Explodes"), "RuntimeError: no licence file"),
    "protocol": (("mute", "facecast_test_greeters:NoGreet"), "missing greet required by Greeter"),
    "duplicate": (("hello", "facecast_test_greeters:other_hello"), "registered twice"),
}


def _names(registry):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PluginWarning)
        return registry.names()


@pytest.mark.parametrize("kind", list(BAD))
def test_a_bad_plugin_before_a_good_one_does_not_hide_it(monkeypatch, plugins, greeters, kind):
    (bad, value), _ = BAD[kind]
    offer(monkeypatch, [(bad, value), ("hola", "facecast_test_greeters:Hola")])
    assert "hola" in _names(greeters)
    assert greeters.get("hola").greet() == "hola"
    assert bad not in greeters.names()          # listed nowhere that offers it for use


@pytest.mark.parametrize("kind", list(BAD))
def test_the_bad_plugin_is_reported_by_name_value_and_reason(monkeypatch, plugins, greeters, kind):
    (bad, value), reason = BAD[kind]
    offer(monkeypatch, [(bad, value), ("hola", "facecast_test_greeters:Hola")])
    with pytest.warns(PluginWarning) as caught:
        greeters.names()
    assert len(caught) == 1
    text = str(caught[0].message)
    assert f"'{bad}'" in text and f"entry point {bad} = {value}" in text and reason in text
    [failure] = greeters.failures
    assert (failure.kind, failure.entry_point, failure.value) == ("greeter", bad, value)
    assert reason in failure.error and bad in failure.names
    with warnings.catch_warnings():
        warnings.simplefilter("error", PluginWarning)  # loaded once: no second warning
        greeters.names()
        assert len(greeters.failures) == 1


@pytest.mark.parametrize("kind", list(BAD))
def test_asking_for_the_bad_plugin_is_a_clear_error_naming_it(monkeypatch, plugins, greeters, kind):
    (bad, value), reason = BAD[kind]
    offer(monkeypatch, [(bad, value), ("hola", "facecast_test_greeters:Hola")])
    _names(greeters)
    assert greeters.get("hola").greet() == "hola"
    with pytest.raises(PluginError) as info:
        greeters.get(bad)
    text = str(info.value)
    assert f"greeter plugin '{bad}'" in text and f"entry point {bad} = {value}" in text
    assert "failed to load" in text and reason in text
    assert isinstance(info.value, LookupError)


def test_a_duplicate_still_errors_naming_both_and_the_rest_load(monkeypatch, plugins, greeters):
    plugins.hola_a, plugins.hola_b = Hola(), Hola()
    plugins.Bonjour = type("Bonjour", (), {"name": "bonjour", "greet": lambda self: "bonjour"})
    offer(monkeypatch, [("hola", "facecast_test_greeters:hola_a"),
                        ("hola", "facecast_test_greeters:hola_b"),
                        ("hello", "facecast_test_greeters:other_hello"),       # a built-in's name
                        ("bonjour", "facecast_test_greeters:Bonjour")])
    assert _names(greeters) == ["bonjour"]      # neither twin may shadow the other, nor a built-in
    with pytest.raises(PluginError) as info:
        greeters.get("hola")
    text = str(info.value)
    assert "'hola'" in text and "registered twice" in text
    assert "entry point hola = facecast_test_greeters:hola_a" in text
    assert "entry point hola = facecast_test_greeters:hola_b" in text
    with pytest.raises(PluginError) as info:
        greeters.get("hello")
    text = str(info.value)
    assert "'hello'" in text and "built-in" in text
    assert "entry point hello = facecast_test_greeters:other_hello" in text
    assert [f.entry_point for f in greeters.failures] == ["hola", "hello"]


def test_the_same_entry_point_twice_is_not_a_duplicate(monkeypatch, plugins, greeters):
    """One package found on two paths offers its entry point twice: the same source, no clash."""
    offer(monkeypatch, [("hola", "facecast_test_greeters:Hola"), ("hola", "facecast_test_greeters:Hola")])
    with warnings.catch_warnings():
        warnings.simplefilter("error", PluginWarning)
        assert greeters.names() == ["hello", "hola"] and greeters.failures == []


def test_a_plugin_under_another_name_fails_under_both(monkeypatch, plugins, greeters):
    plugins.Quiet = type("Quiet", (), {"name": "quiet"})        # no greet; entry point "shh"
    offer(monkeypatch, [("shh", "facecast_test_greeters:Quiet"), ("hola", "facecast_test_greeters:Hola")])
    assert _names(greeters) == ["hello", "hola"]
    for name in ("shh", "quiet"):
        with pytest.raises(PluginError, match="'shh'.*facecast_test_greeters:Quiet.*missing greet"):
            greeters.get(name)


def test_an_unknown_name_lists_the_known_and_the_failed(monkeypatch, plugins, greeters):
    offer(monkeypatch, [("ghost", "facecast_no_such_module_anywhere:Plugin"),
                        ("hola", "facecast_test_greeters:Hola")])
    with pytest.warns(PluginWarning), pytest.raises(PluginError) as info:
        greeters.get("salut")
    text = str(info.value)
    assert "unknown greeter 'salut'; known: hello, hola" in text
    assert "not loaded: ghost (facecast_no_such_module_anywhere:Plugin)" in text


# ---------------------------------------------------------------- through the stock CLI


def test_a_broken_output_plugin_does_not_stop_facecast_play(monkeypatch, plugins, capsys, tmp_path):
    """Before, any broken facecast.outputs package made every ``facecast play`` fail at start."""
    from facecast.player import sinks
    from facecast.plugins.outputs import Output

    fresh = Registry("output", Output, "facecast.tests.outputs")
    for plugin in sinks.outputs:
        fresh.register(plugin)
    monkeypatch.setattr(sinks, "outputs", fresh)
    offer(monkeypatch, [("ghost", "facecast_no_such_module_anywhere:Plugin")], group=fresh.group)
    base = ["play", "--connect", "tcp://127.0.0.1:9", "--cache", tmp_path / "cache", "--timeout", "0.3"]
    # the built-in mp4 output still opens: play runs and ends for want of a publisher
    with pytest.warns(PluginWarning, match="ghost = facecast_no_such_module_anywhere:Plugin"):
        code, out, err = run_cli(base + ["-o", tmp_path / "x.mp4"], capsys)
    assert code == 2 and "no frame received" in err and "ghost" not in err
    # asking for the broken one is one clear line naming it
    code, out, err = run_cli(base + ["--to", "ghost:x"], capsys)
    assert code == 2
    assert err.strip().splitlines()[-1].startswith("facecast: error: output plugin 'ghost' "
                                                   "(entry point ghost = facecast_no_such_module_anywhere"
                                                   ":Plugin) failed to load: ModuleNotFoundError")
