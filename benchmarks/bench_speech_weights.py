"""Unit-selection weights, chosen on the inventory's own clips (never on held-out ones).

Cross-validation over the inventory's clips: each clip is synthesised (from its own
timings) out of an inventory of the clips in the other folds, so every inventory clip
is validated once, 100 sentences for GRID's 100. `--folds five`: clip j in fold
j mod 5. `--folds first-word`: one fold per first word of the sentence (GRID's
command: "bin", "lay" in the by-name inventory), so each fold's sentences start with
a word its inventory has never seen, as the by-name held-out "place" and "set"
sentences do. Prints one JSON line per setting (corr / dtw on c and on the speech
components, pooled over the folds; paired per-sentence differences from the
defaults) and a summary; writes out/bench/speech_weights-<folds>.json.

    python benchmarks/bench_speech_weights.py [--model M] [--inventory I] [--folds five|first-word]

Defaults: the mouth speech model and its inventory (README, "Synthesis"):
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
from facecast.model.modelio import load_model  # noqa: E402
from facecast.corpus.reader import Corpus, open_corpus  # noqa: E402
from facecast.speech.inventory import load_inventory, subset  # noqa: E402
from facecast.speech.synth import UnitIndex, Weights  # noqa: E402
from facecast.speech.synth_eval import _Scores, recorded_base, speech_basis, trajectories  # noqa: E402
from facecast.speech.textgrid import read_phones  # noqa: E402
from facecast.speech.tracks import corpus_tracks  # noqa: E402


def fold_of(inv, scheme: str) -> list:
    """A fold label per inventory clip."""
    if scheme == "five":
        return [j % 5 for j in range(len(inv.clips))]
    first = []
    for j in range(len(inv.clips)):
        words = [str(w) for w in inv.word[inv.clip == j] if str(w) not in ("", "sil")]
        first.append(words[0] if words else "")
    return first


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
    ap.add_argument("--folds", choices=["five", "first-word"], default="five")
    args = ap.parse_args()
    model = load_model(args.model)
    inv = load_inventory(args.inventory)
    corpus = open_corpus(args.corpus)
    tracks = corpus_tracks(model, Corpus(corpus.root, tuple(corpus.clip(n) for n in inv.clips)),
                           ROOT / "out/speech/cache", progress=False)
    labels = fold_of(inv, args.folds)
    folds = []
    for f in sorted(set(labels)):
        index = UnitIndex.of(subset(inv, [j for j, g in enumerate(labels) if g != f]))
        folds.append((index, speech_basis(index), [str(inv.clips[j]) for j, g in enumerate(labels) if g == f]))
    _, default = run(folds, tracks, inv.meta["align"], Weights())
    rows = []
    grid = itertools.product([0.5, 1.0, 2.0], [0.5, 1.0, 2.0], [0.1, 0.3, 1.0], [0.0, 1.0])
    for ctx, dur, join, expected in grid:
        w = Weights(same_class=0.6 * ctx, other=ctx, duration=dur, join=join, expected=expected)
        r, per = run(folds, tracks, inv.meta["align"], w)
        row = {"context": ctx, "duration": dur, "join": join, "expected": expected,
               **{f"{m}_{k}": r[m][k] for m in r for k in ("corr", "corr_speech", "dtw", "dtw_speech")},
               "synthesis_minus_default_corr": paired(per["corr"], default["corr"]),
               "synthesis_minus_default_dtw": paired(per["dtw"], default["dtw"])}
        rows.append(row)
        print(json.dumps(row), flush=True)
    best = max(rows, key=lambda r: r["synthesis_corr"])
    summary = {"folds": args.folds, "n_folds": len(folds), "validation_clips": len(inv.clips),
               "defaults": Weights().__dict__, "default_corr": round(float(default["corr"].mean()), 4),
               "default_dtw": round(float(default["dtw"].mean()), 2), "best_by_corr": best}
    print(json.dumps(summary))
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / f"speech_weights-{args.folds}.json").write_text(json.dumps({"rows": rows, **summary}, indent=1))


if __name__ == "__main__":
    main()
