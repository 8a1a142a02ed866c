"""Measuring segment models: whole against MAM, by region, at equal rate and equal size.

``facecast eval segments MODEL CORPUS`` projects every held-out frame once (pose,
c and the open segments' weights) and rebuilds it several ways from the *same*
model file: "whole" draws only the whole-face model (c), "mam" blends the open
segments over it (d = {c, b_a^i}, design paper 5.2.1). Unless its segments *own*
pixels, the whole-face part of a MAM model is exactly the model ``--segments
whole`` builds from the same corpus (the segments add to the file, they change
nothing else), so this compares the two models on identical frames. The built-in
``mam``'s mouth segments own the mouth (its whole-face part holds the mouth at the
mean), so for it "whole" is ``--whole-model`` with its c cut to the MAM's t
components (the combined PCAs are nested), and ``--whole-model`` is required.

Figures per configuration: face, mouth and eyes PSNR (facecast.model.regions'
regions and pooling) and the mouth sharpness ratio: the mean gradient magnitude
(Sobel, grey levels) inside the inner-lip polygon (points 60-67) of the frames
whose mouth is open, of the rebuilt frame over the original's (1.0: as sharp as
the original; a blurred mouth is below 1).

Configurations:

* unquantised: whole = all of c; mam = all of c plus the open segments' weights;
* equal parameter count: mam = its t combined weights plus every segment weight
  (K in all, counting a segment as sent in every frame, which flatters whole),
  against a whole-face model of the same corpus built with ``--count t + K``
  (``--whole-model``); its first t modes are the MAM's own (the PCAs are nested);
* equal total bitrate R kbit/s: a STAND-IN for the codec (``--codec`` runs the
  real bitstream instead): reverse water-filling of a budget of
  R * 1000 / fps bits a frame over the Gaussian rates of c's components and of
  the segment weights (the latter counted only in the share of frames where the
  segment is open), each component weighted by its face-region MSE per unit²
  (``segments.relative_sensitivities`` times the segment's importance); every kept component is quantised with
  the uniform step sqrt(12 theta / weight), the rest set to zero. The segment
  weights are computed against the quantised c (closed loop, as a decoder sees
  it). Pose is not quantised (it is the same for both). With ``--whole-model``
  the whole side of each rate uses that model's longer c (water-filling keeps
  what pays), so the MAM is never compared with a whole model starved of modes.
  The bound is memoryless; the real codec predicts from the previous frame but
  pays for pose, headers and its quantisers, and lands within about 10 % of this
  bound at 1-8 kbit/s (benchmarks/codec_notes.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from facecast.model.combined import Model, project, render
from facecast.model.segments import (is_open, owns_pixels, relative_sensitivities,
                                     render_with_segments, segment_weights)
from facecast.corpus.reader import Corpus, iter_labelled_frames, video_rate
from facecast.errors import CorpusError, ModelError
from facecast.model.regions import ErrorPool
from facecast.corpus.reader import held_out_corpus
from facecast.evaluation.sharpness import Sharpness, add_sharpness

DEFAULT_KBPS = (1.0, 2.0, 4.0)
# The mouth's openness rule when the model has no mouth segment (plugins.segments "mam").


# ---------------------------------------------------------------- the stand-in quantiser


@dataclass(frozen=True)
class StandInPlan:
    """Uniform steps from reverse water-filling (0 step: the component is not sent)."""

    theta: float
    c_steps: np.ndarray                   # (t,)
    segment_steps: list[np.ndarray]       # one (k_i,) per segment
    bits_per_frame: float                 # the Gaussian rate it spends


def need_whole_model(model: Model, whole_model: Model | None, what: str) -> None:
    if whole_model is None and owns_pixels(model):
        owners = ", ".join(s.name for s in model.segments if s.owns)
        raise ModelError(f"{what}: the model's segments {owners} own their pixels, so its whole-face "
                         "part does not model them; pass --whole-model W.fcm (a model of the same "
                         "clips built without segments)")


def first_components(c: np.ndarray, t: int) -> np.ndarray:
    """``c`` with every component after the first ``t`` zeroed: a whole model whose combined
    PCA is nested, drawn as the t-mode model of the same clips."""
    out = np.array(c, dtype=np.float64, copy=True)
    out[t:] = 0.0
    return out


def standin_segment_weights(model: Model, importance: float = 1.0) -> list[np.ndarray]:
    """Each segment weight's face-MSE weight for the stand-in, relative to a c weight's:
    ``relative_sensitivities`` times the segment's importance (times ``importance``)."""
    return [importance * s.importance * r for s, r in zip(model.segments, relative_sensitivities(model))]


