"""Measuring the codec on a corpus: rate from the bytes written, PSNR of the decoded frames.

For every clip: project each frame with its corpus landmarks (``project``); plan
the stream (two-pass by default: the clip is its own sample, and every sliding
second is fitted into the budget; or one plan from training clips for all, with
the live limiter); encode; write the stream file's bytes; decode those bytes with
the reference decoder; render the decoded and the unquantised parameters; pool
face-region errors against the original frames exactly as ``facecast eval
reconstruct`` does (facecast.model.regions: the frame's own landmarks' hull shrunk by
3 px). The rendered face is composited onto the original frame, as in ``eval
reconstruct``, so both PSNRs measure the face alone and compare with it.

Each clip is one job (``codec_clip``), run here or as a Dask task
(``model.engine.in_order``); the clips' sums, frame by frame where they are floats
summed over frames, are added in clip order, so the figures are the same either way.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from facecast.codec.bitstream import Decoder, split_stream, stream_bytes
from facecast.codec.encoder import encode_all
from facecast.model.combined import Model, render
from facecast.codec.ratecontrol import (distortion_weights, fit_rho_codes, plan_stream, plan_two_pass, rd_bound, window_bytes)
from facecast.params import Sequence
from facecast.codec.quantise import RHO
from facecast.corpus.reader import Clip, Corpus
from facecast.errors import CorpusError
from facecast.evaluation.reconstruct import FrameSharpness
from facecast.model.engine import FrameErrors, in_order
from facecast.model.segments import render_with_segments, sequence_with_segments
from facecast.model.regions import ErrorPool, finite_or_none
from facecast.corpus.reader import held_out_corpus
from facecast.evaluation.sharpness import Sharpness
from facecast.progress import track
from facecast.model.clips import ClipParams, clip_params
from facecast.track.video import tracked_clip_params


def rd_bounds(model: Model, seq: Sequence, distortion: float) -> tuple[float, float]:
    """(memoryless, first-order) Gaussian R(D) in bits per frame of ``seq`` at ``distortion``.

    Memoryless: independent Gaussian components with the clip's variances (the
    bound the issue names). First-order: with each c component's variance
    replaced by that of its innovation under the best RHO predictor and pose by
    its frame-to-frame change, the bound for a coder that predicts from the
    previous frame as this one does (but sends no side information).
    """
    w = distortion_weights(model)
    x = np.concatenate([seq.pose, seq.c], axis=1)
    marginal = np.concatenate([seq.pose.var(axis=0), (seq.c ** 2).mean(axis=0)])
    codes = fit_rho_codes([seq], model.t_combined)
    rho = np.array([1.0] * 4 + [RHO[r] for r in codes])
    innovation = ((x[1:] - rho * x[:-1]) ** 2).mean(axis=0) if len(x) > 1 else marginal
    return rd_bound(w * marginal, distortion), rd_bound(w * innovation, distortion)


@dataclass
class _CodecTally:
    """What ``eval_codec`` sums over the clips."""

    coded: ErrorPool = field(default_factory=ErrorPool)    # the decoded frames' errors
    plain: ErrorPool = field(default_factory=ErrorPool)    # the unquantised parameters' errors
    sharp: Sharpness = field(default_factory=Sharpness)
    total_bytes: int = 0
    header_bytes: int = 0
    periods: int = 0
    frames: int = 0
    n_clips: int = 0
    dropped: int = 0
    worst_second: float = 0.0
    n_c: list[int] = field(default_factory=list)
    enc_seconds: float = 0.0
    dec_seconds: float = 0.0
    sse: float = 0.0
    bound_bits: float = 0.0
    innovation_bits: float = 0.0
    fps: float = 25.0                   # the last clip's frame rate

    def add(self, clip: "ClipCodec") -> None:
        """One clip's figures, added after those of the clips before it."""
        clip.coded.add_to(self.coded)
        clip.plain.add_to(self.plain)
        clip.sharp.add_to(self.sharp)
        self.fps = clip.fps
        self.enc_seconds += clip.enc_seconds
        self.dec_seconds += clip.dec_seconds
        self.worst_second = max(self.worst_second, clip.worst_second)
        self.dropped += clip.dropped
        self.bound_bits += clip.bound_bits
        self.innovation_bits += clip.innovation_bits
        self.sse += clip.sse
        self.total_bytes += clip.bytes
        self.header_bytes += clip.header_bytes
        self.periods += clip.periods
        self.frames += clip.frames
        self.n_clips += 1
        self.n_c.append(clip.n_c)


