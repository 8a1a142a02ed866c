"""``facecast eval synth``: synthesise held-out sentences from their own phone timings and compare.

For every clip of the corpus that the inventory was not built from: its phones
and timings from its TextGrid, synthesis from the inventory, and comparison
with the clip's own parameters (its corpus landmarks projected into the model,
the stand-in for tracking). The synthesised c is an offset from a sentence's
level (synth.concatenate); the level is estimated from what a synthesiser may
know of the clip, its resting face (the mean c over its leading silence,
inventory.resting_face; ``recorded_base``), and the face is rendered at the
clip's own poses, since head motion is not synthesised from phones.

Measures (each method, pooled over clips):
- corr: per clip, the Pearson correlation over frames of each of the first 3
  components of c, averaged over the components, then over clips (the issue's
  figure). corr_speech: the same on the first 3 "speech components", the
  principal axes of within-sentence variation of c in the inventory (on GRID
  the first components of c mostly vary between recordings, not with speech).
- rmse (and rmse_speech): root mean square difference of those 3 components.
- dtw (and dtw_speech): dynamic-time-warping cost between the 3-component
  trajectories, per path step (measures.dtw_cost), averaged over clips.
- mouth_nme: mouth landmarks (48-67) of the synthesised face against the corpus
  landmarks, normalised by the outer-eye-corner distance.
- lip_corr: per clip, the Pearson correlation over frames of the inner-lip
  opening (points 62-66) and of the mouth width (48-54) of the synthesised
  face's landmarks against the corpus landmarks, averaged; then over clips. A
  speech measure that does not depend on how the model orders its components.
- psnr_db, mouth_psnr_db: rendered face against the real frames (evaluate.ErrorPool).
  A region model (``facecast build --points mouth``) draws only its region into the
  real frame, so its psnr_db keeps the real upper face and does not compare with a
  whole-face model's; mouth_psnr_db does.
Baselines: hard_concatenation (the same units, no overlap: each unit alone
inside its own phone), context_free (each phone's unit chosen by duration
alone, with no context target cost and no join cost: monophone units,
overlapped as the synthesis is), phone_mean (each phone's mean c at its centre,
placed at the target phone centres and joined by a shape-preserving cubic spline,
synth.phone_mean_trajectory).

- paired (under each baseline): the synthesis minus the baseline, per sentence,
  as [mean, standard error of the mean].
- triphone_coverage: share of the held-out phones whose triphone (left, phone,
  right) occurs in the inventory; levels: how the chosen units matched.
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np

from facecast.model.combined import Model
from facecast.model.pointsets import full_scheme, model_points
from facecast.corpus.reader import Corpus, iter_video, read_landmarks
from facecast.errors import CorpusError
from facecast.model.regions import ErrorPool
from facecast.progress import track
from facecast.speech.inventory import EDGE, Inventory, check_model, resting_face
from facecast.speech.measures import dtw_cost, lip_opening, mouth_nme, mouth_width, pearson
from facecast.speech.synth import (UnitIndex, Weights, concatenate, phone_mean_trajectory,
                                   select_units)
from facecast.speech.textgrid import read_phones
from facecast.speech.tracks import corpus_tracks

METHODS = ("synthesis", "hard_concatenation", "context_free", "phone_mean")
N_COMPONENTS = 3


def speech_basis(index: UnitIndex, k: int = N_COMPONENTS) -> np.ndarray:
    """(t, k): principal axes of the within-clip variation of c over the inventory."""
    inv = index.inv
    rows = []
    for j in range(len(inv.clips)):
        c, _ = inv.clip_frames(j)
        v = inv.valid[inv.clip_start[j]:inv.clip_start[j + 1]]
        rows.append(c[v] - c[v].mean(axis=0))
    x = np.concatenate(rows)
    k = min(k, x.shape[1])                 # a model with fewer modes than k
    _u, _s, vt = np.linalg.svd(x, full_matrices=False)
    basis = vt[:k].T
    # Fix the sign so that each axis's largest coefficient is positive (reproducible output).
    return basis * np.sign(basis[np.abs(basis).argmax(axis=0), np.arange(k)])


def recorded_base(index: UnitIndex, c: np.ndarray, targets) -> np.ndarray:
    """The level to synthesise a recorded sentence at, from what a synthesiser may know
    of it: its face before it speaks (the mean c over its leading silence)."""
    return index.base_for(resting_face(c, targets[0].label, targets[0].end, index.inv.fps))


def trajectories(index: UnitIndex, targets, n_frames: int, base: np.ndarray,
                 weights: Weights = Weights()) -> tuple[dict[str, np.ndarray], list[str]]:
    """c of every method for one sentence, and the match levels of the synthesis's units."""
    choice = select_units(index, targets, weights)
    # Context-free: each phone's unit by its duration alone. No join cost either: with
    # it, runs of units that were neighbours in a recording cost nothing to join, and a
    # run brings its recorded contexts with it.
    free = select_units(index, targets, weights, use_context=False, use_join=False)
    return {
        "synthesis": concatenate(index, choice.units, targets, n_frames, 1.0, base),
        "hard_concatenation": concatenate(index, choice.units, targets, n_frames, 0.0, base),
        "context_free": concatenate(index, free.units, targets, n_frames, 1.0, base),
        "phone_mean": phone_mean_trajectory(index, targets, n_frames, base),
    }, choice.levels


