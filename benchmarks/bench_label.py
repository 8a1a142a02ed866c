"""The labelling page's figures: preparation time, time to the first frame, and how good
the predictions are, on GRID clips whose corpus landmarks stand in for the labeller.

A simulated labeller goes through the frames in the page's order and marks each done
with its corpus landmarks plus Gaussian noise (``--noise`` px per coordinate). After
each frame done from the K-th on, it waits for the predictor and scores the prediction
of the next frame in the order, and the template in its face box, against the corpus
landmarks: the mean point-to-point error over the 68 points divided by the outer eye
corners' distance (points 36 and 45; nme). Prints one JSON object (also written to
out/bench/label.json).

    python benchmarks/bench_label.py [--clips 6] [--done 20] [--frames 400] [--noise 1.0]
    python benchmarks/bench_label.py --other ../shared/data/other-talkers   # no truth: timings
    python benchmarks/bench_label.py --corpus OTHER --names swiz3n --done 12  # one talker whose
        # landmarks come from elsewhere (``facecast landmarks``: dlib's) stand in for the labels
    python benchmarks/bench_label.py --browser   # the page itself, in headless Chromium

``--browser``: the scripted labeller of tests/test_label_page.py drags every point of
``--done`` frames with the mouse (the page reloaded in the middle of frames 2 and
``--done``/2 + 1); from the sixth frame on it records, before any correction, the nme of
the points the page predicts (the model of all the frames done before it) and of the
template; then ``rebuild``: the model of the points placed against the model of the saved
labels read back, and of the placed points rounded to 1/1000 px (tests/test_label_page.py
``rebuild_comparison``). Written to out/bench/label-browser.json.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import CORPUS, OUT, ROOT, median, need_corpus


def nme(points, truth) -> float:
    return float(np.linalg.norm(points - truth, axis=1).mean() / np.linalg.norm(truth[36] - truth[45]))


def first_frame_seconds(labelling) -> dict:
    """Seconds from serving to the first frame's data and picture over HTTP."""
    from facecast.enrol.label import serve_in_thread

    server, _ = serve_in_thread(labelling, 0)
    try:
        base = f"http://127.0.0.1:{server.server_port}"
        t0 = time.perf_counter()
        current = json.load(urllib.request.urlopen(f"{base}/api/session"))["current"]
        json.load(urllib.request.urlopen(f"{base}/api/frames/{current}"))
        urllib.request.urlopen(f"{base}/api/frames/{current}/image").read()
        return {"http_first_frame_s": round(time.perf_counter() - t0, 4)}
    finally:
        server.shutdown()
        server.server_close()