@dataclass
class ClipCodec:
    """What one clip adds to ``eval codec``'s figures (``_CodecTally.add``)."""

    fps: float                          # the clip's frame rate, as its stream header gives it
    coded: FrameErrors = field(default_factory=FrameErrors)
    plain: FrameErrors = field(default_factory=FrameErrors)
    sharp: FrameSharpness = field(default_factory=FrameSharpness)
    bytes: int = 0
    header_bytes: int = 0
    periods: int = 0
    frames: int = 0
    dropped: int = 0
    worst_second: float = 0.0
    n_c: int = 0
    enc_seconds: float = 0.0
    dec_seconds: float = 0.0
    sse: float = 0.0
    bound_bits: float = 0.0
    innovation_bits: float = 0.0


@dataclass(frozen=True)
class CodecJob:
    """One clip to encode, decode and measure: where it is and how (paths and numbers)."""

    root: Path
    clip: Clip
    kbps: float
    intra_seconds: float
    frames_per_packet: int | None
    render_frames: bool


def eval_codec(model: Model, corpus: Corpus, kbps: float, held_out: bool = True,
               clips: int | None = None, plan: str = "two-pass",
               training_sample: list[Sequence] | None = None, intra_seconds: float = 0.5,
               frames_per_packet: int | None = None, render_frames: bool = True,
               progress: bool = False, fitting=None, client=None) -> dict:
    """Encode every clip at ``kbps``, decode, and measure (the figures of ``facecast eval codec``).

    plan : "two-pass" plans each clip from itself and fits every second into the
        budget; "training" plans once from ``training_sample`` (sequences of
        training clips) for every clip and relies on the live limiter.
    fitting : a tracker's fitting model (facecast.track): the parameters come from
        tracking the video instead of from the corpus landmarks (``--track``).
    client : a ``distributed.Client`` to run the clips on, one task each (default: here).
    """
    corpus = held_out_corpus(model, corpus, clips) if held_out else \
        Corpus(corpus.root, corpus.clips[:clips])
    if plan not in ("two-pass", "training"):
        raise ValueError(f"plan: {plan!r}, expected 'two-pass' or 'training'")
    shared = None
    if plan == "training":
        if not training_sample:
            raise ValueError("plan 'training' needs a training_sample")
        shared = plan_stream(model, kbps, training_sample[0].rate, sample=training_sample, intra_seconds=intra_seconds,
                             frames_per_packet=frames_per_packet)
    tally = _CodecTally()
    if model.segments and not render_frames:
        raise ValueError("a multi-segment model needs the frames (render_frames) for its segment weights")
    jobs = [CodecJob(corpus.root, clip, kbps, intra_seconds, frames_per_packet, render_frames)
            for clip in corpus.clips]
    results = in_order(codec_clip, jobs, (model, distortion_weights(model), shared, fitting),
                       client)
    for clip in track(results, f"codec at {kbps:g} kbit/s", total=len(jobs), enabled=progress):
        if clip is not None:
            tally.add(clip)
    if tally.frames == 0:
        raise CorpusError(f"{corpus.root}: no frame with landmarks to encode")
    return _codec_figures(model, kbps, plan, tally, render_frames, fitting)


