"""Whole against multi-segment (MAM) models on GRID s1's held-out clips.

Builds (if missing) four models of the first 100 clips into out/bench/segments/:
``mam-<ref>.fcm`` (``--segments mam``) and ``whole-<ref>-<t+K>.fcm`` (``--count t + K``,
the equal-parameter whole model), for the mean and the canonical reference; then
runs ``facecast eval segments`` on the 100 held-out clips for each reference and
prints one JSON object (also written to out/bench/segments.json):

* face / mouth / eyes PSNR and the mouth sharpness ratio, whole against mam,
  unquantised, at equal parameter count, and at equal total rate (1, 2, 4 kbit/s
  through the stand-in quantiser, ``facecast.evaluation.segments``);
* ``--sensitivity``: the segment weights' face-MSE per unit squared measured by
  rendering perturbations on training frames, against ``relative_sensitivities``;
* ``--speed``: render() of the MAM model's whole face against render_with_segments,
  median of 5 passes over 100 held-out frames, one thread.

    python benchmarks/bench_segments.py [--refs mean canonical] [--clips N] [--sensitivity] [--speed]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from _common import CORPUS, OUT, median, need_corpus  # noqa: E402

import numpy as np  # noqa: E402

SEG = OUT / "segments"


def facecast(*args) -> None:
    subprocess.run([sys.executable, "-m", "facecast", *map(str, args)], check=True)


def ensure_models(ref: str, clips: int = 100) -> tuple:
    from facecast.model.modelio import load_model

    SEG.mkdir(parents=True, exist_ok=True)
    mam_path = SEG / f"mam-{ref}.fcm"
    if not mam_path.exists():
        facecast("build", CORPUS, "-o", mam_path, "--clips", clips, "--segments", "mam",
                 "--reference", ref, "-q")
    mam = load_model(mam_path)
    count = mam.t_combined + sum(s.n_modes for s in mam.segments)
    whole_path = SEG / f"whole-{ref}-{count}.fcm"
    if not whole_path.exists():
        facecast("build", CORPUS, "-o", whole_path, "--clips", clips, "--count", count,
                 "--reference", ref, "-q")
    return mam, load_model(whole_path)


def sensitivity(model, corpus, n_clips: int = 3) -> dict:
    """Measured face-region MSE per unit² of segment weights, relative to c's, on training frames."""
    from facecast.model.combined import project
    from facecast.model.segments import (is_open, relative_sensitivities, render_with_segments,
                                         segment_weights)
    from facecast.corpus.reader import Corpus, iter_labelled_frames
    from facecast.model.regions import hull_mask

    trained = set(model.meta["clips"])
    clips = tuple(c for c in corpus.clips if c.name in trained)[:n_clips]
    c_meas, s_meas = [], [[] for _ in model.segments]
    sd = np.sqrt(model.combined_variances)
    for k, (_, _, img, lm) in enumerate(iter_labelled_frames(Corpus(corpus.root, clips),
                                                             progress=False)):
        if k % 5:
            continue
        flags = is_open(model, lm)
        pose, c = project(model, img, lm)
        w = segment_weights(model, img, lm, pose, c, flags)
        base = render_with_segments(model, pose, c, w, img).astype(float)
        mask = hull_mask(lm, img.shape[:2], -3)
        for j in range(0, model.t_combined, 6):
            cc = c.copy()
            cc[j] += 2 * sd[j]
            d = render_with_segments(model, pose, cc, w, img).astype(float) - base
            c_meas.append((d ** 2)[mask].mean() / (2 * sd[j]) ** 2)
        for i, seg in enumerate(model.segments):
            if w[i] is None:
                continue
            for j in range(0, seg.n_modes, 4):
                e = 2 * np.sqrt(seg.variances[j])
                ww = list(w)
                ww[i] = w[i].copy()
                ww[i][j] += e
                d = render_with_segments(model, pose, c, ww, img).astype(float) - base
                s_meas[i].append((j, (d ** 2)[mask].mean() / e ** 2))
    mc = float(np.mean(c_meas))
    rel = relative_sensitivities(model)
    out = {"c_mse_per_unit2_times_3N": round(mc * 3 * model.reference.n_pixels, 4)}
    for i, seg in enumerate(model.segments):
        js = sorted({j for j, _ in s_meas[i]})
        measured = [float(np.mean([v for jj, v in s_meas[i] if jj == j]) / mc) for j in js]
        out[seg.name] = {"modes": js, "measured_relative": [round(x, 3) for x in measured],
                         "model_relative": [round(float(rel[i][j]), 3) for j in js],
                         "median_ratio": round(float(np.median(np.array(measured) / rel[i][js])), 3)}
    return out


