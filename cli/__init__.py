"""The ``facecast`` command line: ``main`` builds the parser from each subsystem's commands.

``main`` (the parser and dispatch), ``args`` (argument types and the JSON emitter
every command shares), and one module per group of commands: ``codec``, ``net``,
``track``, ``speech``, ``perceptual``, ``demo``.
"""

from facecast.lazy import lazy_exports

__all__, __getattr__ = lazy_exports(__name__, {".main": ["main"]})
