"""Triphone concatenation (speech/synth.py): resampling, windows, selection, reproduction."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from facecast.speech.inventory import EDGE, Inventory
from facecast.speech.lexicon import SILENCE
from facecast.speech.synth import (SynthesisError, UnitIndex, Weights, bspline_resample, concatenate,
                                   phone_windows, piecewise_warp, select_units, synthesise, viseme)
from facecast.speech.textgrid import Interval

FPS = 25.0


# --------------------------------------------------------------------------- B-splines


@settings(max_examples=60, deadline=None)
@given(coeffs=st.lists(st.floats(-5, 5), min_size=4, max_size=4),
       gaps=st.lists(st.floats(0.02, 0.3), min_size=4, max_size=12),
       where=st.lists(st.floats(0.0, 1.0), min_size=1, max_size=20))
def test_bspline_reproduces_cubics_exactly(coeffs, gaps, where):
    """The not-a-knot cubic interpolant is exact on any cubic, for any (uneven) sampling."""
    times = np.concatenate([[0.0], np.cumsum(gaps)])
    poly = np.polynomial.Polynomial(coeffs)
    new = times[0] + np.array(where) * (times[-1] - times[0])
    got = bspline_resample(times, poly(times), new)
    scale = 1 + np.abs(poly(new)).max()
    assert np.allclose(got, poly(new), atol=1e-8 * scale, rtol=0)


@pytest.mark.parametrize("degree", [0, 1, 2])
def test_bspline_exact_on_lower_degrees_with_few_samples(degree):
    """With only degree + 1 samples the spline drops to that degree and stays exact."""
    times = np.array([0.0, 0.13, 0.31])[:degree + 1]
    poly = np.polynomial.Polynomial(np.arange(1.0, degree + 2))
    new = np.linspace(times[0], times[-1], 7)
    assert np.allclose(bspline_resample(times, poly(times), new), poly(new))


def test_bspline_interpolates_vectors_and_holds_ends():
    rng = np.random.default_rng(1)
    times = np.arange(10) / FPS
    values = rng.standard_normal((10, 5))
    assert np.allclose(bspline_resample(times, values, times), values)
    ends = bspline_resample(times, values, np.array([-1.0, 99.0]))
    assert np.allclose(ends, values[[0, -1]])


def test_warp_maps_knots_and_extrapolates_with_slope_one():
    tgt, src = [0.0, 0.1, 0.3, 0.4], [1.0, 1.05, 1.45, 1.5]
    assert np.allclose(piecewise_warp(tgt, src, np.array(tgt)), src)
    assert np.allclose(piecewise_warp(tgt, src, np.array([-0.1, 0.5])), [0.9, 1.6])
    # a missing neighbour (zero-length knot segment) is dropped, not divided by
    assert np.allclose(piecewise_warp([0.0, 0.0, 0.2, 0.3], [2.0, 2.0, 2.4, 2.5],
                                      np.array([0.1])), [2.2])


# --------------------------------------------------------------------------- windows


@settings(max_examples=80, deadline=None)
@given(durations=st.lists(st.floats(0.01, 0.4), min_size=1, max_size=12),
       overlap=st.floats(0.0, 1.0))
def test_windows_sum_to_one_and_stay_inside_their_triphone(durations, overlap):
    ends = np.cumsum(durations)
    starts = ends - np.array(durations)
    times = np.linspace(0.0, ends[-1], 301)
    w = phone_windows(starts, ends, times, overlap)
    assert w.shape == (len(durations), len(times))
    assert np.all(w >= 0)
    assert np.allclose(w.sum(axis=0), 1.0)             # wherever units overlap, and elsewhere
    for i in range(len(durations)):
        # a unit is never needed beyond its triphone (nor beyond the fraction `overlap`
        # of each neighbour), so the inventory's triphone frames always suffice
        lo = starts[i] - overlap * (ends[i - 1] - starts[i - 1]) if i else -np.inf
        hi = ends[i] + overlap * (ends[i + 1] - starts[i + 1]) if i + 1 < len(durations) else np.inf
        outside = (times < lo - 1e-9) | (times > hi + 1e-9)
        assert np.all(w[i, outside] == 0)
        # inside its own phone the centre unit always weighs most
        own = (times >= starts[i]) & (times < ends[i])
        assert np.all(w[i, own][None, :] >= w[:, own] - 1e-12)


def test_overlap_half_fades_from_centre_to_centre():
    starts, ends = np.array([0.0, 0.2]), np.array([0.2, 0.6])
    times = np.array([0.05, 0.1, 0.2, 0.4, 0.45])
    w = phone_windows(starts, ends, times, 0.5)
    assert np.allclose(w[0], [1, 1, 0.5, 0, 0])


def test_hard_concatenation_switches_at_boundaries():
    starts, ends = np.array([0.0, 0.1]), np.array([0.1, 0.3])
    w = phone_windows(starts, ends, np.array([0.05, 0.099, 0.1, 0.2]), 0.0)
    assert np.array_equal(w, [[1, 1, 0, 0], [0, 0, 1, 1]])


# --------------------------------------------------------------------------- selection


def make_inventory(seed: int = 0, n_clips: int = 3) -> Inventory:
    """A small inventory of smooth random trajectories, phones of random lengths."""
    rng = np.random.default_rng(seed)
    vocab = ["B", "IH", "N", "L", "UW", "AE", "T"]
    clips, starts, cs, poses = [], [0], [], []
    ph, le, ri, cl, st_, en = [], [], [], [], [], []
    for j in range(n_clips):
        labels = [SILENCE] + list(rng.choice(vocab, 8)) + [SILENCE]
        durs = rng.uniform(0.05, 0.2, len(labels))
        edges = np.concatenate([[0.0], np.cumsum(durs)])
        n = int(np.ceil(edges[-1] * FPS)) + 1
        t = np.arange(n) / FPS
        c = np.stack([np.sin(2 * np.pi * f * t + p) * a for f, p, a in
                      rng.uniform([0.5, 0, 50], [4, 6, 500], (6, 3))], axis=1)
        clips.append(f"clip{j}")
        cs.append(c)
        poses.append(np.tile([1.0, 0.0, 100.0, 100.0], (n, 1)))
        starts.append(starts[-1] + n)
        for k, p in enumerate(labels):
            ph.append(p)
            le.append(labels[k - 1] if k else EDGE)
            ri.append(labels[k + 1] if k + 1 < len(labels) else EDGE)
            cl.append(j)
            st_.append(edges[k])
            en.append(edges[k + 1])
    F = starts[-1]
    return Inventory("test", FPS, np.array(clips), np.array(starts), np.concatenate(poses),
                     np.concatenate(cs), np.ones(F, bool), np.zeros((F, 0)), np.array(ph),
                     np.array(le), np.array(ri), np.array(cl), np.array(st_), np.array(en),
                     np.array(["w"] * len(ph)), np.zeros((8, 8, 3), np.uint8),
                     np.array([1.0, 0.0, 0.0, 0.0]))


def own_targets(inv: Inventory, j: int) -> tuple[list[int], list[Interval]]:
    units = np.nonzero(inv.clip == j)[0]
    return list(units), [Interval(inv.start[u], inv.end[u], str(inv.phone[u])) for u in units]


@pytest.mark.parametrize("overlap", [1.0, 0.5, 0.0])
def test_own_units_and_timings_reproduce_the_recording(overlap):
    inv = make_inventory()
    index = UnitIndex.of(inv)
    for j in range(len(inv.clips)):
        units, targets = own_targets(inv, j)
        c, _pose = inv.clip_frames(j)
        out = concatenate(index, units, targets, len(c), overlap, base=index.level[j])
        assert np.allclose(out, c, atol=1e-9 * np.abs(c).max())


def test_selection_finds_the_sentence_own_units_when_all_triphones_exist():
    """Every triphone exists (the sentence is in the inventory): the selection is the
    recording itself, zero target and join cost, and synthesis reproduces it."""
    inv = make_inventory()
    index = UnitIndex.of(inv)
    units, targets = own_targets(inv, 1)
    choice = select_units(index, targets)
    assert choice.units == units
    assert set(choice.levels) == {"triphone"}
    c, _ = inv.clip_frames(1)
    out, _choice = synthesise(index, targets, len(c), base=index.level[1])
    assert np.allclose(out, c, atol=1e-9 * np.abs(c).max())


def test_selection_backs_off_for_missing_contexts_and_phones():
    inv = make_inventory()
    index = UnitIndex.of(inv)
    # "M" is not in the inventory: a bilabial (B) stands in; "ZZ" has no class at all.
    targets = [Interval(0, 0.2, SILENCE), Interval(0.2, 0.3, "M"), Interval(0.3, 0.5, "UW"),
               Interval(0.5, 0.7, SILENCE)]
    choice = select_units(index, targets)
    assert inv.phone[choice.units[1]] == "B" and choice.levels[1] == "substitute"
    with pytest.raises(SynthesisError, match="ZZ"):
        select_units(index, [Interval(0, 0.1, "ZZ")])


def test_expected_face_is_the_mean_over_contexts_of_the_same_viseme_classes():
    inv = make_inventory(seed=4, n_clips=6)
    index = UnitIndex.of(inv)
    u = int(np.nonzero(inv.phone != SILENCE)[0][3])
    phone, left, right = str(inv.phone[u]), str(inv.left[u]), str(inv.right[u])
    same = [k for k in range(inv.n_units) if inv.phone[k] == phone
            and viseme(str(inv.left[k])) == viseme(left) and viseme(str(inv.right[k])) == viseme(right)]
    assert u in same
    assert np.allclose(index.expected_mid(phone, left, right), index.c_mid[same].mean(axis=0))
    # no unit in those contexts: the phone's mean; a phone the inventory lacks: None
    assert np.allclose(index.expected_mid(phone, "ZZ", "ZZ"), index.c_mid[index.by_phone[phone]].mean(axis=0))
    assert index.expected_mid("ZH", left, right) is None


def test_the_expected_face_breaks_a_tie_of_contexts():
    """Two units of a phone, neither in the wanted context: the one nearer the phone's
    expected face is chosen once that cost counts, whichever the rest prefers."""
    inv = make_inventory(seed=5, n_clips=6)
    index = UnitIndex.of(inv)
    phone = "UW"
    targets = [Interval(0.0, 0.1, SILENCE), Interval(0.1, 0.25, phone), Interval(0.25, 0.35, SILENCE)]
    expected = index.expected_mid(phone, SILENCE, SILENCE)
    dist = np.linalg.norm(index.c_mid[index.by_phone[phone]] - expected, axis=1)
    nearest = int(index.by_phone[phone][np.argmin(dist)])
    assert select_units(index, targets, Weights(expected=100.0)).units[1] == nearest
    # context-free selection ignores it (it is context information)
    free = select_units(index, targets, Weights(expected=100.0, duration=100.0), use_context=False,
                        use_join=False).units[1]
    durs = np.abs(np.log(inv.duration[index.by_phone[phone]] / 0.15))
    assert free == int(index.by_phone[phone][np.argmin(durs)])


def test_phone_mean_baseline_meets_its_knots_and_never_overshoots():
    """Each phone's mean at its centre, joined without leaving the range of the knots
    (an interpolating cubic across a long silence overshot by several times that range)."""
    from facecast.speech.synth import phone_mean_trajectory

    inv = make_inventory(seed=2, n_clips=4)
    index = UnitIndex.of(inv)
    targets = [Interval(0.0, 1.2, SILENCE), Interval(1.2, 1.28, "B"), Interval(1.28, 1.36, "UW"),
               Interval(1.36, 1.44, "T"), Interval(1.44, 2.8, SILENCE)]
    n = 70
    out = phone_mean_trajectory(index, targets, n)
    knots = np.array([index.c_mid[index.by_phone[t.label]].mean(axis=0) for t in targets])
    assert (out.min(axis=0) >= knots.min(axis=0) - 1e-9).all()
    assert (out.max(axis=0) <= knots.max(axis=0) + 1e-9).all()
    for t, k in zip(targets, knots):
        frame = 0.5 * (t.start + t.end) * FPS       # every centre here falls on a frame
        assert np.isclose(frame, round(frame)) and np.allclose(out[round(frame)], k)
    base = np.arange(inv.c.shape[1], dtype=float)
    assert np.allclose(phone_mean_trajectory(index, targets, n, base), out + base)