def _rate(theta: float, v: np.ndarray, share: np.ndarray) -> float:
    return float((share * 0.5 * np.log2(np.maximum(v / theta, 1.0))).sum())


def standin_plan(c_variances: np.ndarray, segment_variances: list[np.ndarray],
                 segment_weights_: list, open_share: list[float],
                 bits_per_frame: float, c_count: int | None = None,
                 use_segments: bool = True) -> StandInPlan:
    """Share ``bits_per_frame`` between c (weight 1) and the segment weights by water-filling.

    ``c_count`` limits c to its first components; ``use_segments`` False plans c alone.
    """
    cv = np.asarray(c_variances, dtype=np.float64)[:c_count]
    parts_v, parts_w, parts_s = [cv], [np.ones(len(cv))], [np.ones(len(cv))]
    if use_segments:
        for v, w, s in zip(segment_variances, segment_weights_, open_share):
            parts_v.append(np.asarray(v, np.float64))
            parts_w.append(np.broadcast_to(np.asarray(w, np.float64), (len(v),)))
            parts_s.append(np.full(len(v), s))
    wv = np.concatenate(parts_v) * np.concatenate(parts_w)
    share = np.concatenate(parts_s)
    lo, hi = math.log(wv.max() * 1e-12), math.log(wv.max())
    for _ in range(100):              # rate falls as theta rises: bisect in log theta
        mid = 0.5 * (lo + hi)
        if _rate(math.exp(mid), wv, share) > bits_per_frame:
            lo = mid
        else:
            hi = mid
    theta = math.exp(hi)
    w = np.concatenate(parts_w)
    steps = np.where(wv > theta, np.sqrt(12.0 * theta / w), 0.0)
    c_steps = np.zeros(len(c_variances))
    c_steps[:len(cv)] = steps[:len(cv)]
    seg_steps, at = [], len(cv)
    for v in segment_variances:
        if use_segments:
            seg_steps.append(steps[at:at + len(v)])
            at += len(v)
        else:
            seg_steps.append(np.zeros(len(v)))
    return StandInPlan(theta, c_steps, seg_steps, _rate(theta, wv, share))


def _quantise(x: np.ndarray, steps: np.ndarray) -> np.ndarray:
    safe = np.where(steps > 0, steps, 1.0)
    return np.where(steps > 0, np.round(x / safe) * safe, 0.0)


def standin_quantise(plan: StandInPlan, c: np.ndarray, weights: list[np.ndarray | None]):
    """(c, segment weights) as the stand-in decoder would see them."""
    cq = _quantise(c, plan.c_steps)
    wq = [None if w is None or not np.any(s > 0) else _quantise(w, s)
          for w, s in zip(weights, plan.segment_steps)]
    return cq, wq


# ---------------------------------------------------------------- the measurement