def codec_clip(job: CodecJob, model: Model, weights: np.ndarray, shared,
               fitting) -> ClipCodec | None:
    """One clip's figures: its parameters (projected, or tracked with ``fitting``), planned
    (or under the ``shared`` plan), coded, decoded and measured, its parameter errors
    weighted by ``weights``; None if it has no frame with landmarks."""
    one = Corpus(job.root, (job.clip,))
    params = clip_params(model, one, keep_images=job.render_frames) if fitting is None else \
        tracked_clip_params(model, one, fitting, keep_images=job.render_frames)
    item = next(iter(params), None)
    if item is None:
        return None
    seq, plain_segments, settings, schedule = _clip_plan(model, job.kbps, item, shared,
                                                         job.intra_seconds, job.frames_per_packet)
    clip = ClipCodec(fps=float(settings.header.rate))
    _code_and_measure(model, item, seq, plain_segments, settings, schedule, weights,
                      job.render_frames, clip)
    return clip


def _clip_plan(model: Model, kbps: float, item: ClipParams, shared, intra_seconds: float,
               frames_per_packet: int | None):
    """(sequence to code, the unquantised segment weights, settings, q schedule) of one clip."""
    seq = item.sequence
    if model.segments:          # each open segment's weights, against the projected c
        seq = sequence_with_segments(model, seq, item.images, item.landmarks)
    plain_segments = seq.segments
    if shared is None:
        settings, schedule = plan_two_pass(model, kbps, seq, intra_seconds=intra_seconds,
                                           frames_per_packet=frames_per_packet)
    else:
        settings, schedule = shared, {}
    if model.segments:
        # Segment weights are residuals on the render of the c the decoder holds:
        # code once to learn it, then again (same plan) with the weights against
        # it, as `facecast encode` does.
        first = code_and_decode(settings, seq, schedule, model)[1]
        seq = sequence_with_segments(model, seq, item.images, item.landmarks,
                                     {pts: (f.pose, f.c) for pts, f in first.items()})
    return seq, plain_segments, settings, schedule


def _code_and_measure(model: Model, item: ClipParams, seq: Sequence, plain_segments, settings,
                      schedule, weights: np.ndarray, render_frames: bool,
                      clip: ClipCodec) -> None:
    """Encode and decode one clip (timed), and keep its rate and errors in ``clip``."""
    start = time.perf_counter()
    encoder, packets = encode_all(settings, seq.frames(), schedule)
    clip.enc_seconds += time.perf_counter() - start
    data = stream_bytes(settings.header, packets)          # what a stream file holds
    header, packet_bytes = split_stream(data)
    decoder = Decoder(header, model)
    start = time.perf_counter()
    decoded = {f.pts: f for p in packet_bytes for f in decoder.decode(p)}
    clip.dec_seconds += time.perf_counter() - start
    seconds = window_bytes(encoder.header_bytes, packets, clip.fps, encoder.header_time)
    clip.worst_second = max([clip.worst_second] + [8 * b / 1000 for b in seconds])
    n = len(seq.pose)
    clip_sse = _frame_errors(model, item, seq, plain_segments, decoded, weights, render_frames,
                             clip)
    memoryless, first_order = rd_bounds(model, seq, clip_sse / n)
    clip.bound_bits = memoryless * n
    clip.innovation_bits = first_order * n
    clip.sse = clip_sse
    clip.bytes = len(data)
    clip.header_bytes = encoder.header_bytes
    clip.periods = seq.n_periods
    clip.frames = n
    clip.n_c = settings.header.n_c


def _frame_errors(model: Model, item: ClipParams, seq: Sequence, plain_segments, decoded: dict,
                  weights: np.ndarray, render_frames: bool, clip: ClipCodec) -> float:
    """The clip's weighted parameter error (sum over frames); its dropped frames, and with
    ``render_frames`` its pixel errors and sharpness, kept in ``clip``."""
    x = np.concatenate([seq.pose, seq.c], axis=1)
    clip_sse, last = 0.0, None
    for i, frame in enumerate(seq.frames()):
        f = decoded.get(frame.pts, last)          # a dropped frame shows the last one decoded
        clip.dropped += frame.pts not in decoded
        last = f
        if f is not None:
            xq = np.concatenate([f.pose, f.c, np.zeros(model.t_combined - len(f.c))])
            clip_sse += float((weights * (x[i] - xq) ** 2).sum())
        if render_frames:
            image, lm = item.images[i], item.landmarks[i]
            clip.plain.add(image, _rebuild(model, seq.pose[i], seq.c[i],
                                           plain_segments[i] if plain_segments else None, image), lm)
            if f is not None:
                out = _rebuild(model, f.pose, f.c, f.segments, image)
                clip.coded.add(image, out, lm)
                clip.sharp.add(model, image, lm, {"coded": out})
    return clip_sse


