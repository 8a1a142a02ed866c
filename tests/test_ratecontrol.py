"""Rate control: water-filling known answers, plans on target, no sliding second over budget."""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from facecast.codec.encoder import EncoderSettings, encode_all, stream_file_bytes
from facecast.model.combined import project
from facecast.model.modelio import load_model, save_model
from facecast.codec.quantise import STEP_TABLE
from facecast.codec.ratecontrol import (RATE_MARGIN, allocate, distortion_weights, fit_windows, measure_sample, plan_stream, plan_two_pass, quantised_gaussian_bits, rd_bound, refine_windows, segment_distortion_weights, sensitivities, water_level, window_bytes)
from facecast.params import Sequence
from facecast.corpus.reader import iter_labelled_frames


@pytest.fixture(scope="module")
def model(build, tmp_path_factory):
    """The default synthetic model, saved and loaded: a stream names its model by the id."""
    path = tmp_path_factory.mktemp("ratecontrol") / "model.fcm"
    save_model(build(0.95), path)
    return load_model(path)


@pytest.fixture(scope="module")
def sequences(model, synthetic_corpus):
    """The synthetic talker's clips as parameters (4 clips of 30 frames)."""
    out = {}
    for clip, _i, image, lm in iter_labelled_frames(synthetic_corpus, progress=False):
        pose, c = project(model, image, lm)
        out.setdefault(clip, []).append((pose, c))
    return [Sequence(np.array([p for p, _ in v]), np.array([c for _, c in v])) for v in out.values()]


def test_reverse_water_filling_known_answers():
    # Variances 4 and 1 at D = 2: theta = 1, so 0.5 log2(4 / 1) = 1 bit and nothing for the other.
    assert water_level(np.array([4.0, 1.0]), 2.0) == pytest.approx(1.0)
    assert rd_bound(np.array([4.0, 1.0]), 2.0) == pytest.approx(1.0)
    # D = 0.5: theta = 0.25 each, 0.5 log2(16) + 0.5 log2(4) = 3 bits.
    assert rd_bound(np.array([4.0, 1.0]), 0.5) == pytest.approx(3.0)
    assert rd_bound(np.array([4.0, 1.0]), 5.0) == 0.0


def test_allocation_keeps_what_is_above_the_water_and_shares_one_c_step():
    weights = np.array([1.0, 1.0, 20.0, 40.0, 1e-4, 1e-4, 1e-4])
    variances = np.array([40.0, 30.0, 30.0, 30.0, 1e5, 1e4, 1e3])
    a = allocate(weights, variances, theta=0.5)
    assert a.n_c == 2                      # 1e-4 * 1e3 = 0.1 is below the water
    step = STEP_TABLE[a.c_step_code]
    assert step == pytest.approx(math.sqrt(12 * 0.5 / 1e-4), rel=0.05)
    assert [STEP_TABLE[q] for q in a.pose_step_codes] == pytest.approx(
        [math.sqrt(12 * 0.5 / w) for w in weights[:4]], rel=0.05)
    assert a.distortion == pytest.approx(0.5 * 4 + 0.5 * 2 + 0.1)


def test_sensitivities_are_measured_and_positive(model):
    s = sensitivities(model)
    assert s.shape == (5,) and np.all(s > 0)
    w = distortion_weights(model)
    assert w.shape == (4 + model.t_combined,) and np.all(w[4:] == s[4])


def test_gaussian_entropy_tends_to_the_high_rate_formula():
    spread = 40.0
    assert quantised_gaussian_bits(spread, 0.5, 0.0) == pytest.approx(
        math.log2(spread * math.sqrt(2 * math.pi * math.e)), abs=0.02)
    assert quantised_gaussian_bits(0.05, 0.35, 0.0) < 0.01


def test_plans_land_on_target_and_more_rate_buys_less_distortion(model, sequences):
    weights = distortion_weights(model)
    previous = None
    for kbps in (1.0, 2.0, 4.0):
        s = plan_stream(model, kbps, 25, sample=sequences[:2])
        achieved, distortion = measure_sample(s, sequences[:2], weights)
        assert achieved <= kbps
        if previous is not None:
            assert distortion <= previous
        previous = distortion
    blind = plan_stream(model, 2.0, 25)              # no sample: the Gaussian rate model
    assert blind.header.model_id == model.model_id and blind.budget_bytes == 250


def seconds_over_budget(header_bytes, packets, fps, budget, header_time=None):
    """The fullest sliding second, packets in whole frame periods, the header at its time."""
    sizes = [stream_file_bytes(len(p.data)) for p in packets]
    worst = 0
    for p in packets:
        end = p.send_time
        inside = sum(b for q, b in zip(packets, sizes) if end - fps < q.send_time <= end)
        sent = packets[0].pts / fps if header_time is None else header_time
        if end / fps - 1 < sent <= end / fps:
            inside += header_bytes
        worst = max(worst, inside)
    return worst


