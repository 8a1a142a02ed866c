"""A registry of named plugins that satisfy a declared Protocol.

Built-ins register explicitly at import; third-party plugins arrive through one
lazy loop over ``importlib.metadata.entry_points(group=...)``. A plugin that
lacks an attribute of the Protocol, or a name registered twice, is a
``PluginError`` that names the plugin (and, for duplicates, both sources).
"""

from __future__ import annotations

import importlib.metadata
from collections.abc import Iterator
from typing import Any, Generic, TypeVar

from facecast.errors import PluginError

P = TypeVar("P")


def _required_members(protocol: type) -> list[str]:
    names = set(getattr(protocol, "__annotations__", {}))
    names |= {n for n, v in vars(protocol).items() if callable(v) and not n.startswith("_")}
    return sorted(names)


class Registry(Generic[P]):
    """Plugins of one kind, by name."""

    def __init__(self, kind: str, protocol: type, entry_point_group: str):
        self.kind = kind
        self.protocol = protocol
        self.group = entry_point_group
        self._plugins: dict[str, P] = {}
        self._sources: dict[str, str] = {}
        self._entry_points_loaded = False

    def register(self, plugin: P, source: str = "built-in") -> P:
        """Check ``plugin`` against the Protocol and add it under ``plugin.name``."""
        name = getattr(plugin, "name", None)
        if not isinstance(name, str) or not name:
            raise PluginError(f"{self.kind} plugin from {source}: has no string 'name'")
        missing = [m for m in _required_members(self.protocol) if not hasattr(plugin, m)]
        if missing:
            raise PluginError(f"{self.kind} plugin {name!r} from {source}: "
                              f"missing {', '.join(missing)} required by {self.protocol.__name__}")
        if name in self._plugins:
            raise PluginError(f"{self.kind} plugin {name!r}: registered twice, "
                              f"by {self._sources[name]} and by {source}")
        self._plugins[name] = plugin
        self._sources[name] = source
        return plugin

    def _load_entry_points(self) -> None:
        if self._entry_points_loaded:
            return
        self._entry_points_loaded = True
        for ep in importlib.metadata.entry_points(group=self.group):
            source = f"entry point {ep.name} = {ep.value}"
            try:
                obj: Any = ep.load()
            except Exception as exc:  # a broken third-party package must not hide the others
                raise PluginError(f"{self.kind} plugin from {source}: failed to load: {exc}") from exc
            self.register(obj() if isinstance(obj, type) else obj, source)

    def get(self, name: str) -> P:
        """The plugin called ``name``; the error lists the known names."""
        self._load_entry_points()
        try:
            return self._plugins[name]
        except KeyError:
            raise PluginError(f"unknown {self.kind} {name!r}; known: {', '.join(self.names())}") from None

    def names(self) -> list[str]:
        self._load_entry_points()
        return sorted(self._plugins)

    def __iter__(self) -> Iterator[P]:
        return iter(self._plugins[n] for n in self.names())
