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
    from facecast.files import atomic_write
    with atomic_write(path) as f:       # an exclusive temporary file beside it, then renamed
        np.savez(f, **arrays)


def source_id(*paths) -> str:
    """Which files a cached entry was computed from: resolved path, size and mtime of each.

    Clip names alone do not identify a clip: GRID's talkers share sentence codes
    ("bbaf2n" exists for every talker), so a cache keyed by name would hand one
    talker's features to another's clip."""
    parts = []
    for p in paths:
        p = Path(p)
        try:
            st = p.stat()
            parts.append(f"{p.resolve()}:{st.st_size}:{st.st_mtime_ns}")
        except OSError:
            parts.append(f"{p}:missing")
    return "|".join(parts)


def is_current(stored: dict[str, np.ndarray], name: str, source: str) -> bool:
    """Whether ``stored`` holds ``name`` computed from ``source`` (``source_id``)."""
    key = f"{name}.source"
    return key in stored and str(stored[key]) == source
