"""Rate control: a target in kbit/s becomes the kept components and the step sizes.

The allocation is reverse water-filling (Cover and Thomas, section 10.3.3): with
component j costing ``w_j`` units of face-region pixel MSE per unit of squared
error, and variance ``s_j``, the distortion that minimises the rate is
``D_j = min(theta, w_j s_j) / w_j``. So a component is kept only if
``w_j s_j > theta``, and every kept one gets the step of a uniform quantiser
with that distortion, ``step_j = sqrt(12 theta / w_j)``. In c, Cootes' shape
weight makes the space nearly isotropic (one unit of any weight costs about the
same pixel error), so all c components share one step and the kept ones are a
prefix of c; the four pose components get steps of their own.

The water level ``theta`` is then found by bisection: with a sample of the
parameters to be sent (a clip, or training clips), by encoding the sample and
counting the stream-file bytes it takes, header included; without one, from the
entropy of uniformly quantised Gaussians. ``rd_bound`` gives the Gaussian
rate-distortion bound the result is compared against.

References
----------
T. M. Cover and J. A. Thomas, "Elements of Information Theory", 2nd ed., Wiley
2006, section 10.3.3 (parallel Gaussian sources, reverse water-filling).
H. Gish and J. N. Pierce, "Asymptotically efficient quantizing", IEEE Trans.
Inf. Theory 14(5), 1968 (uniform quantiser plus entropy coding: 1.53 dB, 0.254
bit a component above R(D) at high rate).
T. F. Cootes, G. J. Edwards and C. J. Taylor, "Active appearance models", IEEE
PAMI 23(6), 2001 (the shape weight W_s).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from fractions import Fraction

import numpy as np

from facecast.codec.bitstream import (MAX_REF_SPACING, MIN_REF_SPACING, N_POSE, LongTermCoding,
                                      SegmentCoding, StreamHeader, segment_variances_of)
from facecast.codec.encoder import EncoderSettings, encode_all, stream_file_bytes
from facecast.codec.quantise import (N_CLASSES, OFFSET_UNIT, RHO, STEP_TABLE, class_of_spread,
                                     nearest_step_code)
from facecast.errors import BitstreamError
from facecast.params import Sequence

# Without a sample, c predictors default to GRID's measured profile: the first few
# components (slow head and jaw motion) drift, the rest are nearly white at 25 fps.
DEFAULT_RHO_CODES = (3, 3, 3, 2, 2, 2, 2, 2, 1, 1)
DEFAULT_RHO_CODE = 1
# The same for long-term prediction (from a frame 1 to 12 frames back), measured on
# GRID s1 (benchmarks/loss_notes.md): only the slowest components gain from it.
DEFAULT_LTR_RHO_CODES = (3, 3, 2, 2, 1, 1)
DEFAULT_LTR_RHO_CODE = 0
DEFAULT_OFFSET_CODE = 4            # reconstruct nonzero indices 1/16 step nearer zero
DEFAULT_RDO = 1.5                  # the encoder's RD multiplier (about 2 ln 2 in theory, tuned)
RATE_MARGIN = 0.995                # aim this far below the target: a two-pass plan measures its rate exactly
# The real codec (codec/encoder.py: dead-zone rounding, RDO, intra at each opening)
# keeps less of a segment residual than water-filling predicts; on validation clips
# (a 20-clip model, clips 21-24, 2 kbit/s) doubling the segment weights' distortion
# weight gave the best face PSNR (+0.10 dB against +0.08 at 1x and +0.04 at 4x;
# benchmarks/segments_notes.md). Used only by segment_distortion_weights.
CODEC_WEIGHT_FACTOR = 2.0


# ---------------------------------------------------------------- what an error costs


_SENSITIVITY_CACHE: dict[str, np.ndarray] = {}


def sensitivities(model, n_faces: int = 2, seed: int = 0) -> np.ndarray:
    """Face-region pixel MSE per unit squared error: (pose a, b, tx, ty, shared c weight).

    Measured on the model alone: faces drawn from the model (its mean, then
    random c at 0.7 of its standard deviations) rendered onto grey at the pose
    that places the reference shape at its own scale; each parameter moved by
    +-epsilon; the mean squared change over the face region (the landmarks' hull
    shrunk by 3 px, as facecast.model.regions defines it) over epsilon**2.

    Pose moves are small (half a pixel for tx, ty; 1 % of the scale for a, b):
    on GRID this gives tx 27 and ty 46 per pixel**2, within 10 % of the same
    measure on real frames. c moves are two standard deviations of every third
    component, averaged into one weight: smaller moves drown in the texture's
    8-bit rounding. It comes out near 0.65 / (3 N) rather than the 1 / (3 N) an
    orthonormal basis over 3N values suggests, because warping the texture into
    the image smooths it; 0.6 / (3 N) is also what a search for the best PSNR at
    1 and 2 kbit/s on GRID found.
    """
    key = f"{model.model_id}:{n_faces}:{seed}"
    if key in _SENSITIVITY_CACHE:
        return _SENSITIVITY_CACHE[key].copy()
    from facecast.model.combined import render
    from facecast.model.procrustes import align_similarity
    from facecast.model.regions import hull_mask

    pad = 8
    h, w = model.reference.size
    canvas = np.full((h + 2 * pad, w + 2 * pad, 3), 128, dtype=np.uint8)
    pose = align_similarity(model.mean_shape, model.reference.points + pad)
    sd = np.sqrt(model.combined_variances)
    rng = np.random.default_rng(seed)
    faces = [np.zeros_like(sd)] + [rng.standard_normal(len(sd)) * sd * 0.7 for _ in range(n_faces - 1)]
    scale = float(np.hypot(pose[0], pose[1]))
    moves = [(j, 0.01 * scale if j < 2 else 0.5) for j in range(N_POSE)]
    moves += [(N_POSE + i, 2.0 * sd[i]) for i in range(0, len(sd), 3)]
    measured = {j: 0.0 for j, _ in moves}
    for c in faces:
        base = render(model, pose, c, canvas).astype(np.float64)
        mask = hull_mask(model.renderer.landmarks(pose, c), canvas.shape[:2], -3)
        for j, eps in moves:
            for sign in (1.0, -1.0):
                p, cc = pose.copy(), c.copy()
                if j < N_POSE:
                    p[j] += sign * eps
                else:
                    cc[j - N_POSE] += sign * eps
                moved = render(model, p, cc, canvas).astype(np.float64)
                measured[j] += ((moved - base) ** 2)[mask].mean() / eps ** 2 / (2 * len(faces))
    out = np.array([measured[j] for j in range(N_POSE)]
                   + [np.mean([measured[j] for j, _ in moves[N_POSE:]])])
    _SENSITIVITY_CACHE[key] = out
    return out.copy()


def distortion_weights(model) -> np.ndarray:
    """The weights water-filling uses, (4 + t,): pose's own and one shared by all of c.

    One weight for c because Cootes' shape weight makes c space nearly isotropic
    (a unit of any weight costs about the same pixel error); so every kept c
    component gets the same step and the kept ones are a prefix of c.
    """
    s = sensitivities(model)
    return np.concatenate([s[:N_POSE], np.full(model.t_combined, s[N_POSE])])


def segment_distortion_weights(model) -> tuple[float, ...]:
    """Face-region pixel MSE per unit squared error of each segment's weights.

    For a model with segment sub-models (a MAM): c's measured weight
    (:func:`sensitivities`) times the segment's mean relative sensitivity
    (``segments.relative_sensitivities``), times ``CODEC_WEIGHT_FACTOR``, times the
    segment's importance (its plugin's choice: how much viewers look at it).
    Otherwise (a codec model, which keeps no sub-models) c's weight stands in: a
    segment's appearance basis is orthonormal over its own reference pixels, sampled
    at the face reference's density, so a unit of weight moves about as much pixel
    energy as a unit of c.
    """
    n = len(segment_variances_of(model))
    c_weight = float(sensitivities(model)[N_POSE])
    segments = getattr(model, "segments", ())
    if len(segments) == n and all(hasattr(s, "importance") for s in segments):
        from facecast.model.segments import relative_sensitivities

        weight = c_weight * CODEC_WEIGHT_FACTOR
        return tuple(weight * s.importance * float(np.mean(r))
                     for s, r in zip(segments, relative_sensitivities(model)))
    return (c_weight,) * n


# ---------------------------------------------------------------- water-filling and the bound


def water_level(weighted_variances: np.ndarray, distortion: float) -> float:
    """theta with sum_j min(theta, v_j) = distortion (reverse water-filling)."""
    v = np.sort(np.asarray(weighted_variances, dtype=np.float64))
    if distortion >= v.sum():
        return float(v[-1])
    lo, hi = 0.0, float(v[-1])
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if np.minimum(mid, v).sum() > distortion:
            hi = mid
        else:
            lo = mid
    return lo


def rd_bound(weighted_variances: np.ndarray, distortion: float) -> float:
    """R(D) in bits per frame of independent Gaussian components of these variances.

    ``weighted_variances`` and ``distortion`` in the same units (here face-region MSE).
    """
    v = np.asarray(weighted_variances, dtype=np.float64)
    theta = water_level(v, distortion)
    return float(0.5 * np.log2(np.maximum(v / max(theta, 1e-300), 1.0)).sum())


# ---------------------------------------------------------------- statistics of the parameters


def pose_statistics(model) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(mean, standard deviation, frame-to-frame standard deviation) of the training poses."""
    poses = model.training_poses
    if poses is None or len(poses) < 2:
        # A model without them: a still face at the reference placement.
        from facecast.model.procrustes import align_similarity
        pose = align_similarity(model.mean_shape, model.reference.points)
        return pose, np.array([5.0, 5.0, 5.0, 5.0]), np.array([1.0, 1.0, 0.3, 0.3])
    refs = model.training_frames
    follows = (refs[1:, 0] == refs[:-1, 0]) & (refs[1:, 1] == refs[:-1, 1] + 1)
    diffs = np.diff(poses, axis=0)[follows]
    diff_sd = diffs.std(axis=0) if len(diffs) > 1 else poses.std(axis=0)
    return poses.mean(axis=0), poses.std(axis=0), diff_sd