def eval_segments(model: Model, corpus: Corpus, kbps: tuple[float, ...] = DEFAULT_KBPS,
                  whole_model: Model | None = None, held_out: bool = True, clips: int | None = None,
                  fps: float | None = None, progress: bool = True, frame_step: int = 1,
                  importance: float = 1.0) -> dict:
    """Whole against MAM on the held-out clips of ``corpus`` (the module docstring).

    whole_model : a whole-face model of the same training clips with more combined
        modes (``--count t + K`` for the equal-parameter comparison).
    frame_step : measure every k-th frame only (a quick look; 1 for the figures).
    importance : weight of a segment's pixels against the rest of the face in the
        stand-in's allocation (1: plain face-region MSE; above 1 favours the
        perceptually important segments, at some cost to the rest of the face).
    """
    if not model.segments:
        raise ModelError("eval segments: the model has no segments; build it with --segments mam")
    corpus = held_out_corpus(model, corpus, clips) if held_out else Corpus(corpus.root, corpus.clips[:clips])
    _check_whole_model(model, whole_model)
    n_train = max(int(model.meta.get("n_train") or 1), 1)
    share = [s.n_open / n_train for s in model.segments]
    need_whole_model(model, whole_model, "eval segments")
    if fps is None:                 # the stand-in's bits per frame at the corpus's own rate
        fps = float(video_rate(corpus.clips[0])) if corpus.clips else 25.0
    plans = _standin_plans(model, whole_model, kbps, fps, importance, share)
    names = ["whole", "mam"] + (["whole_eq"] if whole_model is not None else []) + list(plans)
    pools = {n: ErrorPool() for n in names}
    sharp = Sharpness(rebuilt={n: 0.0 for n in names})
    open_counts = np.zeros(len(model.segments))
    frames = 0
    for _clip, index, image, lm in iter_labelled_frames(corpus, progress=progress):
        if index % frame_step:
            continue
        flags, rebuilt = _rebuild_every_way(model, whole_model, plans, image, lm)
        open_counts += flags
        _measure(pools, sharp, image, lm, rebuilt, model)
        frames += 1
    if frames == 0:
        raise CorpusError(f"{corpus.root}: no frame with landmarks to evaluate")
    results = {name: _result_row(pools[name], sharp, name, plans.get(name)) for name in names}
    return _segments_report(model, whole_model, corpus, frames, sharp, open_counts, results)


def _check_whole_model(model: Model, whole_model: Model | None) -> None:
    """``--whole-model``, if given, has no segments and the MAM model's training clips."""
    if whole_model is not None:
        if whole_model.segments:
            raise ModelError("--whole-model: expected a model without segments")
        if set(whole_model.meta.get("clips", [])) != set(model.meta.get("clips", [])):
            raise ModelError("--whole-model: was not built from the same clips as the MAM model")


def _standin_plans(model: Model, whole_model: Model | None, kbps: tuple[float, ...], fps: float,
                   importance: float, share: list[float]) -> dict[str, StandInPlan]:
    """The stand-in quantiser's plan of each side at each rate, by name ("whole@2", "mam@2")."""
    rel = standin_segment_weights(model, importance)
    seg_var = [s.variances for s in model.segments]
    plans = {}
    wm = model if whole_model is None else whole_model
    for r in kbps:
        bits = r * 1000.0 / fps
        plans[f"whole@{r:g}"] = standin_plan(wm.combined_variances, [], [], [], bits,
                                             use_segments=False)
        plans[f"mam@{r:g}"] = standin_plan(model.combined_variances, seg_var, rel, share, bits)
    return plans


def _rebuild_every_way(model: Model, whole_model: Model | None, plans: dict[str, StandInPlan],
                       image, lm) -> tuple[np.ndarray, dict]:
    """(the segments' open flags, the frame rebuilt each way by name) of one frame."""
    wm = model if whole_model is None else whole_model
    pose, c = project(model, image, lm)
    flags = is_open(model, lm)
    # Segment weights are always computed against the c the decoder holds (closed loop).
    w = segment_weights(model, image, lm, pose, c, flags)
    rebuilt = {"mam": render_with_segments(model, pose, c, w, image)}
    if whole_model is not None:
        pose_w, c_w = project(whole_model, image, lm)
        rebuilt["whole_eq"] = render(whole_model, pose_w, c_w, image)
    else:
        pose_w, c_w = pose, c
    if owns_pixels(model):      # the whole model's first t modes: a t-mode whole-face model
        rebuilt["whole"] = render(whole_model, pose_w, first_components(c_w, model.t_combined), image)
    else:
        rebuilt["whole"] = render(model, pose, c, image)
    for name, plan in plans.items():
        if name.startswith("mam"):
            cq, _ = standin_quantise(plan, c, [None] * len(w))
            _, wq = standin_quantise(plan, c, segment_weights(model, image, lm, pose, cq, flags))
            rebuilt[name] = render_with_segments(model, pose, cq, wq, image)
        else:
            cq, _ = standin_quantise(plan, c_w, [])
            rebuilt[name] = render(wm, pose_w, cq, image)
    return flags, rebuilt


