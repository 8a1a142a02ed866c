"""Shared helpers of the benchmarks: where the corpus is, and medians."""

from __future__ import annotations

import statistics
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CORPUS = ROOT.parent / "shared" / "data" / "grid-s1"
OUT = ROOT / "out" / "bench"


def need_corpus(path: Path = CORPUS) -> Path:
    if not (path / "video").is_dir():
        sys.exit(f"benchmark needs the corpus at {path} (or pass --corpus)")
    return path


def median(values) -> float:
    return float(statistics.median(values))