def speed(model, corpus, frames: int = 100, passes: int = 5) -> dict:
    from facecast.model.combined import project, render
    from facecast.model.segments import is_open, render_with_segments, segment_weights
    from facecast.corpus.reader import Corpus, iter_labelled_frames
    from facecast.corpus.reader import held_out_corpus

    held = held_out_corpus(model, corpus, 3)
    items = []
    for _, _, img, lm in iter_labelled_frames(Corpus(corpus.root, held.clips), progress=False):
        pose, c = project(model, img, lm)
        items.append((img, pose, c, segment_weights(model, img, lm, pose, c, is_open(model, lm))))
        if len(items) >= frames:
            break
    times = {"render": [], "render_with_segments": []}
    for _ in range(passes):
        start = time.perf_counter()
        for img, pose, c, _w in items:
            render(model, pose, c, img)
        times["render"].append(len(items) / (time.perf_counter() - start))
        start = time.perf_counter()
        for img, pose, c, w in items:
            render_with_segments(model, pose, c, w, img)
        times["render_with_segments"].append(len(items) / (time.perf_counter() - start))
    opened = float(np.mean([sum(x is not None for x in w) for *_, w in items]))
    return {"frames": len(items), "mean_open_segments": round(opened, 2),
            **{f"{k}_fps": round(median(v), 1) for k, v in times.items()}}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--refs", nargs="+", default=["mean", "canonical"])
    p.add_argument("--clips", type=int, default=None, help="only the first N held-out clips")
    p.add_argument("--kbps", type=float, nargs="+", default=[1.0, 2.0, 4.0])
    p.add_argument("--sensitivity", action="store_true")
    p.add_argument("--speed", action="store_true")
    p.add_argument("--no-eval", action="store_true", help="only --sensitivity / --speed")
    p.add_argument("--frame-step", type=int, default=1, help="every k-th frame only")
    args = p.parse_args()
    need_corpus()
    from facecast.corpus.reader import open_corpus
    from facecast.evaluation.segments import eval_segments, summary_rows

    corpus = open_corpus(CORPUS)
    result = {"corpus": str(CORPUS), "references": {}}
    for ref in args.refs:
        mam, whole = ensure_models(ref)
        entry = {}
        if not args.no_eval:
            start = time.perf_counter()
            r = eval_segments(mam, corpus, kbps=tuple(args.kbps), whole_model=whole,
                              clips=args.clips, progress=False, frame_step=args.frame_step)
            entry["eval_seconds"] = round(time.perf_counter() - start, 1)
            r["summary"] = summary_rows(r)
            entry["eval"] = r
            print(json.dumps({ref: r["summary"]}), file=sys.stderr, flush=True)
        if args.sensitivity:
            entry["sensitivity"] = sensitivity(mam, corpus)
        if args.speed:
            entry["speed"] = speed(mam, corpus)
        result["references"][ref] = entry
    OUT.mkdir(parents=True, exist_ok=True)
    name = "segments.json" if args.clips is None and not args.no_eval else \
        f"segments-{'checks' if args.no_eval else str(args.clips) + 'clips'}.json"
    (OUT / name).write_text(json.dumps(result, indent=1))
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