def triphones(inv: Inventory) -> set[tuple[str, str, str]]:
    return set(zip(inv.left.tolist(), inv.phone.tolist(), inv.right.tolist()))


class _Scores:
    def __init__(self):
        self.corr, self.corr_s, self.dtw, self.dtw_s, self.nme = [], [], [], [], []
        self.sq, self.sq_s, self.n = 0.0, 0.0, 0
        self.pool = ErrorPool()
        self.lips = []                 # per clip: mean corr of lip opening and mouth width
        self._lm_pred, self._lm_true = [], []

    def add_landmarks(self, pred: np.ndarray, true: np.ndarray) -> None:
        self.nme.append(mouth_nme(pred[None], true[None]))
        self._lm_pred.append(pred)
        self._lm_true.append(true)

    def end_clip(self) -> None:
        if len(self._lm_pred) > 2:
            p, t = np.array(self._lm_pred), np.array(self._lm_true)
            self.lips.append(np.mean([pearson(lip_opening(p), lip_opening(t)),
                                      pearson(mouth_width(p), mouth_width(t))]))
        self._lm_pred, self._lm_true = [], []

    def add(self, syn, real, basis, valid):
        k = min(N_COMPONENTS, syn.shape[1])
        a, b = syn[valid], real[valid]
        self.corr.append(np.mean([pearson(a[:, j], b[:, j]) for j in range(k)]))
        sa, sb = a @ basis, b @ basis
        self.corr_s.append(np.mean([pearson(sa[:, j], sb[:, j]) for j in range(k)]))
        self.sq += float(((a[:, :k] - b[:, :k]) ** 2).sum())
        self.sq_s += float(((sa - sb) ** 2).sum())
        self.n += a.shape[0] * k
        self.dtw.append(dtw_cost(a[:, :k], b[:, :k]))
        self.dtw_s.append(dtw_cost(sa, sb))

    def result(self) -> dict:
        out = {"corr": round(float(np.mean(self.corr)), 4),
               "corr_speech": round(float(np.mean(self.corr_s)), 4),
               "rmse": round(float(np.sqrt(self.sq / self.n)), 2),
               "rmse_speech": round(float(np.sqrt(self.sq_s / self.n)), 2),
               "dtw": round(float(np.mean(self.dtw)), 2),
               "dtw_speech": round(float(np.mean(self.dtw_s)), 2)}
        if self.nme:
            out["mouth_nme"] = round(float(np.mean(self.nme)), 5)
        if self.lips:
            out["lip_corr"] = round(float(np.mean(self.lips)), 4)
        if self.pool.count["face"]:
            out["psnr_db"] = round(self.pool.psnr("face"), 3)
            out["mouth_psnr_db"] = round(self.pool.psnr("mouth"), 3)
        return out


def paired(a: _Scores, b: _Scores) -> dict:
    """Per-sentence differences a - b of corr, corr_speech, dtw, dtw_speech: mean and its
    standard error, so that a difference can be told from the spread between sentences."""
    out = {}
    for name, x, y in (("corr", a.corr, b.corr), ("corr_speech", a.corr_s, b.corr_s),
                       ("dtw", a.dtw, b.dtw), ("dtw_speech", a.dtw_s, b.dtw_s)):
        d = np.array(x) - np.array(y)
        se = round(float(d.std(ddof=1) / np.sqrt(len(d))), 4) if len(d) > 1 else None  # JSON has no NaN
        out[f"synthesis_minus_this_{name}"] = [round(float(d.mean()), 4), se]
    return out


def held_out_clips(inv: Inventory, corpus: Corpus, limit: int | None = None,
                   include_inventory: bool = False) -> Corpus:
    built = set() if include_inventory else set(inv.clips.tolist())
    clips = tuple(c for c in corpus.clips if c.name not in built)[:limit]
    if not clips:
        raise CorpusError(f"{corpus.root}: no held-out clips; the inventory was built from all "
                          f"{len(built)} of them")
    return Corpus(corpus.root, clips)


