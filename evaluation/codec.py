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
"""

from __future__ import annotations

import time

import numpy as np

from facecast.codec.bitstream import Decoder, split_stream, stream_bytes
from facecast.codec.encoder import encode_all
from facecast.model.combined import Model, render
from facecast.codec.ratecontrol import (distortion_weights, fit_rho_codes, plan_stream, plan_two_pass, rd_bound, window_bytes)
from facecast.params import Sequence
from facecast.codec.quantise import RHO
from facecast.corpus.reader import Corpus
from facecast.errors import CorpusError
from facecast.model.segments import render_with_segments, sequence_with_segments
from facecast.model.regions import ErrorPool, finite_or_none
from facecast.corpus.reader import held_out_corpus
from facecast.evaluation.sharpness import Sharpness, add_sharpness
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


def eval_codec(model: Model, corpus: Corpus, kbps: float, held_out: bool = True,
               clips: int | None = None, plan: str = "two-pass",
               training_sample: list[Sequence] | None = None, intra_seconds: float = 0.5,
               frames_per_packet: int | None = None, render_frames: bool = True,
               progress: bool = False, fitting=None) -> dict:
    """Encode every clip at ``kbps``, decode, and measure (the figures of ``facecast eval codec``).

    plan : "two-pass" plans each clip from itself and fits every second into the
        budget; "training" plans once from ``training_sample`` (sequences of
        training clips) for every clip and relies on the live limiter.
    fitting : a tracker's fitting model (facecast.track): the parameters come from
        tracking the video instead of from the corpus landmarks (``--track``).
    """
    corpus = held_out_corpus(model, corpus, clips) if held_out else \
        Corpus(corpus.root, corpus.clips[:clips])
    if plan not in ("two-pass", "training"):
        raise ValueError(f"plan: {plan!r}, expected 'two-pass' or 'training'")
    shared = None
    if plan == "training":
        if not training_sample:
            raise ValueError("plan 'training' needs a training_sample")
        shared = plan_stream(model, kbps, 25, sample=training_sample, intra_seconds=intra_seconds,
                             frames_per_packet=frames_per_packet)
    weights = distortion_weights(model)
    coded, plain, sharp = ErrorPool(), ErrorPool(), Sharpness()
    if model.segments and not render_frames:
        raise ValueError("a multi-segment model needs the frames (render_frames) for its segment weights")
    total_bytes = header_bytes = periods = frames = n_clips = dropped = 0
    worst_second, n_c, enc_seconds, dec_seconds = 0.0, [], 0.0, 0.0
    sse, bound_bits, innovation_bits = 0.0, 0.0, 0.0
    fps = 25.0
    params = clip_params(model, corpus, keep_images=render_frames) if fitting is None else \
        tracked_clip_params(model, corpus, fitting, keep_images=render_frames)
    clips = track(params, f"codec at {kbps:g} kbit/s", total=len(corpus.clips), enabled=progress)
    for item in clips:
        seq = item.sequence
        if model.segments:          # each open segment's weights, against the projected c
            seq = sequence_with_segments(model, seq, item.images, item.landmarks)
        plain_segments = seq.segments
        if shared is None:
            settings, schedule = plan_two_pass(model, kbps, seq, intra_seconds=intra_seconds,
                                               frames_per_packet=frames_per_packet)
        else:
            settings, schedule = shared, {}
        fps = float(settings.header.rate)
        if model.segments:
            # Segment weights are residuals on the render of the c the decoder holds:
            # code once to learn it, then again (same plan) with the weights against
            # it, as `facecast encode` does.
            first = code_and_decode(settings, seq, schedule, model)[1]
            seq = sequence_with_segments(model, seq, item.images, item.landmarks,
                                         {pts: (f.pose, f.c) for pts, f in first.items()})
        start = time.perf_counter()
        encoder, packets = encode_all(settings, seq.frames(), schedule)
        enc_seconds += time.perf_counter() - start
        data = stream_bytes(settings.header, packets)          # what a stream file holds
        header, packet_bytes = split_stream(data)
        decoder = Decoder(header, model)
        start = time.perf_counter()
        decoded = {f.pts: f for p in packet_bytes for f in decoder.decode(p)}
        dec_seconds += time.perf_counter() - start
        seconds = window_bytes(encoder.header_bytes, packets, fps, encoder.header_time)
        worst_second = max([worst_second] + [8 * b / 1000 for b in seconds])
        x = np.concatenate([seq.pose, seq.c], axis=1)
        clip_sse, last = 0.0, None
        for i, frame in enumerate(seq.frames()):
            f = decoded.get(frame.pts, last)          # a dropped frame shows the last one decoded
            dropped += frame.pts not in decoded
            last = f
            if f is not None:
                xq = np.concatenate([f.pose, f.c, np.zeros(model.t_combined - len(f.c))])
                clip_sse += float((weights * (x[i] - xq) ** 2).sum())
            if render_frames:
                image, lm = item.images[i], item.landmarks[i]
                plain.add(image, _rebuild(model, seq.pose[i], seq.c[i],
                                          plain_segments[i] if plain_segments else None, image), lm)
                if f is not None:
                    out = _rebuild(model, f.pose, f.c, f.segments, image)
                    coded.add(image, out, lm)
                    add_sharpness(sharp, model, image, lm, {"coded": out})
        memoryless, first_order = rd_bounds(model, seq, clip_sse / len(x))
        bound_bits += memoryless * len(x)
        innovation_bits += first_order * len(x)
        sse += clip_sse
        total_bytes += len(data)
        header_bytes += encoder.header_bytes
        periods += seq.n_periods
        frames += len(x)
        n_clips += 1
        n_c.append(settings.header.n_c)
    if frames == 0:
        raise CorpusError(f"{corpus.root}: no frame with landmarks to encode")
    duration = periods / fps
    out = {
        "frames": frames,
        "clips": n_clips,
        "kbps_target": kbps,
        "kbps": round(8 * total_bytes / duration / 1000, 4),
        "psnr_db": round(coded.psnr("face"), 3) if render_frames else None,
        "psnr_unquantised_db": round(plain.psnr("face"), 3) if render_frames else None,
        "psnr_loss_db": round(plain.psnr("face") - coded.psnr("face"), 3) if render_frames else None,
        "mouth_psnr_db": round(coded.psnr("mouth"), 3) if render_frames else None,
        "eyes_psnr_db": round(coded.psnr("eyes"), 3) if render_frames else None,
        "mouth_sharpness_ratio": finite_or_none(sharp.ratio("coded"), 4) if render_frames else None,
        "segments": [s.name for s in model.segments],
        "bytes": total_bytes,
        "header_bytes": header_bytes,
        "duration_s": round(duration, 3),
        "max_kbps_any_second": round(worst_second, 4),
        "n_c_mean": round(float(np.mean(n_c)), 2),
        "dropped_frames": int(dropped),
        "weighted_distortion_mse": round(sse / frames, 4),
        "rd_bound_kbps": round(bound_bits / duration / 1000, 4),
        "rd_bound_first_order_kbps": round(innovation_bits / duration / 1000, 4),
        "plan": plan,
        "parameters": "landmarks" if fitting is None else "tracked",
        "encode_fps": round(frames / enc_seconds, 1) if enc_seconds else None,
        "decode_fps": round(frames / dec_seconds, 1) if dec_seconds else None,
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
