"""Caches of per-clip arrays (features, projected parameters) as one .npz each.

A cache is an optimisation, never an input: a missing, broken or foreign file reads
as empty and is rebuilt; writing goes through a temporary file so a crash never
leaves half a cache behind.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def read_cache(path: Path | None) -> dict[str, np.ndarray]:
    """Every array of the cache at ``path``; empty if there is none or it cannot be read."""
    if path is None or not path.is_file():
        return {}
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError):
        return {}              # a broken cache is rebuilt, never trusted


def write_cache(path: Path | None, arrays: dict[str, np.ndarray]) -> None:
    """Replace the cache at ``path`` (no-op without one) atomically."""
    if path is None:
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".part")
    with open(tmp, "wb") as f:
        np.savez(f, **arrays)
    tmp.replace(path)