def _lagged_pairs(series: list[np.ndarray], lags) -> tuple[np.ndarray, np.ndarray]:
    """(current, earlier) rows of every sequence in ``series`` at each lag, stacked."""
    cur, prev = [], []
    for x in series:
        for lag in lags:
            if len(x) > lag:
                cur.append(x[lag:])
                prev.append(x[:-lag])
    if not cur:
        return np.zeros((0,) + series[0].shape[1:]), np.zeros((0,) + series[0].shape[1:])
    return np.concatenate(cur), np.concatenate(prev)


def fit_rho_codes(sample: list[Sequence], n_c: int, lags=(1,)) -> tuple[int, ...]:
    """Each c component's predictor: the RHO minimising the sample's prediction error
    from the frame ``lag`` before, over ``lags`` (1: the frame before)."""
    cur, prev = _lagged_pairs([s.c[:, :n_c] for s in sample], lags)
    err = np.array([((cur - r * prev) ** 2).sum(axis=0) for r in RHO])
    return tuple(int(i) for i in err.argmin(axis=0)[:n_c])


def fit_segment_rho_codes(sample: list[Sequence], segment_sizes, lags=(1,),
                          default: int = DEFAULT_RHO_CODE) -> tuple[tuple[int, ...], ...]:
    """Each segment weight's predictor, from pairs of frames ``lag`` apart where the
    segment is open in both."""
    out = []
    for s, size in enumerate(segment_sizes):
        pairs = [(seq.segments[k - lag][s], seq.segments[k][s]) for seq in sample if seq.segments
                 for lag in lags for k in range(lag, len(seq.segments))
                 if seq.segments[k - lag][s] is not None and seq.segments[k][s] is not None]
        if not pairs:
            out.append((default,) * size)
            continue
        prev = np.array([np.asarray(p, np.float64)[:size] for p, _ in pairs])
        cur = np.array([np.asarray(c, np.float64)[:size] for _, c in pairs])
        err = np.array([((cur - r * prev) ** 2).sum(axis=0) for r in RHO])
        out.append(tuple(int(i) for i in err.argmin(axis=0)))
    return tuple(out)


