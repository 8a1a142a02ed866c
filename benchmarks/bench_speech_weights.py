"""Unit-selection weights, chosen on the inventory's own clips (never on held-out ones).

The inventory's clips are split by index: the first 80% build a validation
inventory, the last 20% are synthesised from their own timings and compared
(corr / dtw on c and on the speech components). Prints one JSON line per
setting and a summary; writes out/bench/speech_weights.json.

    python benchmarks/bench_speech_weights.py [--model M] [--inventory I]
"""

from __future__ import annotations

import argparse
import itertools
import json
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


from _common import CORPUS, OUT, ROOT  # noqa: E402
from facecast.codec.modelio import load_model  # noqa: E402
from facecast.corpus import open_corpus  # noqa: E402
from facecast.speech.inventory import load_inventory, resting_face, subset  # noqa: E402
from facecast.speech.synth import UnitIndex, Weights  # noqa: E402
from facecast.speech.synth_eval import _Scores, speech_basis, trajectories  # noqa: E402
from facecast.speech.textgrid import read_phones  # noqa: E402
from facecast.speech.tracks import corpus_tracks  # noqa: E402


def run(index, basis, clips, tracks, align, weights):
    scores = {}
    for name in clips:
        targets = read_phones(f"{align}/{name}.TextGrid")
        tr = tracks[name]
        rest = resting_face(tr.c, targets[0].label, targets[0].end, 25.0)
        outs, _ = trajectories(index, targets, len(tr.c), rest, weights)
        for m, c in outs.items():
            scores.setdefault(m, _Scores()).add(c, tr.c, basis, tr.valid)
    return {m: s.result() for m, s in scores.items()}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", default=str(ROOT / "out/bench/build-100-mean.fcm"))
    ap.add_argument("--inventory", default=str(ROOT / "out/speech/inv100.npz"))
    ap.add_argument("--corpus", default=str(CORPUS))
    args = ap.parse_args()
    model = load_model(args.model)
    inv = load_inventory(args.inventory)
    corpus = open_corpus(args.corpus)
    tracks = corpus_tracks(model, corpus, ROOT / "out/speech/cache", progress=False)
    n = len(inv.clips)
    split = int(0.8 * n)
    index = UnitIndex.of(subset(inv, range(split)))
    basis = speech_basis(index)
    val = inv.clips[split:].tolist()
    rows = []
    grid = itertools.product([0.3, 1.0, 3.0], [0.0, 0.5, 2.0], [0.0, 1.0, 4.0])
    for ctx, dur, join in grid:
        w = Weights(same_class=0.6 * ctx, other=ctx, duration=dur, join=join)
        r = run(index, basis, val, tracks, inv.meta["align"], w)
        row = {"context": ctx, "duration": dur, "join": join,
               **{f"{m}_{k}": r[m][k] for m in r for k in ("corr", "corr_speech", "dtw", "dtw_speech")}}
        rows.append(row)
        print(json.dumps(row), flush=True)
    best = max(rows, key=lambda r: r["synthesis_corr_speech"])
    summary = {"validation_clips": len(val), "inventory_clips": split, "best_by_corr_speech": best}
    print(json.dumps(summary))
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "speech_weights.json").write_text(json.dumps({"rows": rows, **summary}, indent=1))


if __name__ == "__main__":
    main()