@given(st.floats(0.6, 6.0), st.integers(0, 3), st.integers(1, 16))
@settings(max_examples=25, deadline=None)
def test_the_live_limiter_never_lets_a_second_exceed_the_target(model, sequences, kbps, which, per_packet):
    plan = plan_stream(model, 4.0, 25, sample=[sequences[which]], frames_per_packet=per_packet)
    budget = int(kbps * 1000 / 8)
    s = EncoderSettings(**{**plan.__dict__, "budget_bytes": budget})   # a target the plan did not expect
    frames = Sequence(np.concatenate([sequences[which].pose] * 3),
                      np.concatenate([sequences[which].c] * 3)).frames()
    encoder, packets = encode_all(s, frames)
    assert seconds_over_budget(encoder.header_bytes, packets, 25, budget, encoder.header_time) <= budget
    assert max(window_bytes(encoder.header_bytes, packets, 25, encoder.header_time), default=0) <= budget


def test_two_pass_fits_every_second_and_the_average(model, sequences):
    seq = Sequence(np.concatenate([s.pose for s in sequences]), np.concatenate([s.c for s in sequences]))
    for kbps in (0.8, 2.0):
        s, schedule = plan_two_pass(model, kbps, seq)
        encoder, packets = encode_all(s, seq.frames(), schedule)
        assert encoder.stats["dropped_frames"] == 0
        total = encoder.header_bytes + sum(stream_file_bytes(len(p.data)) for p in packets)
        assert 8 * total * 25 / len(seq.pose) / 1000 <= kbps
        assert seconds_over_budget(encoder.header_bytes, packets, 25, s.budget_bytes,
                                   encoder.header_time) <= s.budget_bytes


def test_rate_of_a_fractional_frame_rate(model, sequences):
    s = plan_stream(model, 2.0, Fraction(30000, 1001), sample=sequences[:1])
    assert s.header.rate == Fraction(30000, 1001) and s.intra_interval == 15


def test_long_term_streams_meet_the_rate_and_every_second_fits(model, sequences):
    """Version 2 (packets of one frame predict from the last intra packet), with and without
    repeated intra packets: two-pass lands on target and no sliding second is over budget."""
    # Two of the clips (60 frames): the two-pass fit encodes the sequence once a round.
    seq = Sequence(np.concatenate([s.pose for s in sequences[:2]]),
                   np.concatenate([s.c for s in sequences[:2]]))
    for kbps, repeat in ((0.8, 0), (2.0, 0), (2.0, 3)):
        s, schedule = plan_two_pass(model, kbps, seq, frames_per_packet=1, repeat_intra=repeat)
        lt = s.header.long_term
        assert s.header.version == 2 and lt.ref_spacing == s.intra_interval == 13
        assert len(lt.rho_codes) == s.header.n_c and len(lt.pose_classes) == 4
        encoder, packets = encode_all(s, seq.frames(), schedule)
        assert encoder.stats["dropped_frames"] == 0 and encoder.stats["long_term"] > 0
        assert sum(p.repeat for p in packets) == encoder.stats.get("repeats", 0)
        assert (encoder.stats.get("repeats", 0) > 0) == (repeat > 0)
        total = encoder.header_bytes + sum(stream_file_bytes(len(p.data)) for p in packets)
        assert 8 * total * 25 / len(seq.pose) / 1000 <= kbps
        assert seconds_over_budget(encoder.header_bytes, packets, 25, s.budget_bytes,
                                   encoder.header_time) <= s.budget_bytes


def test_a_plan_writes_version_1_unless_long_term_prediction_has_packets_to_predict(model, sequences):
    files = plan_stream(model, 2.0, 25, sample=sequences[:1])          # one packet an intra period
    assert files.header.version == 1 and files.frames_per_packet == files.intra_interval
    assert plan_stream(model, 2.0, 25, sample=sequences[:1], frames_per_packet=1,
                       long_term=False).header.version == 1
    live = plan_stream(model, 2.0, 25, sample=sequences[:1], frames_per_packet=1)
    assert live.header.version == 2 and live.header.long_term.ref_spacing == 13
    blind = plan_stream(model, 2.0, 25, frames_per_packet=4)            # no sample: the defaults
    assert blind.header.long_term.ref_spacing == 4 and blind.budget_bytes == 250


def test_refining_a_fitted_schedule_spends_the_rate_left_and_lowers_the_distortion(model, sequences):
    """Fitting every second leaves the average below target; refine_windows makes packets
    (in a long-term stream, intra packets and so their intervals) finer while every second
    still fits: the rate rises, stays on target, and the distortion falls."""
    seq = Sequence(np.concatenate([s.pose for s in sequences[:2]]),
                   np.concatenate([s.c for s in sequences[:2]]))
    weights, seg_weights = distortion_weights(model), segment_distortion_weights(model)
    gains = []
    for long_term in (False, True):
        s = plan_stream(model, 2.0, 25, sample=[seq], frames_per_packet=1, long_term=long_term)
        fitted = fit_windows(s, seq)
        refined = refine_windows(s, seq, fitted, 2.0 * RATE_MARGIN)
        free = EncoderSettings(**{**s.__dict__, "budget_bytes": None})
        k0, d0 = measure_sample(free, [seq], weights, seg_weights, fitted)
        k1, d1 = measure_sample(free, [seq], weights, seg_weights, refined)
        assert k0 <= k1 <= 2.0 and d1 <= d0
        encoder, packets = encode_all(free, seq.frames(), refined)
        assert seconds_over_budget(encoder.header_bytes, packets, 25, s.budget_bytes,
                                   encoder.header_time) <= s.budget_bytes
        gains.append(d0 - d1)
    assert max(gains) > 0, gains