def long_term_lags(ref_spacing: int, frames_per_packet: int) -> list[int]:
    """Frames from the reference (an intra packet's last frame) to the first frame of each
    long-term packet after it, when every packet holds ``frames_per_packet`` frames."""
    return [(d - 1) * frames_per_packet + 1 for d in range(1, ref_spacing)]


@dataclass(frozen=True)
class LongTermPlan:
    """What a plan knows of long-term prediction before it picks the steps."""

    ref_spacing: int
    pose_sd: np.ndarray                 # spread of the pose's change from the reference
    rho_codes: tuple[int, ...]          # one per c component of the model
    segment_rho_codes: tuple[tuple[int, ...], ...] = ()


def plan_long_term(model, sample: list[Sequence] | None, intra_interval: int,
                   frames_per_packet: int) -> LongTermPlan | None:
    """Long-term prediction for packets of ``frames_per_packet`` frames and an intra packet
    every ``intra_interval`` frames; None if every packet is intra anyway."""
    spacing = min(-(-intra_interval // frames_per_packet), MAX_REF_SPACING)
    if spacing < MIN_REF_SPACING:
        return None
    lags = long_term_lags(spacing, frames_per_packet)
    seg_sizes = [min(255, len(v)) for v in segment_variances_of(model)]
    if sample:
        cur, prev = _lagged_pairs([s.pose for s in sample], lags)
        pose_sd = (cur - prev).std(axis=0) + 1e-9 if len(cur) > 1 else pose_statistics(model)[1]
        rho = fit_rho_codes(sample, model.t_combined, lags)
        seg_rho = fit_segment_rho_codes(sample, seg_sizes, lags, DEFAULT_LTR_RHO_CODE)
    else:
        pose_sd = _training_pose_change(model, lags)
        rho = tuple(DEFAULT_LTR_RHO_CODES[i] if i < len(DEFAULT_LTR_RHO_CODES) else DEFAULT_LTR_RHO_CODE
                    for i in range(model.t_combined))
        seg_rho = tuple((DEFAULT_LTR_RHO_CODE,) * n for n in seg_sizes)
    return LongTermPlan(spacing, np.asarray(pose_sd, np.float64), rho, seg_rho)


def _training_pose_change(model, lags) -> np.ndarray:
    """Spread of the training poses' change over ``lags`` frames of the same clip."""
    poses, refs = model.training_poses, model.training_frames
    if poses is None or len(poses) < 2:
        return pose_statistics(model)[2] * np.sqrt(np.mean(lags))
    diffs = []
    for lag in lags:
        same = (refs[lag:, 0] == refs[:-lag, 0]) & (refs[lag:, 1] == refs[:-lag, 1] + lag)
        diffs.append((poses[lag:] - poses[:-lag])[same])
    diffs = np.concatenate(diffs)
    return diffs.std(axis=0) if len(diffs) > 1 else pose_statistics(model)[1]


def _flat_segments(frame_segments, sizes) -> np.ndarray:
    """A frame's segment weights laid out as the stream codes them (zeros where closed)."""
    parts = []
    for s, n in enumerate(sizes):
        w = frame_segments[s] if s < len(frame_segments) else None
        part = np.zeros(n)
        if w is not None:
            w = np.asarray(w, np.float64).ravel()[:n]
            part[:len(w)] = w
        parts.append(part)
    return np.concatenate(parts) if parts else np.zeros(0)


# ---------------------------------------------------------------- the plan


@dataclass(frozen=True)
class Allocation:
    """Water-filling at one level: what is kept and with which steps."""

    theta: float
    n_c: int
    c_step_code: int
    pose_step_codes: tuple[int, int, int, int]
    distortion: float             # predicted face-region MSE added by quantisation
    segment_n: tuple[int, ...] = ()            # weights kept per segment (0: not carried)
    segment_step_codes: tuple[int, ...] = ()


def _kept_prefix(weighted: np.ndarray, theta: float) -> int:
    kept = weighted > theta
    return int(np.argmin(kept)) if not kept.all() else len(kept)


def allocate(weights: np.ndarray, variances: np.ndarray, theta: float,
             segment_weights=(), segment_variances=()) -> Allocation:
    """Reverse water-filling at level ``theta`` (pose always kept).

    A segment's weights enter the same water level: kept where weight times
    variance is above it, each with the step that makes its distortion theta. The
    segments' distortion is counted as if open in every frame (it is per open frame).
    """
    wv = weights * variances
    n_c = _kept_prefix(wv[N_POSE:], theta)
    c_step = math.sqrt(12.0 * theta / weights[N_POSE])
    pose_steps = [math.sqrt(12.0 * theta / w) for w in weights[:N_POSE]]
    distortion = float(np.minimum(theta, wv[:N_POSE]).sum() + theta * n_c + wv[N_POSE + n_c:].sum())
    seg_n, seg_codes = [], []
    for w, var in zip(segment_weights, segment_variances):
        swv = w * np.asarray(var, dtype=np.float64)
        n = min(_kept_prefix(swv, theta), 255)       # 0: the segment is not worth its flag
        seg_n.append(n)
        seg_codes.append(nearest_step_code(math.sqrt(12.0 * theta / w)))
        distortion += float(np.minimum(theta, swv[:n]).sum() + swv[n:].sum())
    return Allocation(theta, n_c, nearest_step_code(c_step),
                      tuple(nearest_step_code(s) for s in pose_steps), distortion,
                      tuple(seg_n), tuple(seg_codes))


def make_settings(model, allocation: Allocation, rate: Fraction, pose_mean, pose_sd, pose_diff_sd,
                  rho_codes, intra_interval: int, frames_per_packet: int, rounding: float,
                  offset_code: int, budget_bytes: int | None, meta: dict,
                  segment_rho_codes=(), long_term: LongTermPlan | None = None,
                  recovery_interval: int = 1, repeat_intra: int = 0) -> EncoderSettings:
    if not model.model_id:
        raise BitstreamError("model_id: the model has none; a stream names its model by the id "
                             "save_model gives it, so save (or load) the model first")
    pose_steps = STEP_TABLE[list(allocation.pose_step_codes)]
    origin = tuple(int(np.clip(np.round(m / s), -32768, 32767)) for m, s in zip(pose_mean, pose_steps))
    header = StreamHeader(
        model_id=model.model_id, rate=rate, c_step_code=allocation.c_step_code,
        pose_step_codes=allocation.pose_step_codes, pose_origin=origin,
        pose_intra_class=tuple(int(np.clip(class_of_spread(float(s) / st), 8, 23))
                               for s, st in zip(pose_sd, pose_steps)),
        pose_pred_class=tuple(min(class_of_spread(float(s) / st), 15)
                              for s, st in zip(pose_diff_sd, pose_steps)),
        offset_code=offset_code, rho_codes=tuple(rho_codes[:allocation.n_c]),
        segments=tuple(SegmentCoding(code, tuple(rho[:n])) for n, code, rho in
                       zip(allocation.segment_n, allocation.segment_step_codes, segment_rho_codes)),
        long_term=None if long_term is None else LongTermCoding(
            ref_spacing=long_term.ref_spacing,
            pose_classes=tuple(min(class_of_spread(float(s) / st), N_CLASSES - 1)
                               for s, st in zip(long_term.pose_sd, pose_steps)),
            rho_codes=tuple(long_term.rho_codes[:allocation.n_c]),
            segment_rho_codes=tuple(tuple(rho[:n]) for n, rho in
                                    zip(allocation.segment_n, long_term.segment_rho_codes))))
    return EncoderSettings(header=header, variances=np.asarray(model.combined_variances),
                           segment_variances=segment_variances_of(model),
                           intra_interval=intra_interval, frames_per_packet=frames_per_packet,
                           rounding=rounding, budget_bytes=budget_bytes, meta=meta,
                           recovery_interval=recovery_interval,
                           repeat_intra=repeat_intra if long_term is not None else 0)


def measure_sample(settings: EncoderSettings, sample: list[Sequence],
                   weights: np.ndarray, segment_weights=(),
                   q_schedule: dict[int, int] | None = None) -> tuple[float, float]:
    """(kbit/s, weighted distortion per frame) of the sample, one stream per sequence.

    The rate counts stream-file bytes, headers and lengths included, over the
    sequences' durations; the distortion is the weighted squared error of the
    encoder's reconstructions (what the decoder will output), in face-region MSE.
    A ``q_schedule`` (two-pass: one sequence) applies to every sequence.
    """
    total_bytes, periods, sse, n = 0, 0, 0.0, 0
    h = settings.header
    sizes = [s.n for s in h.segments]
    seg_w = np.repeat(np.asarray(segment_weights, np.float64), sizes) if sizes else np.zeros(0)
    for seq in sample:
        frames = seq.frames()
        encoder, packets = encode_all(settings, frames, q_schedule)
        total_bytes += encoder.header_bytes + sum(stream_file_bytes(len(p.data)) for p in packets)
        periods += seq.n_periods
        x = np.concatenate([seq.pose, seq.c], axis=1)
        for frame, row in zip(frames, x):
            r = encoder.reconstructions.get(frame.pts)
            if r is not None:
                core = N_POSE + h.n_c
                err = row.copy()
                err[:core] -= r[:core]
                sse += float((weights * err ** 2).sum())
                if sizes:
                    seg_err = _flat_segments(frame.segments, sizes) - r[core:]
                    sse += float((seg_w * seg_err ** 2).sum())
                n += 1
    kbps = 8.0 * total_bytes * float(settings.header.rate) / max(periods, 1) / 1000.0
    return kbps, sse / max(n, 1)


def plan_stream(model, kbps: float, rate: Fraction | float = 25, sample: list[Sequence] | None = None,
                intra_seconds: float = 0.5, frames_per_packet: int | None = None,
                rounding: float = 0.35, offset_code: int = DEFAULT_OFFSET_CODE,
                hold_rate: bool = True, rdo: float = DEFAULT_RDO, long_term: bool = True,
                recovery_interval: int = 1, repeat_intra: int = 0) -> EncoderSettings:
    """Encoder settings for ``kbps`` (stream-file kbit/s, header included).

    Parameters
    ----------
    sample : sequences like those to be sent. With one, predictors and pose
        statistics come from it and the water level is set by encoding it; this
        is a two-pass encoder when the sample is the input itself. Without one,
        the model's training poses and a Gaussian rate model are used.
    intra_seconds : the interval between intra frames (default 0.5 s).
    frames_per_packet : latency against overhead; default ``intra_interval``
        frames up to 16, i.e. one packet per intra period.
    hold_rate : enforce the budget over every sliding second (encoder.Encoder).
    rdo : the encoder's rate-distortion multiplier (0: a plain dead zone of
        ``rounding`` instead). Either is the plan's fine rate control.
    long_term : predict the packets between intra packets from the last intra packet
        (a version-2 stream; a lost packet then costs its own frames only) rather than
        each from the one before (version 1: a loss costs every frame to the next
        intra packet). Moot when every packet is intra.
    recovery_interval : with long_term, only every n-th packet after an intra packet
        predicts from it, the others from the packet before.
    repeat_intra : with long_term, send each intra packet again after the n-th packet
        that follows it (0: never); its bytes count in the rate like any packet's.
    """
    if not kbps > 0:
        raise ValueError(f"kbps: {kbps!r}, must be positive")
    rate = Fraction(rate).limit_denominator(1001)
    fps = float(rate)
    intra_interval = max(1, int(intra_seconds * fps + 0.5))
    if frames_per_packet is None:
        frames_per_packet = min(intra_interval, 16)
    weights = distortion_weights(model)
    seg_var = segment_variances_of(model)
    seg_weights = segment_distortion_weights(model)
    seg_rho = fit_segment_rho_codes(sample or [], [min(255, len(v)) for v in seg_var])
    pose_mean, pose_sd, pose_diff_sd, rho_codes = _pose_and_predictors(model, sample)
    lt_plan = plan_long_term(model, sample, intra_interval, frames_per_packet) if long_term else None
    variances = np.concatenate([pose_sd ** 2, model.combined_variances])
    budget = int(kbps * 1000 / 8) if hold_rate else None
    target = kbps * RATE_MARGIN
    f0 = 0.5 if rdo > 0 else (rounding - 0.1) / 0.4       # where _fine_knobs gives rdo, rounding

    def settings_at(theta: float, f: float, budget_bytes=budget) -> EncoderSettings:
        alloc = allocate(weights, variances, theta, seg_weights, seg_var)
        rnd, mu = _fine_knobs(f, rounding, rdo)
        meta = {"kbps_target": kbps, "theta": theta, "n_c": alloc.n_c, "rounding": rnd, "rdo": mu,
                "predicted_distortion_mse": alloc.distortion}
        s = make_settings(model, alloc, rate, pose_mean, pose_sd, pose_diff_sd, rho_codes,
                          intra_interval, frames_per_packet, rnd, offset_code, budget_bytes, meta,
                          seg_rho, lt_plan, recovery_interval, repeat_intra)
        return EncoderSettings(**{**s.__dict__, "rdo": mu})

    def measure(theta: float, f: float) -> tuple[float, float]:
        """(kbps, weighted distortion) of the plan, without the limiter."""
        s = settings_at(theta, f, None)
        if sample:
            return measure_sample(s, sample, weights, seg_weights)
        return gaussian_kbps(s, weights, variances, pose_diff_sd), s.meta["predicted_distortion_mse"]

    wv = weights * variances
    top = max([wv.max()] + [w * float(np.max(v)) for w, v in zip(seg_weights, seg_var)])
    theta = _bisect_water_level(measure, top, f0, target)
    best_theta, best_f, best_kbps, best_distortion = _best_fine_control(measure, theta, f0, target)
    settings = settings_at(best_theta, best_f)
    settings.meta["kbps_planned"] = round(best_kbps, 4)
    settings.meta["distortion_planned_mse"] = round(best_distortion, 4)
    settings.meta["rd_bound_kbps"] = round(rd_bound(wv, best_distortion) * fps / 1000, 4)
    return settings


# (kbit/s, weighted distortion) of the plan at a water level and a fine setting.
_Measure = Callable[[float, float], tuple[float, float]]


def _pose_and_predictors(model, sample: list[Sequence] | None):
    """(pose mean, pose SD, frame-to-frame pose SD, c predictor codes) for a plan: measured
    on the sample if there is one, else the model's training poses and GRID's profile."""
    t = model.t_combined
    if sample:
        poses = np.concatenate([s.pose for s in sample])
        diffs = np.concatenate([np.diff(s.pose, axis=0) for s in sample if len(s.pose) > 1] or
                               [np.zeros((1, N_POSE))])
        pose_mean, pose_sd = poses.mean(axis=0), poses.std(axis=0) + 1e-9
        pose_diff_sd = diffs.std(axis=0) + 1e-9
        return pose_mean, pose_sd, pose_diff_sd, fit_rho_codes(sample, t)
    pose_mean, pose_sd, pose_diff_sd = pose_statistics(model)
    rho_codes = tuple(DEFAULT_RHO_CODES[i] if i < len(DEFAULT_RHO_CODES) else DEFAULT_RHO_CODE
                      for i in range(t))
    return pose_mean, pose_sd, pose_diff_sd, rho_codes


def _fine_knobs(f: float, rounding: float, rdo: float) -> tuple[float, float]:
    """(rounding, RDO multiplier) at the fine rate control's setting ``f`` in [0, 1].

    More bits as f grows: the RDO multiplier from 4x to 1/4x its default, or (without
    RDO) the dead-zone rounding from 0.1 to 0.5.
    """
    if rdo > 0:
        return rounding, rdo * 4.0 ** (1.0 - 2.0 * f)
    return 0.1 + 0.4 * f, 0.0


def _bisect_water_level(measure: _Measure, top: float, f0: float, target: float) -> float:
    """The finest water level whose rate at fine setting ``f0`` is within ``target``
    (to 20 halvings of log theta), or the coarsest tried, ``4 top``, if none is."""
    # Bisection of log(theta): rate falls as theta rises.
    lo, hi = math.log(top * 1e-7), math.log(top * 4)
    if measure(math.exp(hi), f0)[0] <= target:
        for _ in range(20):
            mid = 0.5 * (lo + hi)
            if measure(math.exp(mid), f0)[0] > target:
                lo = mid
            else:
                hi = mid
    return math.exp(hi)


def _best_fine_control(measure: _Measure, theta: float, f0: float,
                       target: float) -> tuple[float, float, float, float]:
    """(theta, f, kbps, distortion): the least distorting plan near ``theta`` within ``target``."""
    # Steps come in eighth-octaves, so rate moves in jumps of several per cent;
    # the fine control fills the gap. Try this level with more bits from it and the
    # next finer level with fewer, and keep whichever distorts less.
    candidates = [(theta, f0, 1.0), (theta * 2 ** -0.25, 0.0, f0)]
    best = None
    for th, f_lo, f_hi in candidates:
        if measure(th, f_lo)[0] > target:
            continue
        for _ in range(7):
            mid = 0.5 * (f_lo + f_hi)
            if measure(th, mid)[0] > target:
                f_hi = mid
            else:
                f_lo = mid
        k, d = measure(th, f_lo)
        if best is None or d < best[3]:
            best = (th, f_lo, k, d)
    if best is None:
        best = (theta, f0) + measure(theta, f0)
    return best


# ---------------------------------------------------------------- the Gaussian rate model


def quantised_gaussian_bits(spread: float, rounding: float, offset: float) -> float:
    """Entropy (bits) of a Gaussian of standard deviation ``spread`` steps through the encoder's quantiser."""
    if spread <= 0:
        return 0.0
    # ndtr(-x) is exactly what scipy.stats.norm.sf(x) computes, without its per-call
    # overhead (the plan calls this thousands of times: 6.7 s of serve's start) or the
    # import of scipy.stats (3.8 s on a busy machine).
    from scipy.special import ndtr
    n = np.arange(1, int(8 * spread + 10))
    # |index| >= n  <=>  |r| >= n - offset - rounding
    edges = np.maximum(n - offset - rounding, 0.0)
    tail = 2 * ndtr(-(edges / spread))
    p0 = 1 - tail[0]
    pn = (tail - np.append(tail[1:], 0.0)) / 2           # each sign
    p = np.concatenate([[p0], pn, pn])
    p = p[p > 1e-15]
    return float(-(p * np.log2(p)).sum())


def gaussian_kbps(settings: EncoderSettings, weights, variances, pose_diff_sd) -> float:
    """The rate model without a sample: intra and predicted residuals as Gaussians."""
    h = settings.header
    fps = float(h.rate)
    steps = STEP_TABLE[[*h.pose_step_codes] + [h.c_step_code] * h.n_c]
    sd = np.sqrt(variances[:N_POSE + h.n_c])
    rho = np.array([1.0] * N_POSE + [RHO[r] for r in h.rho_codes])
    innovation = sd * np.sqrt(np.maximum(1 - rho ** 2, 0.04))
    innovation[:N_POSE] = pose_diff_sd
    offset = h.offset_code / OFFSET_UNIT
    intra = sum(quantised_gaussian_bits(s / st, settings.rounding, offset) for s, st in zip(sd, steps))
    pred = sum(quantised_gaussian_bits(s / st, settings.rounding, offset) for s, st in zip(innovation, steps))
    # Segments, without a sample to say how often they are open: half the frames,
    # each weight coded like a c component of its variance and predictor.
    for seg, var in zip(h.segments, settings.segment_variances):
        if seg.n == 0:
            continue                                   # not carried: no flag either
        step = STEP_TABLE[seg.step_code]
        for v, r in zip(np.asarray(var, np.float64)[:seg.n], seg.rho_codes):
            s = math.sqrt(v)
            intra += 0.5 * quantised_gaussian_bits(s / step, settings.rounding, offset)
            pred += 0.5 * quantised_gaussian_bits(s * math.sqrt(max(1 - RHO[r] ** 2, 0.04)) / step,
                                                  settings.rounding, offset)
        intra += 0.5                                   # the flag, about a bit a frame at worst
        pred += 0.5
    p = 1.0 / settings.intra_interval
    bits_per_frame = p * intra + (1 - p) * pred
    lt = h.long_term
    if lt is not None:
        # Each long-term packet's first frame predicts from the reference: pose at the
        # spread its class stands for, c by its long-term predictor (segments as predicted).
        ltr_rho = np.array([RHO[r] for r in lt.rho_codes])
        ltr_sd = np.concatenate([[2.0 ** ((z - 8) / 2) * st for z, st in zip(lt.pose_classes, steps)],
                                 sd[N_POSE:] * np.sqrt(np.maximum(1 - ltr_rho ** 2, 0.04))])
        ltr = pred + sum(quantised_gaussian_bits(s / st, settings.rounding, offset)
                         - quantised_gaussian_bits(i / st, settings.rounding, offset)
                         for s, i, st in zip(ltr_sd, innovation, steps))
        fpp = settings.frames_per_packet
        p_intra = 1.0 / (lt.ref_spacing * fpp)
        p_ltr = (1.0 - 1.0 / lt.ref_spacing) / fpp / settings.recovery_interval
        bits_per_frame = p_intra * intra + p_ltr * ltr + (1 - p_intra - p_ltr) * pred
    packets_per_second = fps / settings.frames_per_packet
    return (bits_per_frame * fps + packets_per_second * 8 * 2.5) / 1000.0


# ---------------------------------------------------------------- checking a stream's rate


def window_bytes(header_bytes: int, packets, rate: Fraction | float,
                 header_time: float | None = None) -> list[int]:
    """Stream-file bytes in the second ending at each packet's send time.

    The header counts as sent at ``header_time`` seconds (the encoder's
    ``header_time``; default the first packet's pts).
    """
    fps = float(rate)
    times = [p.send_time / fps for p in packets]
    sizes = [stream_file_bytes(len(p.data)) for p in packets]
    if header_time is None:
        header_time = packets[0].pts / fps if packets else 0.0
    start = header_time
    out = []
    for k, t in enumerate(times):
        used = sum(b for s, b in zip(times[:k + 1], sizes[:k + 1]) if s > t - 1.0 + 1e-9)
        if start > t - 1.0 + 1e-9:
            used += header_bytes
        out.append(used)
    return out



# ---------------------------------------------------------------- two-pass: fitting every second


def fit_windows(settings: EncoderSettings, sequence: Sequence, max_rounds: int = 400) -> dict[int, int]:
    """A q schedule under which no sliding second of ``sequence``'s stream exceeds the budget.

    Two-pass rate control for a sequence known in advance: encode, find the first
    second over budget, coarsen by one eighth-octave of step the packet in it
    whose step is finest so far (the largest, of equals), and repeat. Spreading
    the coarsening keeps quality even within the second, which for a fixed
    number of bits is what minimises the error (the live encoder's limiter sees
    only the packet in hand, and must coarsen, hold or drop that one).
    """
    budget = settings.budget_bytes
    schedule: dict[int, int] = {}
    if budget is None:
        return schedule
    free = EncoderSettings(**{**settings.__dict__, "budget_bytes": None})
    frames = sequence.frames()
    fps = float(settings.header.rate)
    for _ in range(max_rounds):
        encoder, packets = encode_all(free, frames, schedule)
        windows = window_bytes(encoder.header_bytes, packets, settings.header.rate, encoder.header_time)
        over = [k for k, b in enumerate(windows) if b > budget]
        if not over:
            break
        end = packets[over[0]].send_time / fps
        inside = [p for p in packets[:over[0] + 1] if p.send_time / fps > end - 1.0 + 1e-9]
        if settings.header.long_term is not None:
            inside = _references_of(inside, packets) or inside
        pick = min(inside, key=lambda p: (schedule.get(p.pts, 0), -len(p.data)))
        schedule[pick.pts] = schedule.get(pick.pts, 0) + 1
    return schedule


def refine_windows(settings: EncoderSettings, sequence: Sequence, schedule: dict[int, int],
                   target_kbps: float, max_tries: int = 200, finest: int = -4) -> dict[int, int]:
    """``schedule`` made finer where the budget allows: fitting every second leaves the
    average below target (the second over budget decides), so each packet (in a
    long-term stream each intra packet, which its interval follows) is tried one
    eighth-octave finer, coarsest first, and kept so if every second still fits and
    the average stays on target. At most ``max_tries`` encodes; q no finer than
    ``finest``."""
    if settings.budget_bytes is None:
        return schedule
    free = EncoderSettings(**{**settings.__dict__, "budget_bytes": None})
    _, packets = encode_all(free, sequence.frames(), schedule)
    long_term = settings.header.long_term is not None
    pts = [p.pts for p in packets if not long_term or (p.intra and not p.repeat)]
    schedule, tries, improved = dict(schedule), 0, True
    while improved and tries < max_tries:
        improved = False
        for t in sorted(pts, key=lambda t: -schedule.get(t, 0)):
            if tries >= max_tries:
                break
            q = schedule.get(t, 0)
            if q <= finest:
                continue
            trial = {**schedule, t: q - 1}
            tries += 1
            kbps, fits = _fitted_rate(settings, sequence, trial)
            if fits and kbps <= target_kbps:
                schedule, improved = trial, True
    return {t: q for t, q in schedule.items() if q != 0}


def _references_of(inside: list, packets: list) -> list:
    """The intra packets whose intervals the packets ``inside`` lie in. In a long-term
    stream a regular packet keeps its reference's q, so coarsening an intra packet
    coarsens its interval at no cost, while coarsening a long-term packet alone would
    cost it its regular flag (more bits, not fewer)."""
    refs, current = [], None
    wanted = {id(p) for p in inside}
    for p in packets:
        if p.intra and not p.repeat:
            current = p
        if id(p) in wanted and current is not None and all(current is not r for r in refs):
            refs.append(current)
    return refs


def _fitted_rate(settings: EncoderSettings, sequence: Sequence,
                 schedule: dict[int, int]) -> tuple[float, bool]:
    """(kbit/s, every second within budget) of ``sequence`` under a q schedule."""
    free = EncoderSettings(**{**settings.__dict__, "budget_bytes": None})
    encoder, packets = encode_all(free, sequence.frames(), schedule)
    total = encoder.header_bytes + sum(stream_file_bytes(len(p.data)) for p in packets)
    fits = settings.budget_bytes is None or \
        max(window_bytes(encoder.header_bytes, packets, settings.header.rate, encoder.header_time),
            default=0) <= settings.budget_bytes
    return 8.0 * total * float(settings.header.rate) / sequence.n_periods / 1000.0, fits


def plan_two_pass(model, kbps: float, sequence: Sequence, rate: Fraction | float = 25,
                  **plan_options) -> tuple[EncoderSettings, dict[int, int]]:
    """(settings, q schedule) for encoding ``sequence`` itself at ``kbps``.

    The plan is made from the sequence (its average rate on target); the q
    schedule then fits every sliding second into the budget, which leaves the
    average below target; so the steps are made finer an eighth-octave at a time
    (refitting each time) and then the RDO multiplier lowered (keeping the
    schedule) while the stream stays on target and within every second's budget.
    """
    settings = plan_stream(model, kbps, rate, sample=[sequence], **plan_options)
    if settings.budget_bytes is None:
        return settings, {}
    target = kbps * RATE_MARGIN
    weights = distortion_weights(model)
    seg_weights = segment_distortion_weights(model)

    def distortion(candidate: EncoderSettings, schedule: dict[int, int]) -> float:
        free = EncoderSettings(**{**candidate.__dict__, "budget_bytes": None})
        return measure_sample(free, [sequence], weights, seg_weights, schedule)[1]

    # Finer steps spend the average rate that fitting every second left over, but
    # the seconds over budget then pay with coarser q: in a long-term stream a whole
    # interval follows its intra packet's q, so at the start of a 3-s clip (the
    # header in its first second) finer steps bought 10-17 eighth-octaves more on the
    # first two intervals and cost 1 dB. So the candidate kept is the least
    # distorting that fits, not the finest.
    first = fit_windows(settings, sequence)
    best, best_distortion = (settings, first), distortion(settings, first)
    h = settings.header
    for finer in range(1, 4):
        if min(h.c_step_code, *h.pose_step_codes, *(s.step_code for s in h.segments)) - finer < 0:
            break
        header = StreamHeader(**{**h.__dict__, "c_step_code": h.c_step_code - finer,
                                 "pose_step_codes": tuple(q - finer for q in h.pose_step_codes),
                                 "segments": tuple(SegmentCoding(s.step_code - finer, s.rho_codes)
                                                   for s in h.segments)})
        candidate = EncoderSettings(**{**settings.__dict__, "header": header,
                                       "meta": dict(settings.meta)})
        schedule = fit_windows(candidate, sequence)
        if _fitted_rate(candidate, sequence, schedule)[0] > target:
            break
        d = distortion(candidate, schedule)
        if d < best_distortion:
            best, best_distortion = (candidate, schedule), d
    s, schedule = best
    schedule = refine_windows(s, sequence, schedule, target)
    if s.rdo > 0:
        lo, hi = s.rdo / 4, s.rdo            # lower multiplier, more bits
        for _ in range(6):
            mid = (lo * hi) ** 0.5
            k, fits = _fitted_rate(EncoderSettings(**{**s.__dict__, "rdo": mid}), sequence, schedule)
            if k <= target and fits:
                hi = mid
            else:
                lo = mid
        s = EncoderSettings(**{**s.__dict__, "rdo": hi})
        s.meta["rdo"] = hi
    s.meta["kbps_fitted"] = round(_fitted_rate(s, sequence, schedule)[0], 4)
    s.meta["q_schedule_sum"] = int(sum(schedule.values()))
    return s, schedule


__all__ = ["Sequence", "sensitivities", "distortion_weights", "water_level", "rd_bound",
           "pose_statistics", "fit_rho_codes", "fit_segment_rho_codes", "segment_distortion_weights",
           "Allocation", "allocate", "plan_stream",
           "measure_sample", "gaussian_kbps", "quantised_gaussian_bits", "window_bytes",
           "fit_windows", "refine_windows", "plan_two_pass"]
