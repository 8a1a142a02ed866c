"""Target phones and durations: from text (dictionary plus inventory statistics) or a timing file.

Durations from text: the mean duration of the inventory's units with the same
triphone; failing that, the mean over units matching the left or the right
context; failing that, the phone's mean; failing that, 80 ms. Silence at both
ends lasts ``pause`` seconds. A speaking rate r divides every duration by r.

A timing file gives the times instead (for a TTS system or a signing avatar's
timeline), in seconds from the start:
- a Praat TextGrid with a "phones" tier (phones as CMUdict ARPAbet, stress
  digits allowed), or with only a "words" tier;
- JSON: {"phones": [{"phone": "B", "start": 0.30, "end": 0.36}, ...]} or
  {"words": [{"word": "bin", "start": 0.30, "end": 0.52}, ...]}.
Words are turned into phones through the dictionary and their time shared
among the phones in proportion to the predicted durations. Gaps between
intervals, and the time before the first, become silence.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from facecast.errors import FacecastError
from facecast.speech.inventory import EDGE
from facecast.speech.lexicon import SILENCE, SILENCE_WORDS, pronunciations, strip_stress, text_to_phones
from facecast.speech.textgrid import Interval, read_tiers

DEFAULT_DURATION = 0.08


class TimingError(FacecastError, ValueError):
    """A timing file or argument cannot be used; the message names the file and the entry."""


class DurationModel:
    """Mean unit durations of an inventory by triphone, by one-sided context and by phone."""

    def __init__(self, inv):
        self.tri: dict = {}
        self.left: dict = {}
        self.right: dict = {}
        self.phone: dict = {}
        for l, p, r, d in zip(inv.left.tolist(), inv.phone.tolist(), inv.right.tolist(),
                              inv.duration.tolist()):
            for table, key in ((self.tri, (l, p, r)), (self.left, (l, p)),
                               (self.right, (p, r)), (self.phone, p)):
                table.setdefault(key, []).append(d)

    def predict(self, left: str, phone: str, right: str) -> float:
        for table, key in ((self.tri, (left, phone, right)),):
            if key in table:
                return float(np.mean(table[key]))
        both = self.left.get((left, phone), []) + self.right.get((phone, right), [])
        if both:
            return float(np.mean(both))
        if phone in self.phone:
            return float(np.mean(self.phone[phone]))
        return DEFAULT_DURATION


def _lay_out(phones: list[str], durations: list[float], start: float = 0.0) -> list[Interval]:
    out, t = [], start
    for p, d in zip(phones, durations):
        out.append(Interval(t, t + d, p))
        t += d
    return out


def targets_from_text(text: str, durations: DurationModel, rate: float = 1.0, pause: float = 0.3,
                      spell_unknown: bool = False, on_fallback=None) -> list[Interval]:
    """Silence, the phones of ``text`` with predicted durations, silence."""
    if not rate > 0:
        raise TimingError(f"rate: must be positive, got {rate}")
    phones = [SILENCE] + [p for _w, ps in text_to_phones(text, spell_unknown, on_fallback) for p in ps] + [SILENCE]
    durs = []
    for i, p in enumerate(phones):
        if p == SILENCE and i in (0, len(phones) - 1):
            durs.append(pause)
            continue
        left = phones[i - 1] if i else EDGE
        right = phones[i + 1] if i + 1 < len(phones) else EDGE
        durs.append(durations.predict(left, p, right) / rate)
    return _lay_out(phones, durs)


def _with_silence(items: list[Interval], where: str) -> list[Interval]:
    """Sorted, checked intervals with silence filling the gaps and the start."""
    out: list[Interval] = []
    t = 0.0
    for k, iv in enumerate(items):
        if not (np.isfinite(iv.start) and np.isfinite(iv.end)) or iv.end <= iv.start:
            raise TimingError(f"{where}: entry {k + 1} ({iv.label!r}): needs start < end, got "
                              f"{iv.start}..{iv.end}")
        if iv.start < t - 1e-6:
            raise TimingError(f"{where}: entry {k + 1} ({iv.label!r}) starts at {iv.start}, before "
                              f"the previous one ends ({t}); entries must be in order and not overlap")
        if iv.start > t + 1e-6:
            out.append(Interval(t, iv.start, SILENCE))
        out.append(iv)
        t = iv.end
    if not out:
        raise TimingError(f"{where}: no entries")
    if out[-1].label != SILENCE:
        out.append(Interval(t, t + 0.2, SILENCE))
    # merge neighbouring silences
    merged: list[Interval] = []
    for iv in out:
        if merged and iv.label == SILENCE and merged[-1].label == SILENCE:
            merged[-1] = Interval(merged[-1].start, iv.end, SILENCE)
        else:
            merged.append(iv)
    return merged


def _phone_label(label: str, where: str, known) -> str:
    p = strip_stress([label.upper()])[0] if label.lower() not in SILENCE_WORDS + ("",) else SILENCE
    if p != SILENCE and p not in known:
        raise TimingError(f"{where}: unknown phone {label!r} (expected a CMUdict ARPAbet symbol or sil)")
    return p


def _words_to_phones(words: list[Interval], durations: DurationModel, where: str) -> list[Interval]:
    out = []
    for w in words:
        if w.label.lower() in SILENCE_WORDS:
            out.append(Interval(w.start, w.end, SILENCE))
            continue
        try:
            phones = list(pronunciations(w.label)[0])
        except FacecastError as exc:
            raise TimingError(f"{where}: {exc}") from None
        pred = np.array([durations.predict(phones[i - 1] if i else EDGE, p,
                                           phones[i + 1] if i + 1 < len(phones) else EDGE)
                         for i, p in enumerate(phones)])
        edges = w.start + np.concatenate([[0], np.cumsum(pred)]) * (w.end - w.start) / pred.sum()
        out += [Interval(float(edges[i]), float(edges[i + 1]), p) for i, p in enumerate(phones)]
    return out


ARPABET = {"AA", "AE", "AH", "AO", "AW", "AY", "B", "CH", "D", "DH", "EH", "ER", "EY", "F", "G", "HH",
           "IH", "IY", "JH", "K", "L", "M", "N", "NG", "OW", "OY", "P", "R", "S", "SH", "T", "TH", "UH",
           "UW", "V", "W", "Y", "Z", "ZH"}


def targets_from_file(path: str | Path, durations: DurationModel) -> list[Interval]:
    """Timed target phones from a TextGrid or JSON timing file (module docstring)."""
    path = Path(path)
    if not path.is_file():
        raise TimingError(f"{path}: timing file not found")
    if path.suffix.lower() == ".textgrid":
        tiers = read_tiers(path)
        if "phones" in tiers:
            items = [Interval(iv.start, iv.end, _phone_label(iv.label, f"{path}: phones tier", ARPABET))
                     for iv in tiers["phones"]]
            return _with_silence(items, f"{path}: phones tier")
        words = tiers.get("words") or (next(iter(tiers.values())) if tiers else None)
        if not words:
            raise TimingError(f"{path}: no \"phones\" or \"words\" tier with intervals")
        return _with_silence(_words_to_phones(words, durations, str(path)), f"{path}: words tier")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise TimingError(f"{path}: not a JSON timing file: {exc}") from None
    if not isinstance(data, dict) or not ({"phones", "words"} & set(data)):
        raise TimingError(f"{path}: expected a JSON object with a \"phones\" or \"words\" list")
    key = "phones" if "phones" in data else "words"
    entries = data[key]
    if not isinstance(entries, list):
        raise TimingError(f"{path}: \"{key}\" must be a list")
    items = []
    label_key = "phone" if key == "phones" else "word"
    for k, e in enumerate(entries):
        where = f"{path}: {key}[{k}]"
        if not isinstance(e, dict) or label_key not in e or "start" not in e or "end" not in e:
            raise TimingError(f"{where}: expected {{\"{label_key}\": ..., \"start\": s, \"end\": s}}")
        if not isinstance(e[label_key], str):
            raise TimingError(f"{where}: \"{label_key}\" must be a string")
        try:
            start, end = float(e["start"]), float(e["end"])
        except (TypeError, ValueError):
            raise TimingError(f"{where}: start and end must be numbers (seconds)") from None
        label = _phone_label(e[label_key], where, ARPABET) if key == "phones" else e[label_key]
        items.append(Interval(start, end, label))
    if key == "words":
        _with_silence(items, f"{path}: words")          # check order and times first
        items = _words_to_phones(items, durations, str(path))
    return _with_silence(items, f"{path}: {key}")
