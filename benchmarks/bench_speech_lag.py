"""Is the synthesised lip motion early or late? Correlation of the lip component of c
(real against synthesised) at frame shifts -4..4 over the held-out sentences, for the
HMM alignment (out/speech/align, out/speech/inventory.npz) and the even split
(out/speech/align-even, out/speech/inventory-even.npz) when present.

    python benchmarks/bench_speech_lag.py
"""

from __future__ import annotations

import json
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from _common import CORPUS, ROOT  # noqa: E402
from facecast.model.modelio import load_model  # noqa: E402
from facecast.corpus.reader import open_corpus  # noqa: E402
from facecast.speech.inventory import load_inventory  # noqa: E402
from facecast.speech.measures import pearson  # noqa: E402
from facecast.speech.synth import UnitIndex, select_units, concatenate  # noqa: E402
from facecast.speech.synth_eval import held_out_clips, recorded_base  # noqa: E402
from facecast.speech.textgrid import read_phones  # noqa: E402
from facecast.speech.tracks import corpus_tracks  # noqa: E402

LIP = 3          # the lip component of the lead's model (bench_speech_plot.py finds it)


def main() -> None:
    model = load_model(ROOT / "out/bench/build-100-mean.fcm")
    corpus = open_corpus(CORPUS)
    out = {}
    for name, align, inv_path in (("hmm", "align", "inventory.npz"), ("even_split", "align-even", "inventory-even.npz")):
        path = ROOT / "out/speech" / inv_path
        if not path.is_file():
            continue
        inv = load_inventory(path)
        index = UnitIndex.of(inv)
        held = held_out_clips(inv, corpus)
        tracks = corpus_tracks(model, held, ROOT / "out/speech/cache", progress=False)
        lags = {k: [] for k in range(-4, 5)}
        for clip in held.clips:
            targets = read_phones(ROOT / "out/speech" / align / f"{clip.name}.TextGrid")
            tr = tracks[clip.name]
            base = recorded_base(index, tr.c, targets)
            syn = concatenate(index, select_units(index, targets).units, targets, len(tr.c), 1.0, base)
            real = tr.c[:, LIP]
            for k in lags:              # k > 0: the synthesis shifted k frames later
                a = syn[:len(real) - k, LIP] if k >= 0 else syn[-k:, LIP]
                b = real[k:] if k >= 0 else real[:len(real) + k]
                lags[k].append(pearson(a, b))
        out[name] = {str(k): round(float(np.mean(v)), 4) for k, v in lags.items()}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
