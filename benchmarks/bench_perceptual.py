"""The objective observer on GRID s1: the figures of benchmarks/perceptual_notes.md.

Builds (once) the model of the first 100 clips with 217 combined parameters, sub-models
at 99%, into out/perceptual/m100-t217.fcm; then runs ``facecast perceptual objective``
on held-out clips for the paper's t = 1, 2, 3, 6, 14, 67, 217 and the codec at 1, 2
and 4 kbit/s, and prints one JSON object (variance share per t, timings, the matched
levels). ``--docs`` copies the figure to docs/perceptual-objective.png.

    OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 python benchmarks/bench_perceptual.py --docs
"""

from __future__ import annotations

import argparse
import csv
import json
import shutil
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import CORPUS, ROOT, need_corpus  # noqa: E402

LOW, HIGH = ["t1", "t2", "t3"], ["t6", "t14", "t67", "t217"]   # the paper's 28-56% and 70-95%
TESTS = ["t1", "t2", "t3", "t6", "t14", "t67", "t217", "kbps1", "kbps2", "kbps4"]


def grouping(rows: list[dict]) -> dict:
    """Per degradation and measure: the paper's two groups' mean levels, the largest step
    between neighbouring t, and the spread within the 70-95% group relative to the gap."""
    out = {}
    for d in dict.fromkeys(r["degradation"] for r in rows):
        for m in dict.fromkeys(r["measure"] for r in rows):
            lv = {r["test"]: float(r["mean"]) for r in rows if r["degradation"] == d and r["measure"] == m}
            ts = LOW + HIGH
            steps = {f"{a}-{b}": lv[a] - lv[b] for a, b in zip(ts, ts[1:])}
            low, high = sum(lv[t] for t in LOW) / 3, sum(lv[t] for t in HIGH) / 4
            out[f"{d}/{m}"] = {"low": round(low, 3), "high": round(high, 3),
                               "largest_step": max(steps, key=steps.get),
                               "step_t3_t6": round(steps["t3-t6"], 3),
                               "high_spread_over_gap": round((lv["t6"] - lv["t217"]) / (low - high), 3),
                               "t67_minus_t217": round(lv["t67"] - lv["t217"], 3)}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--corpus", type=Path, default=CORPUS)
    ap.add_argument("--model", type=Path, default=ROOT / "out" / "perceptual" / "m100-t217.fcm")
    ap.add_argument("--out", type=Path, default=ROOT / "out" / "bench" / "perceptual")
    ap.add_argument("--clips", type=int, default=20)
    ap.add_argument("--levels", type=int, default=41)
    ap.add_argument("--docs", action="store_true", help="copy the PNG to docs/")
    ap.add_argument("--replot", action="store_true",
                    help="only redraw the PNG from the CSV of an earlier run")
    args = ap.parse_args()
    if args.replot:
        from facecast.perceptual.objective import replot
        png = replot(args.out)
        if args.docs:
            shutil.copy(png, ROOT / "docs" / "perceptual-objective.png")
        with open(args.out / "objective.csv") as f:
            summary = {"png": str(png), "grouping": grouping(list(csv.DictReader(f)))}
        (args.out / "grouping.json").write_text(json.dumps(summary, indent=1))
        print(json.dumps(summary))
        return

    from facecast.model.build import build_model
    from facecast.model.modelio import load_model, save_model
    from facecast.corpus.reader import open_corpus
    from facecast.perceptual.movies import variance_share
    from facecast.perceptual.objective import run_objective

    corpus_root = need_corpus(args.corpus)
    result: dict = {}
    if not args.model.exists():
        start = time.perf_counter()
        model, _ = build_model(open_corpus(corpus_root, clips=100), count=217, sub_variance=0.99,
                               pca_method="gram")
        args.model.parent.mkdir(parents=True, exist_ok=True)
        save_model(model, args.model)
        result["build_seconds"] = round(time.perf_counter() - start, 1)
    model = load_model(args.model)
    result["variance_share"] = {t: round(variance_share(model, t), 4)
                                for t in (1, 2, 3, 6, 14, 49, 67, 217) if t <= model.t_combined}
    start = time.perf_counter()
    summary = run_objective(model, open_corpus(corpus_root), args.out, tests=TESTS,
                            n_clips=args.clips, n_levels=args.levels)
    result["objective_seconds"] = round(time.perf_counter() - start, 1)
    result.update({k: summary[k] for k in ("clips", "ladder_worst_step_back", "movies", "png")})
    with open(args.out / "objective.csv") as f:
        rows = list(csv.DictReader(f))
    result["matched"] = {f"{r['degradation']}/{r['measure']}/{r['test']}":
                         [round(float(r["mean"]), 3), round(2 * float(r["se"] or 0), 3), int(r["beyond"])]
                         for r in rows}
    result["grouping"] = grouping(rows)
    if args.docs:
        shutil.copy(args.out / "objective.png", ROOT / "docs" / "perceptual-objective.png")
    (args.out / "bench.json").write_text(json.dumps(result, indent=1))
    print(json.dumps(result))


if __name__ == "__main__":
    main()
