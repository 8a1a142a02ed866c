"""Issue 7's figures in one run: align GRID, check the bilabials, build the inventory,
synthesise the held-out sentences, and write the side-by-side video.

    python benchmarks/bench_speech.py [--corpus DIR] [--model M] [--skip-align]

Steps (each the same code as its CLI command):
1. `facecast align CORPUS -o out/speech/align` (all 200 clips: the HMMs are trained on
   the audio of the whole corpus, which needs no video; the inventory still sees only
   the model's training clips) and the bilabial check, HMM against the even split.
2. `facecast inventory MODEL CORPUS --align out/speech/align -o out/speech/inventory.npz`
   from the model's 100 training clips.
3. `facecast eval synth MODEL out/speech/inventory.npz CORPUS --json --video
   out/speech/side-by-side.mp4` on the other 100 clips.
Prints one JSON object and writes it to out/bench/speech.json, with the time of each step
(the machine is shared: times are upper bounds).
"""

from __future__ import annotations

import argparse
import json
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from _common import CORPUS, OUT, ROOT, need_corpus  # noqa: E402
from facecast.codec.modelio import load_model  # noqa: E402
from facecast.corpus import Corpus, open_corpus  # noqa: E402
from facecast.speech.align import align_corpus  # noqa: E402
from facecast.speech.inventory import build_inventory, save_inventory  # noqa: E402
from facecast.speech.lipcheck import bilabial_shares  # noqa: E402
from facecast.speech.synth_eval import eval_synth, side_by_side  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--corpus", default=str(CORPUS))
    ap.add_argument("--model", default=str(ROOT / "out/bench/build-100-mean.fcm"))
    ap.add_argument("--skip-align", action="store_true", help="reuse out/speech/align")
    ap.add_argument("--video-clips", type=int, default=4)
    args = ap.parse_args()
    corpus = open_corpus(need_corpus(__import__("pathlib").Path(args.corpus)))
    speech = ROOT / "out" / "speech"
    align_dir, inv_path, video = speech / "align", speech / "inventory.npz", speech / "side-by-side.mp4"
    cache = speech / "cache"
    result: dict = {"seconds": {}}
    t = time.perf_counter()
    if not args.skip_align:
        result["align"] = align_corpus(corpus, align_dir, cache=cache, progress=True)
    result["bilabial"] = bilabial_shares(corpus, align_dir)
    result["seconds"]["align"] = round(time.perf_counter() - t, 1)
    model = load_model(args.model)
    trained = set(model.meta["clips"])
    t = time.perf_counter()
    inv = build_inventory(model, Corpus(corpus.root, tuple(c for c in corpus.clips if c.name in trained)),
                          align_dir, cache=cache, progress=True)
    save_inventory(inv, inv_path)
    result["seconds"]["inventory"] = round(time.perf_counter() - t, 1)
    t = time.perf_counter()
    keep: dict = {}
    result["synth"] = eval_synth(model, inv, corpus, align_dir, cache=cache, progress=True, keep=keep)
    result["seconds"]["eval_synth"] = round(time.perf_counter() - t, 1)
    result["video"] = side_by_side(model, corpus, keep, video, args.video_clips)
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "speech.json").write_text(json.dumps(result, indent=1))
    print(json.dumps(result))


if __name__ == "__main__":
    main()