def _codec_figures(model: Model, kbps: float, plan: str, tally: _CodecTally, render_frames: bool,
                   fitting) -> dict:
    """The figures of ``facecast eval codec`` from the clips' sums."""
    coded, plain, frames = tally.coded, tally.plain, tally.frames
    duration = tally.periods / tally.fps
    out = {
        "frames": frames,
        "clips": tally.n_clips,
        "kbps_target": kbps,
        "kbps": round(8 * tally.total_bytes / duration / 1000, 4),
        "psnr_db": round(coded.psnr("face"), 3) if render_frames else None,
        "psnr_unquantised_db": round(plain.psnr("face"), 3) if render_frames else None,
        "psnr_loss_db": round(plain.psnr("face") - coded.psnr("face"), 3) if render_frames else None,
        "mouth_psnr_db": round(coded.psnr("mouth"), 3) if render_frames else None,
        "eyes_psnr_db": round(coded.psnr("eyes"), 3) if render_frames else None,
        "mouth_sharpness_ratio": finite_or_none(tally.sharp.ratio("coded"), 4) if render_frames else None,
        "segments": [s.name for s in model.segments],
        "bytes": tally.total_bytes,
        "header_bytes": tally.header_bytes,
        "duration_s": round(duration, 3),
        "max_kbps_any_second": round(tally.worst_second, 4),
        "n_c_mean": round(float(np.mean(tally.n_c)), 2),
        "dropped_frames": int(tally.dropped),
        "weighted_distortion_mse": round(tally.sse / frames, 4),
        "rd_bound_kbps": round(tally.bound_bits / duration / 1000, 4),
        "rd_bound_first_order_kbps": round(tally.innovation_bits / duration / 1000, 4),
        "plan": plan,
        "parameters": "landmarks" if fitting is None else "tracked",
        "encode_fps": round(frames / tally.enc_seconds, 1) if tally.enc_seconds else None,
        "decode_fps": round(frames / tally.dec_seconds, 1) if tally.dec_seconds else None,
        "model_id": model.model_id,
        "t_combined": model.t_combined,
    }
    out["rd_gap_kbps"] = round(out["kbps"] - out["rd_bound_kbps"], 4)
    return out


def _rebuild(model: Model, pose, c, segments, image):
    """The decoder's picture: the whole-face render, with the open segments if the model has any."""
    if not model.segments:
        return render(model, pose, c, image)
    segs = list(segments or ()) + [None] * (len(model.segments) - len(segments or ()))
    return render_with_segments(model, pose, c, segs, image)


def code_and_decode(settings, seq: Sequence, schedule, model: Model) -> tuple[bytes, dict]:
    """(stream file bytes, the frames a decoder gets from them by pts) of ``seq`` under ``settings``."""
    _, packets = encode_all(settings, seq.frames(), schedule)
    data = stream_bytes(settings.header, packets)
    header, packet_bytes = split_stream(data)
    decoder = Decoder(header, model)
    return data, {f.pts: f for p in packet_bytes for f in decoder.decode(p)}


def training_sample(model: Model, corpus: Corpus, n_clips: int = 10) -> list[Sequence]:
    """Parameters of the first ``n_clips`` clips the model was trained on (for a one-pass plan)."""
    trained = set(model.meta.get("clips", []))
    clips = tuple(c for c in corpus.clips if c.name in trained)[:n_clips]
    if not clips:
        raise CorpusError(f"{corpus.root}: none of the model's training clips is here")
    return [p.sequence for p in clip_params(model, Corpus(corpus.root, clips), keep_images=False)]


__all__ = ["ClipParams", "held_out_corpus", "clip_params", "rd_bounds", "eval_codec",
           "training_sample"]
