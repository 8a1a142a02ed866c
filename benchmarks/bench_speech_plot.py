"""A picture of the synthesis: the lip-opening component of c, real against synthesised.

For the first held-out clips, plots (1) the component of c that follows the lips
(c3 on the lead's model: the largest within-sentence correlation with the inner-lip
gap) and (2) the first component, real against each method, with the aligned phones
along the time axis. Writes out/bench/speech_trajectories.png and prints JSON with
the per-clip correlations shown.

    python benchmarks/bench_speech_plot.py [--clips 2]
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
from facecast.codec.modelio import load_model  # noqa: E402
from facecast.corpus import open_corpus, read_landmarks  # noqa: E402
from facecast.speech.inventory import load_inventory  # noqa: E402
from facecast.speech.lipcheck import lip_gap  # noqa: E402
from facecast.speech.measures import pearson  # noqa: E402
from facecast.speech.synth import UnitIndex  # noqa: E402
from facecast.speech.synth_eval import held_out_clips, recorded_base, trajectories  # noqa: E402
from facecast.speech.textgrid import read_phones  # noqa: E402
from facecast.speech.tracks import corpus_tracks  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", default=str(ROOT / "out/bench/build-100-mean.fcm"))
    ap.add_argument("--inventory", default=str(ROOT / "out/speech/inventory.npz"))
    ap.add_argument("--corpus", default=str(CORPUS))
    ap.add_argument("--clips", type=int, default=2)
    args = ap.parse_args()
    model, inv = load_model(args.model), load_inventory(args.inventory)
    corpus = held_out_clips(inv, open_corpus(args.corpus), args.clips)
    tracks = corpus_tracks(model, corpus, ROOT / "out/speech/cache", progress=False)
    index = UnitIndex.of(inv)
    # The lip component: the c component most correlated, within the inventory's sentences,
    # with the inner-lip gap.
    train = open_corpus(args.corpus)
    gaps, cs = [], []
    for j, name in enumerate(inv.clips[:30]):
        g = lip_gap(read_landmarks(train.clip(str(name))))
        c, _ = inv.clip_frames(j)
        ok = np.isfinite(g)[:len(c)]
        gaps.append(g[:len(c)][ok] - g[:len(c)][ok].mean())
        cs.append(c[ok] - c[ok].mean(axis=0))
    g, c = np.concatenate(gaps), np.concatenate(cs)
    lip = int(np.argmax([abs(pearson(g, c[:, k])) for k in range(c.shape[1])]))
    fig, axes = plt.subplots(2 * len(corpus.clips), 1, figsize=(11, 4.2 * len(corpus.clips)), squeeze=False)
    report = {"lip_component": lip, "clips": {}}
    for n, clip in enumerate(corpus.clips):
        targets = read_phones(ROOT / "out/speech/align" / f"{clip.name}.TextGrid")
        tr = tracks[clip.name]
        base = recorded_base(index, tr.c, targets)
        outs, _ = trajectories(index, targets, len(tr.c), base)
        t = np.arange(len(tr.c)) / inv.fps
        report["clips"][clip.name] = {}
        for row, k in enumerate((lip, 0)):
            ax = axes[2 * n + row, 0]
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
            ax.set_title(f"held-out {clip.name}: c{k} ({'the lip component' if k == lip else 'the first component'})",
                         fontsize=9, pad=14)
            if n == 0 and row == 0:
                ax.legend(fontsize=7, loc="lower right", ncol=5)
    axes[-1, 0].set_xlabel("seconds")
    fig.tight_layout()
    OUT.mkdir(parents=True, exist_ok=True)
    fig.savefig(OUT / "speech_trajectories.png", dpi=110)
    report["figure"] = str(OUT / "speech_trajectories.png")
    print(json.dumps(report))


if __name__ == "__main__":
    main()
