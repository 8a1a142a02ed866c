"""A registry of named plugins that satisfy a declared Protocol.

Built-ins register explicitly at import; third-party plugins arrive through one
lazy loop over ``importlib.metadata.entry_points(group=...)``, run on first use
and cached. A plugin that lacks an attribute of the Protocol, or a name
registered twice, is a ``PluginError`` that names the plugin (and, for
duplicates, both sources).

``register`` raises at once: it is called by code that ships with the plugin.
Entry points are other people's packages, so each one loads in its own ``try``
and one that fails (it does not import, does not fit the Protocol, or takes a
name already taken) never hides the others:

- it is recorded in ``registry.failures`` (a ``PluginFailure`` naming the entry
  point, its value and the error) and announced once by a ``PluginWarning``;
- its names (the entry point's, and the plugin's own if it got that far) are
  left out of ``names()`` and iteration, and ``get`` of one of them raises a
  ``PluginError`` saying which entry point failed and why;
- a duplicate makes its name unusable, whichever came first: ``get`` raises
  naming both sources, so a third-party package can never silently shadow, or
  be shadowed by, another plugin of the same name.
"""

from __future__ import annotations

import importlib.metadata
import warnings
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

from facecast.errors import PluginError

__all__ = ["Registry", "PluginFailure", "PluginWarning"]

P = TypeVar("P")


class PluginWarning(UserWarning):
    """A third-party plugin's entry point failed to load; the others loaded."""


@dataclass(frozen=True)
class PluginFailure:
    """One entry point that did not load, and why."""

    kind: str                 # the registry's kind, e.g. "interpolator"
    entry_point: str          # the entry point's name
    value: str                # what it points at, "module:attribute"
    error: str                # the reason, one line
    names: tuple[str, ...]    # every name that now refers to this failure
    exception: BaseException | None = field(default=None, compare=False, repr=False)  # if one was raised

    @property
    def source(self) -> str:
        return f"entry point {self.entry_point} = {self.value}"

    def message(self) -> str:
        return f"{self.kind} plugin {self.entry_point!r} ({self.source}) failed to load: {self.error}"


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
        self._failures: list[PluginFailure] = []
        self._failed: dict[str, PluginFailure] = {}      # name -> why it cannot be used
        self._entry_points_loaded = False

    def _misfit(self, plugin: Any) -> str | None:
        """Why ``plugin`` does not fit the Protocol (one line), or None if it does."""
        name = getattr(plugin, "name", None)
        if not isinstance(name, str) or not name:
            return "has no string 'name'"
        missing = [m for m in _required_members(self.protocol) if not hasattr(plugin, m)]
        if missing:
            return f"missing {', '.join(missing)} required by {self.protocol.__name__}"
        return None

    def register(self, plugin: P, source: str = "built-in") -> P:
        """Check ``plugin`` against the Protocol and add it under ``plugin.name``."""
        misfit = self._misfit(plugin)
        name = getattr(plugin, "name", None)
        if misfit is not None:
            named = f" {name!r}" if isinstance(name, str) and name else ""
            raise PluginError(f"{self.kind} plugin{named} from {source}: {misfit}")
        if name in self._plugins:
            raise PluginError(f"{self.kind} plugin {name!r}: registered twice, "
                              f"by {self._sources[name]} and by {source}")
        self._plugins[name] = plugin
        self._sources[name] = source
        return plugin

    def _load_entry_points(self) -> None:
        # Set first: a plugin whose import asks this registry for a name must not recurse.
        if self._entry_points_loaded:
            return
        self._entry_points_loaded = True
        for ep in importlib.metadata.entry_points(group=self.group):
            self._load_one(ep)

    def _load_one(self, ep: Any) -> None:
        """Load and register one entry point; a failure is recorded and warned of, never raised."""
        source = f"entry point {ep.name} = {ep.value}"
        names = [ep.name]
        raised = None
        try:
            obj: Any = ep.load()
            plugin = obj() if isinstance(obj, type) else obj
            own = getattr(plugin, "name", None)
            if isinstance(own, str) and own and own not in names:
                names.append(own)
            reason = self._misfit(plugin)
            if reason is None and own in self._plugins:
                if self._sources[own] == source:
                    return                  # the same entry point offered twice (one package, two paths)
                reason = f"the name {own!r} is registered twice, by {self._sources[own]} and by {source}"
        except Exception as exc:  # noqa: BLE001 (a broken package must not hide the others)
            reason, raised = f"{type(exc).__name__}: {exc}", exc
        if reason is None:
            self.register(plugin, source)
            return
        failure = PluginFailure(self.kind, ep.name, ep.value, reason, tuple(names), raised)
        self._failures.append(failure)
        for name in names:
            self._failed.setdefault(name, failure)
        warnings.warn(failure.message(), PluginWarning, stacklevel=4)

    @property
    def failures(self) -> list[PluginFailure]:
        """The entry points that failed to load, in the order they were tried."""
        self._load_entry_points()
        return list(self._failures)

    def get(self, name: str) -> P:
        """The plugin called ``name``; the error names a failed entry point, or lists the known names."""
        self._load_entry_points()
        failure = self._failed.get(name)
        if failure is not None:
            raise PluginError(failure.message()) from None
        try:
            return self._plugins[name]
        except KeyError:
            failed = "".join(f"; not loaded: {f.entry_point} ({f.value})" for f in self._failures)
            raise PluginError(f"unknown {self.kind} {name!r}; known: {', '.join(self.names())}"
                              f"{failed}") from None

    def names(self) -> list[str]:
        """The names that ``get`` answers with a plugin, sorted."""
        self._load_entry_points()
        return sorted(n for n in self._plugins if n not in self._failed)

    def __iter__(self) -> Iterator[P]:
        return iter(self._plugins[n] for n in self.names())
