"""Praat TextGrids with a "words" and a "phones" tier (spec/textgrid.md).

Written in Praat's long text format; read back by the corpus's TextGrid
tokeniser (long or short format), every tier kept.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from facecast.corpus.reader import read_text, textgrid_tokens  # the corpus reader's TextGrid lexer
from facecast.errors import CorpusError


@dataclass(frozen=True)
class Interval:
    start: float
    end: float
    label: str


def _quote(text: str) -> str:
    return '"' + text.replace('"', '""') + '"'


def format_textgrid(tiers: dict[str, list[Interval]], xmax: float) -> str:
    """A long-format TextGrid of ``tiers`` (name -> intervals), gaps filled with empty ones."""
    lines = ['File type = "ooTextFile"', 'Object class = "TextGrid"', "",
             "xmin = 0", f"xmax = {xmax:.6f}", "tiers? <exists>", f"size = {len(tiers)}", "item []:"]
    for n, (name, intervals) in enumerate(tiers.items(), 1):
        filled: list[Interval] = []
        t = 0.0
        for iv in intervals:
            if iv.start > t + 1e-9:
                filled.append(Interval(t, iv.start, ""))
            filled.append(iv)
            t = iv.end
        if t < xmax - 1e-9:
            filled.append(Interval(t, xmax, ""))
        lines += [f"    item [{n}]:", '        class = "IntervalTier"', f"        name = {_quote(name)}",
                  "        xmin = 0", f"        xmax = {xmax:.6f}",
                  f"        intervals: size = {len(filled)}"]
        for k, iv in enumerate(filled, 1):
            lines += [f"        intervals [{k}]:", f"            xmin = {iv.start:.6f}",
                      f"            xmax = {iv.end:.6f}", f"            text = {_quote(iv.label)}"]
    return "\n".join(lines) + "\n"


def write_textgrid(path: str | Path, tiers: dict[str, list[Interval]], xmax: float) -> None:
    path = Path(path)
    from facecast.files import write_text
    write_text(path, format_textgrid(tiers, xmax))   # an exclusive temporary file, then renamed


def read_tiers(path: str | Path) -> dict[str, list[Interval]]:
    """Every IntervalTier of a TextGrid, by name, empty intervals dropped."""
    path = Path(path)
    tokens = textgrid_tokens(path, read_text(path))
    pos = 0

    def take(kind, what):
        nonlocal pos
        if pos >= len(tokens):
            raise CorpusError(f"{path}: file ends where {what} was expected")
        line, value = tokens[pos]
        if not isinstance(value, kind) or (kind is str and type(value) is not str):
            raise CorpusError(f"{path}:{line}: expected {what}, got {value!r}")
        pos += 1
        return value

    if take(str, '"ooTextFile"') != "ooTextFile" or take(str, '"TextGrid"') != "TextGrid":
        raise CorpusError(f"{path}: not a Praat TextGrid")
    take(float, "xmin")
    take(float, "xmax")
    pos += 1                                  # <exists>
    tiers: dict[str, list[Interval]] = {}
    for _ in range(int(take(float, "the number of tiers"))):
        cls, name = take(str, "a tier class"), take(str, "a tier name")
        take(float, "tier xmin")
        take(float, "tier xmax")
        n = int(take(float, "the number of intervals"))
        items = []
        for _ in range(n):
            if cls == "IntervalTier":
                a, b, label = take(float, "xmin"), take(float, "xmax"), take(str, "text")
                if not (math.isfinite(a) and math.isfinite(b) and 0 <= a <= b):
                    raise CorpusError(f"{path}: tier {name!r}: bad interval {a}..{b}")
                if label.strip():
                    items.append(Interval(a, b, label.strip()))
            else:
                take(float, "point time")
                take(str, "point mark")
        if cls == "IntervalTier":
            tiers[name] = items
    return tiers


def read_phones(path: str | Path) -> list[Interval]:
    """The "phones" tier of a TextGrid; CorpusError naming the file if it has none."""
    tiers = read_tiers(path)
    if "phones" not in tiers:
        raise CorpusError(f"{path}: no IntervalTier named \"phones\" (tiers: {', '.join(tiers) or 'none'})")
    if not tiers["phones"]:
        raise CorpusError(f"{path}: the \"phones\" tier is empty")
    return tiers["phones"]