def browser_curve(args) -> int:
    """The prediction curve as the page delivers it, from the browser test's labeller."""
    sys.path.insert(0, str(ROOT / "tests"))
    from facecast.corpus.reader import open_corpus, read_landmarks
    from facecast.enrol.label import open_session
    from test_label_page import CHROMIUM, _scripted_session, rebuild_comparison

    if not CHROMIUM.exists():
        sys.exit(f"--browser needs {CHROMIUM}")
    root = need_corpus(args.corpus)
    corpus = open_corpus(root, clips=args.clips)
    truth = {c.name: read_landmarks(c).astype(np.float64) for c in corpus.clips}
    work = Path(tempfile.mkdtemp(prefix="bench-label-browser-"))
    try:
        def factory():
            return open_session([c.video for c in corpus.clips], work / "labels", args.frames,
                                progress=False)

        t0 = time.perf_counter()
        placed, _, curve = _scripted_session(factory, lambda clip, frame: truth[clip][frame],
                                             args.noise, 5, work, lambda *_: None,
                                             total=args.done, reload_at=(1, args.done // 2))
        seconds = time.perf_counter() - t0
        rebuild = rebuild_comparison(placed, work / "labels", corpus, work / "models")
    finally:
        shutil.rmtree(work, ignore_errors=True)
    result = {"corpus": str(root), "clips": [c.name for c in corpus.clips], "noise_px": args.noise,
              "frames_labelled": args.done, "seconds": round(seconds, 1),
              "load_avg": [round(x, 2) for x in os.getloadavg()],
              "predicted_nme_max": round(max(r["predicted"] for r in curve), 4),
              "predicted_nme_median": round(median([r["predicted"] for r in curve]), 4),
              "template_nme_median": round(median([r["template"] for r in curve]), 4),
              "curve": [{k: (round(v, 4) if isinstance(v, float) else v) for k, v in r.items()}
                        for r in curve],
              "rebuild": rebuild}
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "label-browser.json").write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps(result, indent=1))
    return 0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--corpus", type=Path, default=CORPUS)
    p.add_argument("--clips", type=int, default=6, help="GRID clips given to the page")
    p.add_argument("--names", default=None,
                   help="comma-separated clip names to give instead of the first --clips "
                        "(one talker of a corpus of several, say)")
    p.add_argument("--done", type=int, default=20, help="frames the simulated labeller does")
    p.add_argument("--frames", type=int, default=400)
    p.add_argument("--noise", type=float, default=1.0, help="labelling noise, px per coordinate")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--other", type=Path, default=None,
                   help="a folder of videos without landmarks: only preparation and first-frame times")
    p.add_argument("--browser", action="store_true",
                   help="the scripted labeller in headless Chromium (tests/test_label_page.py)")
    args = p.parse_args()
    if args.browser:
        return browser_curve(args)

    from facecast.corpus.reader import open_corpus, read_landmarks
    from facecast.enrol.label import open_session
    from facecast.enrol.label_predict import template_points

    work = Path(tempfile.mkdtemp(prefix="bench-label-"))
    try:
        if args.other is not None:
            t0 = time.perf_counter()
            labelling = open_session([args.other], work / "labels", args.frames, progress=False)
            prepare = time.perf_counter() - t0
            s = labelling.session
            result = {"inputs": str(args.other), "videos": len(s.videos), "frames": len(s.candidates),
                      "faces_found": sum(c.box is not None for c in s.candidates),
                      "prepare_s": round(prepare, 2)}
            result.update(first_frame_seconds(labelling))
            t0 = time.perf_counter()
            labelling.predictor.stop()
            reopened = open_session([args.other], work / "labels", args.frames, progress=False)
            result["reopen_s"] = round(time.perf_counter() - t0, 3)
            reopened.predictor.stop()
            print(json.dumps(result))
            return 0

        root = need_corpus(args.corpus)
        corpus = open_corpus(root, clips=None if args.names else args.clips)
        if args.names:
            from facecast.corpus.reader import Corpus
            corpus = Corpus(corpus.root, tuple(corpus.clip(n) for n in args.names.split(",")))
        truth = {c.name: read_landmarks(c) for c in corpus.clips}
        rng = np.random.default_rng(args.seed)
        t0 = time.perf_counter()
        labelling = open_session([c.video for c in corpus.clips], work / "labels", args.frames,
                                 progress=False)
        prepare = time.perf_counter() - t0
        result = {"corpus": str(root), "clips": [c.name for c in corpus.clips], "frames": len(labelling.session.candidates),
                  "prepare_s": round(prepare, 2), "noise_px": args.noise,
                  "k": labelling.predictor.k}
        result.update(first_frame_seconds(labelling))
        s, pred = labelling.session, labelling.predictor
        rows, waits = [], []
        order = [i for i in s.order if np.isfinite(truth[s.candidates[i].clip][s.candidates[i].frame]).all()]
        for n, i in enumerate(order[:args.done]):
            c = s.candidates[i]
            if n >= pred.k:
                # the frame about to be labelled: its prediction against the template
                pred.want(i)
                t1 = time.perf_counter()
                pred.wait_idle(120)
                waits.append(time.perf_counter() - t1)
                got = pred.prediction(i)
                real = truth[c.clip][c.frame].astype(np.float64)
                rows.append({"done_before": n, "template_nme": nme(template_points(s, i), real),
                             "predicted_nme": nme(got.points, real) if got else None,
                             "model_frames": got.model_frames if got else None,
                             "predict_s": got.seconds if got else None})
            placed = truth[c.clip][c.frame] + rng.normal(0, args.noise, (68, 2))
            s.set_frame(i, "done", placed)
            pred.changed()
        pred.wait_idle(120)
        status = pred.status()
        pred.stop()
        have = [r for r in rows if r["predicted_nme"] is not None]
        result.update({
            "scored_frames": len(rows),
            "template_nme_median": round(median([r["template_nme"] for r in rows]), 4),
            "predicted_nme_median": round(median([r["predicted_nme"] for r in have]), 4),
            "predicted_nme_max": round(max(r["predicted_nme"] for r in have), 4),
            "predicted_within_003": sum(r["predicted_nme"] <= 0.03 for r in have),
            "predicted_nme_median_first5": round(median([r["predicted_nme"] for r in have[:5]]), 4),
            "template_nme_median_first5": round(median([r["template_nme"] for r in rows[:5]]), 4),
            "predicted_better": sum(r["predicted_nme"] < r["template_nme"] for r in have),
            "predict_s_median": round(median([r["predict_s"] for r in have]), 4),
            "build_seconds_last": status["build_seconds"], "builds": status["builds"],
            "wait_for_build_and_predict_s_median": round(median(waits), 3),
            "rows": [{k: (round(v, 4) if isinstance(v, float) else v) for k, v in r.items()}
                     for r in rows],
        })
        OUT.mkdir(parents=True, exist_ok=True)
        (OUT / f"label-{'-'.join(c.name for c in corpus.clips)[:60]}.json").write_text(json.dumps(result, indent=1) + "\n")
        print(json.dumps({k: v for k, v in result.items() if k != "rows"}))
        return 0
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
