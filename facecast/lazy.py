"""Package exports loaded on first use.

A subsystem's ``__init__`` names what it exports and where each name lives, and
nothing is imported until a name is asked for: importing the decoder
(``facecast.codec.bitstream``) must not load the encoder, the model builder,
OpenCV or PyAV (tests/test_layout.py checks it).
"""

from __future__ import annotations

import importlib
from typing import Callable


def lazy_exports(package: str, exports: dict[str, list[str]]) -> tuple[list[str], Callable]:
    """``(__all__, __getattr__)`` for ``package``, from ``{".module": [names]}``."""
    where = {name: module for module, names in exports.items() for name in names}

    def __getattr__(name: str):
        module = where.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        return getattr(importlib.import_module(module, package), name)

    return sorted(where), __getattr__
