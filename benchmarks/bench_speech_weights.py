"""Unit-selection weights, chosen on the inventory's own clips (never on held-out ones).

Five-fold cross-validation over the inventory's clips: clip j is synthesised (from
its own timings) out of an inventory of the clips in the other folds (j mod 5), so
every inventory clip is validated once, 100 sentences for GRID's 100. Prints one
JSON line per setting (corr / dtw on c and on the speech components, pooled over
the folds; paired per-sentence differences from the defaults) and a summary;
writes out/bench/speech_weights.json.

    python benchmarks/bench_speech_weights.py [--model M] [--inventory I]

Defaults: the mouth speech model and its inventory (README, issue 7):
    facecast build CORPUS -o out/bench/speech/mouth-centred-by-name.fcm --clips 100 --points mouth --centre-clips
    facecast inventory out/bench/speech/mouth-centred-by-name.fcm CORPUS --align out/speech/align -o out/speech/inventory-by-name.npz
"""

from __future__ import annotations

import argparse
import itertools
import json
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402
from _common import CORPUS, OUT, ROOT  # noqa: E402
from facecast.codec.modelio import load_model  # noqa: E402
from facecast.corpus import Corpus, open_corpus  # noqa: E402
from facecast.speech.inventory import load_inventory, subset  # noqa: E402
from facecast.speech.synth import UnitIndex, Weights  # noqa: E402
from facecast.speech.synth_eval import _Scores, recorded_base, speech_basis, trajectories  # noqa: E402
from facecast.speech.textgrid import read_phones  # noqa: E402
from facecast.speech.tracks import corpus_tracks  # noqa: E402


FOLDS = 5


def run(folds, tracks, align, weights) -> tuple[dict, dict]:
    """Pooled results per method, and the synthesis's per-sentence (corr, dtw)."""
    scores: dict = {}
    for index, basis, clips in folds:
        for name in clips:
            targets = read_phones(f"{align}/{name}.TextGrid")
            tr = tracks[name]
            outs, _ = trajectories(index, targets, len(tr.c), recorded_base(index, tr.c, targets), weights)
            for m, c in outs.items():
                scores.setdefault(m, _Scores()).add(c, tr.c, basis, tr.valid)
    syn = scores["synthesis"]
    return {m: s.result() for m, s in scores.items()}, {"corr": np.array(syn.corr), "dtw": np.array(syn.dtw)}


def paired(a: np.ndarray, b: np.ndarray) -> list[float]:
    d = a - b
    return [round(float(d.mean()), 4), round(float(d.std(ddof=1) / np.sqrt(len(d))), 4)]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", default=str(ROOT / "out/bench/speech/mouth-centred-by-name.fcm"))
    ap.add_argument("--inventory", default=str(ROOT / "out/speech/inventory-by-name.npz"))
    ap.add_argument("--corpus", default=str(CORPUS))
    args = ap.parse_args()
    model = load_model(args.model)
    inv = load_inventory(args.inventory)
    corpus = open_corpus(args.corpus)
    tracks = corpus_tracks(model, Corpus(corpus.root, tuple(corpus.clip(n) for n in inv.clips)),
                           ROOT / "out/speech/cache", progress=False)
    folds = []
    for f in range(FOLDS):
        index = UnitIndex.of(subset(inv, [j for j in range(len(inv.clips)) if j % FOLDS != f]))
        folds.append((index, speech_basis(index), inv.clips[f::FOLDS].tolist()))
    _, default = run(folds, tracks, inv.meta["align"], Weights())
    rows = []
    grid = itertools.product([0.5, 1.0, 2.0], [0.5, 1.0, 2.0], [0.1, 0.3, 1.0])
    for ctx, dur, join in grid:
        w = Weights(same_class=0.6 * ctx, other=ctx, duration=dur, join=join)
        r, per = run(folds, tracks, inv.meta["align"], w)
        row = {"context": ctx, "duration": dur, "join": join,
               **{f"{m}_{k}": r[m][k] for m in r for k in ("corr", "corr_speech", "dtw", "dtw_speech")},
               "synthesis_minus_default_corr": paired(per["corr"], default["corr"]),
               "synthesis_minus_default_dtw": paired(per["dtw"], default["dtw"])}
        rows.append(row)
        print(json.dumps(row), flush=True)
    best = max(rows, key=lambda r: r["synthesis_corr"])
    summary = {"folds": FOLDS, "validation_clips": len(inv.clips), "defaults": Weights().__dict__,
               "best_by_corr": best}
    print(json.dumps(summary))
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "speech_weights.json").write_text(json.dumps({"rows": rows, **summary}, indent=1))


if __name__ == "__main__":
    main()