def _result_row(pool: ErrorPool, sharp: Sharpness, name: str, plan: StandInPlan | None) -> dict:
    """One configuration's figures (and, for a rate, what its stand-in plan kept)."""
    row = {"psnr_db": round(pool.psnr("face"), 3), "mouth_psnr_db": round(pool.psnr("mouth"), 3),
           "eyes_psnr_db": round(pool.psnr("eyes"), 3),
           "mouth_sharpness_ratio": round(sharp.ratio(name), 4)}
    if plan is not None:
        row["gaussian_bits_per_frame"] = round(plan.bits_per_frame, 2)
        row["c_kept"] = int((plan.c_steps > 0).sum())
        row["segment_weights_kept"] = [int((s > 0).sum()) for s in plan.segment_steps]
    return row


def _segments_report(model: Model, whole_model: Model | None, corpus: Corpus, frames: int,
                     sharp: Sharpness, open_counts: np.ndarray, results: dict) -> dict:
    """The result of ``eval_segments``: the frames, the segments' use, and ``results``."""
    t = model.t_combined
    k_total = sum(s.n_modes for s in model.segments)
    return {
        "frames": frames,
        "clips": len(corpus.clips),
        "mouth_open_frames": sharp.frames,
        "segment_open_share": {s.name: round(float(n / frames), 4)
                               for s, n in zip(model.segments, open_counts)},
        "segment_modes": {s.name: s.n_modes for s in model.segments},
        "t_combined": t,
        "parameters": {"mam_c": t, "segment_weights": k_total, "mam_total": t + k_total,
                       "mam_mean_sent": round(t + float(sum(n * s.n_modes for n, s in
                                                          zip(open_counts / frames, model.segments))), 2),
                       "whole_eq_c": None if whole_model is None else whole_model.t_combined},
        "reference": (model.meta.get("reference") or {}).get("name"),
        "model_id": model.model_id,
        "results": results,
    }


def _measure(pools: dict, sharp: Sharpness, image, lm, rebuilt: dict, model) -> None:
    for name, out in rebuilt.items():
        pools[name].add(image, out, lm)
    add_sharpness(sharp, model, image, lm, rebuilt)


def _code(model: Model, kbps: float, seq, settings=None, schedule=None):
    """Encode ``seq`` with the real codec (planned two-pass unless given); decoded frames by pts."""
    from facecast.codec.ratecontrol import plan_two_pass
    from facecast.evaluation.codec import code_and_decode

    if settings is None:
        settings, schedule = plan_two_pass(model, kbps, seq)
    data, decoded = code_and_decode(settings, seq, schedule, model)
    return decoded, len(data), settings, schedule


