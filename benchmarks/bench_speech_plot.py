"""A picture of the synthesis: c0..c2 of held-out sentences, recorded against each method.

For the first held-out clips, plots the three components the issue's corr measures,
recorded (landmarks projected into the model) against the synthesis and each
baseline, with the aligned phones along the time axis. Defaults: the speech model and
inventory of `benchmarks/bench_speech.py --split SPLIT` (run that first). Writes
out/bench/speech_trajectories-<split>.png and prints JSON with the per-clip
correlations shown.

    python benchmarks/bench_speech_plot.py [--split interleaved|by-name] [--clips 2]
"""

from __future__ import annotations

import argparse
import json
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from _common import CORPUS, OUT, ROOT  # noqa: E402
from facecast.model.modelio import load_model  # noqa: E402
from facecast.corpus.reader import open_corpus  # noqa: E402
from facecast.speech.inventory import load_inventory  # noqa: E402
from facecast.speech.measures import pearson  # noqa: E402
from facecast.speech.synth import UnitIndex  # noqa: E402
from facecast.speech.synth_eval import held_out_clips, recorded_base, trajectories  # noqa: E402
from facecast.speech.textgrid import read_phones  # noqa: E402
from facecast.speech.tracks import corpus_tracks  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--split", choices=["interleaved", "by-name"], default="interleaved")
    ap.add_argument("--model", default=None, help="default: out/bench/speech/mouth-centred-<split>.fcm")
    ap.add_argument("--inventory", default=None, help="default: out/speech/inventory-<split>.npz")
    ap.add_argument("--corpus", default=str(CORPUS))
    ap.add_argument("--clips", type=int, default=2)
    args = ap.parse_args()
    model = load_model(args.model or ROOT / f"out/bench/speech/mouth-centred-{args.split}.fcm")
    inv = load_inventory(args.inventory or ROOT / f"out/speech/inventory-{args.split}.npz")
    corpus = held_out_clips(inv, open_corpus(args.corpus), args.clips)
    tracks = corpus_tracks(model, corpus, ROOT / "out/speech/cache", progress=False)
    index = UnitIndex.of(inv)
    n_rows = 3 * len(corpus.clips)
    fig, axes = plt.subplots(n_rows, 1, figsize=(11, 2.6 * n_rows), squeeze=False)
    report = {"split": args.split, "model_id": model.model_id, "clips": {}}
    for n, clip in enumerate(corpus.clips):
        targets = read_phones(ROOT / "out/speech/align" / f"{clip.name}.TextGrid")
        tr = tracks[clip.name]
        outs, _ = trajectories(index, targets, len(tr.c), recorded_base(index, tr.c, targets))
        t = np.arange(len(tr.c)) / inv.fps
        report["clips"][clip.name] = {}
        for k in range(3):
            ax = axes[3 * n + k, 0]
            ax.plot(t, tr.c[:, k], "k-", lw=2.2, label="recorded (landmarks projected)")
            for m, style in (("synthesis", "C3-"), ("hard_concatenation", "C0--"),
                             ("context_free", "C2:"), ("phone_mean", "C7-.")):
                ax.plot(t, outs[m][:, k], style, lw=1.3, label=m.replace("_", " "))
                report["clips"][clip.name][f"c{k}_{m}"] = round(pearson(outs[m][tr.valid, k],
                                                                       tr.c[tr.valid, k]), 3)
            for p in targets:
                ax.axvline(p.start, color="0.85", lw=0.6, zorder=0)
                ax.text(0.5 * (p.start + p.end), 1.0, p.label, transform=ax.get_xaxis_transform(),
                        ha="center", va="bottom", fontsize=7)
            ax.set_ylabel(f"c{k}")
            r = report["clips"][clip.name][f"c{k}_synthesis"]
            ax.set_title(f"held-out {clip.name} ({args.split} split): c{k}, synthesis r = {r}",
                         fontsize=9, pad=14)
            if n == 0 and k == 0:
                ax.legend(fontsize=7, loc="lower right", ncol=5)
    axes[-1, 0].set_xlabel("seconds")
    fig.tight_layout()
    OUT.mkdir(parents=True, exist_ok=True)
    path = OUT / f"speech_trajectories-{args.split}.png"
    fig.savefig(path, dpi=100)
    report["figure"] = str(path)
    print(json.dumps(report))


if __name__ == "__main__":
    main()