def eval_synth(model: Model, inv: Inventory, corpus: Corpus, align_dir: str | Path,
               cache: str | Path | None = "out/speech/cache", limit: int | None = None,
               render: bool = True, weights: Weights = Weights(), progress: bool = True,
               keep: dict | None = None, include_inventory: bool = False) -> dict:
    """Every figure of ``facecast eval synth``. ``keep``, when a dict, receives per clip
    the (targets, real c, poses, methods' c) for the side-by-side video.
    ``include_inventory`` also synthesises the inventory's own clips (a sanity check:
    their own units are there to be found)."""
    check_model(inv, model)
    align_dir = Path(align_dir)
    corpus = held_out_clips(inv, corpus, limit, include_inventory)
    index = UnitIndex.of(inv)
    basis = speech_basis(index)
    known = triphones(inv)
    tracks = corpus_tracks(model, corpus, cache, progress)
    scores = {m: _Scores() for m in METHODS}
    reference = _Scores()
    levels: Counter = Counter()
    covered = total = 0
    renderer = model.renderer
    for clip in track(corpus.clips, "synthesising held-out", enabled=progress):
        grid = align_dir / f"{clip.name}.TextGrid"
        if not grid.is_file():
            raise CorpusError(f"{grid}: no phone alignment for held-out clip {clip.name} "
                              f"(run facecast align on the whole corpus)")
        targets = read_phones(grid)
        tr = tracks[clip.name]
        n = len(tr.c)
        labels = [t.label for t in targets]
        for i, p in enumerate(labels):
            ctx = (labels[i - 1] if i else EDGE, p, labels[i + 1] if i + 1 < len(labels) else EDGE)
            covered += ctx in known
            total += 1
        outs, lv = trajectories(index, targets, n, recorded_base(index, tr.c, targets), weights)
        levels.update(lv)
        for m, c in outs.items():
            scores[m].add(c, tr.c, basis, tr.valid)
        reference.add(tr.c, tr.c, basis, tr.valid)
        if keep is not None:
            keep[clip.name] = (targets, tr.c, tr.pose, outs)
        if render:
            lms = read_landmarks(clip)
            for k, frame in enumerate(iter_video(clip)):
                if k >= n or not tr.valid[k]:
                    continue
                true = lms[k].astype(np.float64)
                for m, c in outs.items():
                    scores[m].pool.add(frame, renderer.render(tr.pose[k], c[k], frame), lms[k])
                    scores[m].add_landmarks(full_scheme(model, renderer.landmarks(tr.pose[k], c[k])), true)
                reference.pool.add(frame, renderer.render(tr.pose[k], tr.c[k], frame), lms[k])
                reference.add_landmarks(full_scheme(model, renderer.landmarks(tr.pose[k], tr.c[k])), true)
            for sc in list(scores.values()) + [reference]:
                sc.end_clip()
    result = {"sentences": len(corpus.clips), "inventory_clips": len(inv.clips),
              "inventory_units": inv.n_units, **scores["synthesis"].result(),
              "triphone_coverage": round(covered / max(total, 1), 4), "phones": total,
              "levels": dict(levels)}
    for m in METHODS[1:]:
        result[m] = scores[m].result()
        result[m]["paired"] = paired(scores["synthesis"], scores[m])
    ref = reference.result()
    result["tracked"] = {k: ref[k] for k in ("mouth_nme", "lip_corr", "psnr_db", "mouth_psnr_db")
                         if k in ref}
    result["weights"] = weights.__dict__ if hasattr(weights, "__dict__") else {}
    return result


def side_by_side(model: Model, corpus: Corpus, kept: dict, path: str | Path, n_clips: int = 4,
                 method: str = "synthesis") -> str:
    """Write real | synthesised for the first ``n_clips`` evaluated clips, their real audio muxed.

    A whole-face model's synthesised face is rendered at the real head pose into the
    real frame, so only the face's parameters differ between the halves. A region
    model (``--points mouth``) covers only part of the face, and the real frame's
    jaw moves in time with the real speech; so its region is drawn into the clip's
    first frame, held still at that frame's pose, and only the synthesis moves.
    """
    import cv2

    from facecast.speech.video import has_audio, write_video

    names = list(kept)[:n_clips]
    frames, audio = [], []
    renderer = model.renderer
    for name in names:
        clip = corpus.clip(name)
        _targets, _real, pose, outs = kept[name]
        c = outs[method]
        n = 0
        still = None
        for k, frame in enumerate(iter_video(clip)):
            if k >= len(c):
                break
            if model_points(model) is None:
                synth = renderer.render(pose[k], c[k], frame)
            else:
                still = (frame, pose[k]) if still is None else still
                synth = renderer.render(still[1], c[k], still[0])
            pair = np.hstack([frame, synth])
            for text, x in (("real", 6), ("synthesised", frame.shape[1] + 6)):
                cv2.putText(pair, text, (x, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1,
                            cv2.LINE_AA)
            cv2.putText(pair, name, (6, pair.shape[0] - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                        (255, 255, 0), 1, cv2.LINE_AA)
            frames.append(pair)
            n += 1
        audio.append((clip.video if has_audio(clip.video) else None, n / 25.0))
    write_video(path, frames, 25.0, audio=audio)
    return str(path)