def eval_segments_codec(model: Model, corpus: Corpus, whole_model: Model | None = None,
                        kbps: tuple[float, ...] = (2.0,), clips: int | None = 20,
                        progress: bool = True) -> dict:
    """Whole against MAM through the real bitstream (codec/encoder.py), per held-out clip.

    Each clip is planned two-pass and encoded at each rate as ``facecast eval codec``
    does: whole with ``whole_model`` (default the MAM model's own whole-face part),
    MAM with its segment weights. The MAM's segment weights are residuals on the
    render of the c the decoder holds, so it is encoded twice: once to learn the
    decoded c, then with the weights recomputed against it (same plan).
    """
    from facecast.params import Sequence
    from facecast.corpus.reader import read_landmarks
    from facecast.progress import track

    if not model.segments:
        raise ModelError("eval segments: the model has no segments; build it with --segments mam")
    need_whole_model(model, whole_model, "eval segments --codec")
    wm = model if whole_model is None else whole_model
    corpus = held_out_corpus(model, corpus, clips)
    names = [f"{side}@{r:g}" for r in kbps for side in ("whole", "mam")]
    pools = {n: ErrorPool() for n in names}
    sharp = Sharpness(rebuilt={n: 0.0 for n in names})
    nbytes = {n: 0 for n in names}
    seconds, frames = 0.0, 0
    for clip in track(list(corpus.clips), "clips", enabled=progress):
        items = list(iter_labelled_frames(Corpus(corpus.root, (clip,)), progress=False))
        if not items:
            continue
        n_periods = len(read_landmarks(clip))
        rate = video_rate(clip)
        pts = np.array([i for _, i, _, _ in items])
        proj = [project(model, img, lm) for _, _, img, lm in items]
        flags = [is_open(model, lm) for _, _, _, lm in items]
        pose = np.array([p for p, _ in proj])
        c = np.array([cc for _, cc in proj])
        w0 = [tuple(segment_weights(model, img, lm, p, cc, f))
              for (_, _, img, lm), (p, cc), f in zip(items, proj, flags)]
        projw = proj if wm is model else [project(wm, img, lm) for _, _, img, lm in items]
        seq_w = Sequence(np.array([p for p, _ in projw]), np.array([cc for _, cc in projw]), pts,
                         n_periods, rate=rate)
        for r in kbps:
            decoded_w, nb, _, _ = _code(wm, r, seq_w)
            nbytes[f"whole@{r:g}"] += nb
            first, _, settings, schedule = _code(model, r, Sequence(pose, c, pts, n_periods, w0, rate=rate))
            w1, last = [], None
            for k, ((_, _, img, lm), f) in enumerate(zip(items, flags)):
                d = first.get(int(pts[k]), last)
                last = d
                w1.append(tuple(segment_weights(model, img, lm, d.pose, d.c, f)) if d is not None
                          else w0[k])
            decoded_m, nb, _, _ = _code(model, r, Sequence(pose, c, pts, n_periods, w1, rate=rate),
                                        settings, schedule)
            nbytes[f"mam@{r:g}"] += nb
            last_w = last_m = None
            for k, (_, _, img, lm) in enumerate(items):
                fw = decoded_w.get(int(pts[k]), last_w)
                fm = decoded_m.get(int(pts[k]), last_m)
                last_w, last_m = fw, fm
                rebuilt = {}
                if fw is not None:
                    rebuilt[f"whole@{r:g}"] = render(wm, fw.pose, fw.c, img)
                if fm is not None:
                    segs = list(fm.segments) + [None] * (len(model.segments) - len(fm.segments))
                    rebuilt[f"mam@{r:g}"] = render_with_segments(model, fm.pose, fm.c, segs, img)
                _measure(pools, sharp, img, lm, rebuilt, model)
        seconds += n_periods / float(rate)
        frames += len(items)
    if frames == 0:
        raise CorpusError(f"{corpus.root}: no frame with landmarks to evaluate")
    duration = seconds
    results = {n: {"psnr_db": round(pools[n].psnr("face"), 3),
                   "mouth_psnr_db": round(pools[n].psnr("mouth"), 3),
                   "eyes_psnr_db": round(pools[n].psnr("eyes"), 3),
                   "mouth_sharpness_ratio": round(sharp.ratio(n), 4),
                   "kbps": round(8 * nbytes[n] / duration / 1000, 4)} for n in names}
    return {"frames": frames, "clips": len(corpus.clips), "mouth_open_frames": sharp.frames // len(kbps),
            "codec": "real (codec/encoder.py, two-pass plan)", "model_id": model.model_id,
            "whole_model_id": wm.model_id, "results": results}


def summary_rows(result: dict) -> list[dict]:
    """Whole against mam, per comparison: the differences the issue asks for."""
    res = result["results"]
    pairs = [("unquantised", "whole", "mam")]
    if "whole_eq" in res:
        pairs.append(("equal parameters", "whole_eq", "mam"))
    if "whole" not in res:
        pairs = []
    label = "codec" if "codec" in result else "stand-in"
    pairs += [(f"{k.split('@')[1]} kbit/s ({label})", k, "mam@" + k.split("@")[1])
              for k in res if k.startswith("whole@")]
    rows = []
    for label, w, m in pairs:
        rows.append({"comparison": label, **{f"{key}_{side}": res[n][key]
                     for side, n in (("whole", w), ("mam", m))
                     for key in ("psnr_db", "mouth_psnr_db", "eyes_psnr_db", "mouth_sharpness_ratio")},
                     "mouth_gain_db": round(res[m]["mouth_psnr_db"] - res[w]["mouth_psnr_db"], 3),
                     "eyes_gain_db": round(res[m]["eyes_psnr_db"] - res[w]["eyes_psnr_db"], 3),
                     "face_gain_db": round(res[m]["psnr_db"] - res[w]["psnr_db"], 3)})
    return rows
