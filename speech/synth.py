"""Visual speech synthesis by triphone concatenation (design paper, section 4).

For each target phone a unit is chosen from the inventory (``select_units``):
ideally the same phone in the same triphone context, as the paper does; where
none exists, units matching one side, then units whose contexts are in the
same viseme classes, then (for a phone the inventory lacks) a phone of the same
viseme class. The choice among candidates is unit selection's: a target cost
(context mismatch, duration mismatch) plus a join cost (the jump in c where
two units meet; zero for units that were neighbours in the recording),
minimised by dynamic programming.

Each chosen unit's triphone (its phone and both recorded neighbours) is mapped
onto the target's triphone by a piecewise-linear time warp, so its centre phone
takes the target duration, and resampled at the output frame times with an
interpolating cubic B-spline through its frames (``bspline_resample``). The
units are then weighted by windows centred on their phones that sum to one
(``phone_windows``: raised-cosine cross-fades between neighbouring phone
centres, the overlap that models coarticulation) and added.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import PchipInterpolator, make_interp_spline

from facecast.errors import FacecastError
from facecast.speech.inventory import EDGE, Inventory, clip_rest
from facecast.speech.lexicon import VISEME_OF, VISEMES
from facecast.speech.textgrid import Interval


class SynthesisError(FacecastError, ValueError):
    """A target cannot be synthesised from the inventory (the message names the phone)."""


# --------------------------------------------------------------------------- resampling


def bspline_resample(times: np.ndarray, values: np.ndarray, new_times: np.ndarray) -> np.ndarray:
    """Values at ``new_times`` of the interpolating cubic B-spline through (times, values).

    The spline is scipy's not-a-knot cubic, which reproduces every polynomial of
    degree three or less exactly; fewer than four samples get the highest degree
    they allow. Times outside the samples are held at the end values.
    """
    times = np.asarray(times, dtype=np.float64)
    values = np.asarray(values, dtype=np.float64)
    new_times = np.clip(np.asarray(new_times, dtype=np.float64), times[0], times[-1])
    if len(times) == 1:
        return np.repeat(values[:1], len(new_times), axis=0)
    spline = make_interp_spline(times, values, k=min(3, len(times) - 1), axis=0)
    return spline(new_times)


def piecewise_warp(target_knots, source_knots, t: np.ndarray) -> np.ndarray:
    """Map target times to source times through matching knots (slope 1 outside them).

    Knot pairs where either side does not advance are dropped, so a missing
    neighbour (a clip edge) just shortens the mapping.
    """
    tk, sk = [target_knots[0]], [source_knots[0]]
    for a, b in zip(target_knots[1:], source_knots[1:]):
        if a > tk[-1] + 1e-9 and b > sk[-1] + 1e-9:
            tk.append(a)
            sk.append(b)
    tk, sk = np.array(tk), np.array(sk)
    t = np.asarray(t, dtype=np.float64)
    out = np.interp(t, tk, sk)
    out = np.where(t < tk[0], sk[0] + (t - tk[0]), out)
    return np.where(t > tk[-1], sk[-1] + (t - tk[-1]), out)


def phone_windows(starts: np.ndarray, ends: np.ndarray, times: np.ndarray,
                  overlap: float = 1.0) -> np.ndarray:
    """(n_phones, n_times) weights of the units, each centred on its phone, summing to one.

    Each unit's raw window is one over its own phone and falls with a raised
    cosine to zero a fraction ``overlap`` of the way into each neighbouring phone
    (the unit's triphone holds the frames it needs there). The windows are then
    divided by their sum, so they sum to one wherever units overlap. overlap = 1
    spreads every unit over its whole triphone (the paper's window on each
    triphone: three units share each phone, the centre one counting most);
    overlap = 0.5 fades from phone centre to phone centre; overlap = 0 is hard
    concatenation (each unit alone inside its own phone).
    """
    starts, ends = np.asarray(starts, float), np.asarray(ends, float)
    times = np.asarray(times, float)
    n = len(starts)
    raw = np.zeros((n, len(times)))
    # own phone: [start, end); the last phone also owns every later time, the first every earlier one
    phone_of = np.clip(np.searchsorted(ends, times, side="right"), 0, n - 1)
    raw[phone_of, np.arange(len(times))] = 1.0
    if overlap > 0:
        for i in range(n):
            if i + 1 < n:              # into the right neighbour
                span = overlap * (ends[i + 1] - starts[i + 1])
                x = (times - starts[i + 1]) / max(span, 1e-12)
                inside = (x >= 0) & (x < 1) & (phone_of == i + 1)
                raw[i, inside] = np.cos(0.5 * np.pi * x[inside]) ** 2
            if i > 0:                  # into the left neighbour
                span = overlap * (ends[i - 1] - starts[i - 1])
                x = (ends[i - 1] - times) / max(span, 1e-12)
                inside = (x > 0) & (x < 1) & (phone_of == i - 1)
                raw[i, inside] = np.cos(0.5 * np.pi * x[inside]) ** 2
    return raw / raw.sum(axis=0, keepdims=True)


# --------------------------------------------------------------------------- unit selection


@dataclass(frozen=True)
class Weights:
    """Unit-selection cost weights.

    Duration 1 and join 0.3 were chosen by five-fold cross-validation over the
    inventory's own clips with the mouth speech model (benchmarks/bench_speech_weights.py:
    corr 0.775 against 0.754 for the earlier 0.5 / 1.0, +0.021 +- 0.007 paired; a smooth
    optimum, every join of 0.1-0.3 with duration 1-2 within 0.01 of it). ``expected``
    (``UnitIndex.expected_mid``) adds +0.012 there, and +0.029 where whole command
    words are missing from the inventory (``--folds first-word``).
    """

    same_class: float = 0.6     # context phone differs but looks alike (same viseme class)
    other: float = 1.0          # context phone differs and looks different
    duration: float = 1.0       # |log(unit duration / target duration)|
    expected: float = 1.0       # distance of the unit's mid-phone c from the expected face
    join: float = 0.3           # jump in c at the join, in units of the c standard deviation
    substitute: float = 3.0     # the phone itself replaced by one of its viseme class
    candidates: int = 40        # kept per target after the target cost


def viseme(phone: str) -> str:
    """The viseme class of a phone (the phone itself, or the edge, when it has none)."""
    return VISEME_OF.get(phone, phone)


def context_cost(want: str, have: np.ndarray, w: Weights) -> np.ndarray:
    same = have == want
    cls = viseme(want)
    alike = np.array([viseme(h) == cls for h in have]) if len(have) else np.zeros(0, bool)
    return np.where(same, 0.0, np.where(alike, w.same_class, w.other))


@dataclass
class UnitIndex:
    """Per-unit values the selection needs, computed once per inventory.

    Units are concatenated as offsets from their own clip's mean c (its level), so
    that what differs between recordings and not with speech (lighting, the head's
    placement) does not jump at every join. A sentence's level is its mean face;
    where only its resting face is known (the face before it speaks: ``say``'s
    background, a held-out clip's leading silence), ``base_for`` adds the mean step
    from rest to level over the inventory. Against offsets from the resting face itself
    (five folds over the inventory's clips, mouth model; a development script, not kept,
    since the old offsets are gone): corr +0.011 and DTW 143.0 -> 133.5, because a
    silence of half a second is a noisier anchor than a whole sentence.
    """

    inv: Inventory
    by_phone: dict
    rest: np.ndarray            # (C, t) each clip's resting face (inventory.clip_rest)
    level: np.ndarray           # (C, t) each clip's mean c
    rest_to_level: np.ndarray   # (t,) mean of level - rest over the clips
    offsets: np.ndarray         # (F, t) every frame's c less its clip's level
    c_start: np.ndarray         # offsets at each unit's start time
    c_end: np.ndarray
    c_mid: np.ndarray
    scale: float                # sqrt of the total variance of the offsets
    context_mean: dict          # (phone, viseme class left, right) -> mean c_mid of its units
    phone_mean: dict            # phone -> mean c_mid of its units

    @classmethod
    def of(cls, inv: Inventory) -> "UnitIndex":
        by_phone: dict[str, np.ndarray] = {}
        for p in np.unique(inv.phone):
            by_phone[str(p)] = np.nonzero(inv.phone == p)[0]
        rest = clip_rest(inv)
        level = np.stack([inv.clip_frames(j)[0].mean(axis=0) for j in range(len(inv.clips))])
        offsets = inv.c - np.repeat(level, np.diff(inv.clip_start), axis=0)
        rows = inv.clip_start[inv.clip]
        n = inv.clip_start[inv.clip + 1] - rows

        def at(t):
            x = np.clip(t * inv.fps, 0, n - 1)
            k = np.minimum(np.floor(x).astype(int), n - 1)
            k1 = np.minimum(k + 1, n - 1)
            f = (x - k)[:, None]
            return (1 - f) * offsets[rows + k] + f * offsets[rows + k1]

        scale = float(np.sqrt(offsets.var(axis=0).sum()))
        c_mid = at(0.5 * (inv.start + inv.end))
        groups: dict = {}
        for u in range(inv.n_units):
            key = (str(inv.phone[u]), viseme(str(inv.left[u])), viseme(str(inv.right[u])))
            groups.setdefault(key, []).append(u)
        context_mean = {k: c_mid[v].mean(axis=0) for k, v in groups.items()}
        phone_mean = {p: c_mid[u].mean(axis=0) for p, u in by_phone.items()}
        return cls(inv, by_phone, rest, level, (level - rest).mean(axis=0), offsets,
                   at(inv.start), at(inv.end), c_mid, scale, context_mean, phone_mean)

    def expected_mid(self, phone: str, left: str, right: str) -> np.ndarray | None:
        """The face expected at the middle of ``phone`` between ``left`` and ``right``: the
        mean over the inventory's units of that phone whose neighbours are in the same
        viseme classes (else over all its units; None for a phone it lacks).

        A target for choosing among units whose own contexts differ from the wanted
        one, which is most of them where a triphone is missing: the unit that looks as
        the phone looks in such contexts, rather than whichever the join cost prefers
        (the idea of Arslan and Talkin's visual similarity of contexts, cited by the
        design paper for its missing triphones)."""
        mean = self.context_mean.get((phone, viseme(left), viseme(right)))
        return self.phone_mean.get(phone) if mean is None else mean

    def base_for(self, rest: np.ndarray) -> np.ndarray:
        """A sentence's expected level (mean c) from its resting face."""
        return np.asarray(rest, dtype=np.float64) + self.rest_to_level

    def background_level(self) -> np.ndarray:
        """The level to synthesise at in the inventory's background frame (of its first clip)."""
        return self.base_for(self.rest[0])

    def units_of(self, phone: str) -> tuple[np.ndarray, bool]:
        """The units of ``phone``, or (substituted = True) of the phones of its viseme class
        when the inventory has none; SynthesisError when it has neither."""
        units = self.by_phone.get(phone)
        if units is not None:
            return units, False
        cls = VISEME_OF.get(phone)
        alike = [p for p in VISEMES.get(cls, ()) if p in self.by_phone] if cls else []
        if not alike:
            raise SynthesisError(f"phone {phone!r}: the inventory has no unit of it "
                                 f"or of its viseme class ({cls or 'unknown phone'})")
        return np.concatenate([self.by_phone[p] for p in alike]), True

    def clip_offsets(self, j: int) -> np.ndarray:
        return self.offsets[self.inv.clip_start[j]:self.inv.clip_start[j + 1]]


@dataclass(frozen=True)
class Choice:
    units: list[int]
    levels: list[str]          # "triphone", "one side", "viseme context", "substitute"


def _level(inv: Inventory, u: int, phone: str, left: str, right: str) -> str:
    if inv.phone[u] != phone:
        return "substitute"
    l, r = inv.left[u] == left, inv.right[u] == right
    if l and r:
        return "triphone"
    if l or r:
        return "one side"
    return "viseme context"


def select_units(index: UnitIndex, targets: list[Interval], w: Weights = Weights(),
                 use_context: bool = True, use_join: bool = True) -> Choice:
    """The units minimising target plus join cost over the whole sentence (Viterbi DP)."""
    inv = index.inv
    labels = [t.label for t in targets]
    cands, tcosts = [], []
    for i, t in enumerate(targets):
        left = labels[i - 1] if i else EDGE
        right = labels[i + 1] if i + 1 < len(labels) else EDGE
        units, substituted = index.units_of(t.label)
        extra = w.substitute if substituted else 0.0
        dur = max(t.end - t.start, 1e-3)
        cost = extra + w.duration * np.abs(np.log(inv.duration[units] / dur))
        if use_context:
            cost = cost + context_cost(left, inv.left[units], w) + context_cost(right, inv.right[units], w)
            expected = index.expected_mid(t.label, left, right)
            if expected is None:               # a substituted phone: the mean of its stand-ins
                expected = index.c_mid[units].mean(axis=0)
            cost = cost + w.expected * np.linalg.norm(index.c_mid[units] - expected, axis=1) / index.scale
        keep = np.argsort(cost, kind="stable")[:w.candidates]
        cands.append(units[keep])
        tcosts.append(cost[keep])
    # Viterbi over candidates.
    total = tcosts[0].copy()
    back = []
    for i in range(1, len(targets)):
        a, b = cands[i - 1], cands[i]
        if use_join:
            jump = np.linalg.norm(index.c_end[a][:, None, :] - index.c_start[b][None, :, :], axis=2)
            join = w.join * jump / index.scale
            join[inv.is_successor(a[:, None], b[None, :])] = 0.0
        else:
            join = np.zeros((len(a), len(b)))
        scores = total[:, None] + join
        back.append(np.argmin(scores, axis=0))
        total = scores[back[-1], np.arange(len(b))] + tcosts[i]
    path = [int(np.argmin(total))]
    for bp in reversed(back):
        path.append(int(bp[path[-1]]))
    path.reverse()
    units = [int(cands[i][k]) for i, k in enumerate(path)]
    levels = []
    for i, u in enumerate(units):
        left = labels[i - 1] if i else EDGE
        right = labels[i + 1] if i + 1 < len(labels) else EDGE
        levels.append(_level(inv, u, labels[i], left, right))
    return Choice(units, levels)


# --------------------------------------------------------------------------- concatenation


def unit_trajectory(index: UnitIndex, u: int, targets: list[Interval], i: int,
                    times: np.ndarray) -> np.ndarray:
    """Unit u's c (as an offset from its clip's level) resampled onto target i's triphone."""
    inv = index.inv
    same_prev = u > 0 and inv.clip[u - 1] == inv.clip[u]
    same_next = u + 1 < inv.n_units and inv.clip[u + 1] == inv.clip[u]
    src = [inv.start[u - 1] if same_prev else inv.start[u], inv.start[u], inv.end[u],
           inv.end[u + 1] if same_next else inv.end[u]]
    t = targets[i]
    tgt = [targets[i - 1].start if i else t.start, t.start, t.end,
           targets[i + 1].end if i + 1 < len(targets) else t.end]
    source_times = piecewise_warp(tgt, src, times)
    c = index.clip_offsets(int(inv.clip[u]))
    frames = np.arange(len(c))
    lo = max(int(np.floor(source_times.min() * inv.fps)) - 2, 0)
    hi = min(int(np.ceil(source_times.max() * inv.fps)) + 3, len(c))
    if hi - lo < 1:
        lo, hi = max(min(lo, len(c) - 1), 0), max(min(lo, len(c) - 1), 0) + 1
    return bspline_resample(frames[lo:hi] / inv.fps, c[lo:hi], source_times)


def concatenate(index: UnitIndex, units: list[int], targets: list[Interval], n_frames: int,
                overlap: float = 1.0, base: np.ndarray | None = None) -> np.ndarray:
    """(n_frames, t) c at frame times k / fps: windowed units, overlapped and added.

    The result is an offset from the sentence's level; ``base`` (that level, a c
    vector: ``UnitIndex.base_for`` of a resting face) is added when given.
    """
    inv = index.inv
    times = np.arange(n_frames) / inv.fps
    starts = np.array([t.start for t in targets])
    ends = np.array([t.end for t in targets])
    win = phone_windows(starts, ends, times, overlap)
    out = np.zeros((n_frames, inv.c.shape[1]))
    for i, u in enumerate(units):
        active = win[i] > 0
        if np.any(active):
            out[active] += win[i][active, None] * unit_trajectory(index, u, targets, i, times[active])
    return out if base is None else out + np.asarray(base, dtype=np.float64)[None, :]


def phone_mean_trajectory(index: UnitIndex, targets: list[Interval], n_frames: int,
                          base: np.ndarray | None = None) -> np.ndarray:
    """Baseline: each phone's mean c at its centre, at the target phone centres, joined by a
    shape-preserving cubic spline (PCHIP; held at the end values outside the centres).

    Not the interpolating cubic of ``bspline_resample``: through knots a whole silence
    apart it overshot by up to three times the range of c (GRID, mouth model), which
    made the baseline a strawman (interleaved held-out corr 0.311, DTW 294.8; with PCHIP
    0.619 and 161.4)."""
    inv = index.inv
    knots_t, knots_c = [], []
    for t in targets:
        units, _substituted = index.units_of(t.label)
        knots_t.append(0.5 * (t.start + t.end))
        knots_c.append(index.c_mid[units].mean(axis=0))
    times = np.arange(n_frames) / inv.fps
    knots_t, knots_c = np.array(knots_t), np.array(knots_c)
    keep = np.concatenate([[True], np.diff(knots_t) > 0])   # zero-length phones share a centre
    knots_t, knots_c = knots_t[keep], knots_c[keep]
    if len(knots_t) == 1:
        out = np.repeat(knots_c, n_frames, axis=0)
    else:
        out = PchipInterpolator(knots_t, knots_c, axis=0)(np.clip(times, knots_t[0], knots_t[-1]))
    return out if base is None else out + np.asarray(base, dtype=np.float64)[None, :]


def synthesise(index: UnitIndex, targets: list[Interval], n_frames: int | None = None,
               overlap: float = 1.0, weights: Weights = Weights(), use_context: bool = True,
               base: np.ndarray | None = None):
    """(c (n_frames, t), Choice) for the timed phones ``targets``, offsets from ``base``."""
    if not targets:
        raise SynthesisError("no phones to synthesise")
    if n_frames is None:
        n_frames = int(np.ceil(targets[-1].end * index.inv.fps))
    choice = select_units(index, targets, weights, use_context=use_context)
    return concatenate(index, choice.units, targets, n_frames, overlap, base), choice
