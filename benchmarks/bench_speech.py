"""The synthesis figures in one run: align GRID, check the bilabials, build the speech model
and the inventory, synthesise the held-out sentences, and write the side-by-side video.

    python benchmarks/bench_speech.py [--corpus DIR] [--split by-name|interleaved]
                                      [--model M] [--skip-align]

Steps (each the same code as its CLI command):
1. `facecast align CORPUS -o out/speech/align` (all 200 clips: the HMMs are trained on
   the audio of the whole corpus, which needs no video; the inventory still sees only
   the model's training clips) and the bilabial check, HMM against the even split.
2. Unless --model is given (or it exists already), the speech model:
   `facecast build CORPUS -o out/bench/speech/mouth-centred-<split>.fcm --points mouth
   --centre-clips` on the split's training clips.
3. `facecast inventory MODEL CORPUS --align out/speech/align -o out/speech/inventory-<split>.npz`
   from the model's training clips.
4. `facecast eval synth MODEL INVENTORY CORPUS --json --video out/speech/side-by-side-<split>.mp4`
   on the other clips.

Splits of GRID's 200 clips: `by-name` trains on the first 100 in name order and holds
out the rest. GRID's names begin with the sentence's command word, so this holds out
whole commands: the inventory has only "bin" and "lay" sentences, the held-out ones are
"place" (54) and "set" (42) and 4 "lay". `interleaved` trains on every other clip
(0, 2, 4, ...) and holds out the others: held-out sentences of the same grammar.
Prints one JSON object and writes it to out/bench/speech-<split>.json, with the time of
each step (the machine is shared: times are upper bounds).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from _common import CORPUS, OUT, ROOT, need_corpus  # noqa: E402
from facecast.model.build import build_model  # noqa: E402
from facecast.model.modelio import load_model, save_model  # noqa: E402
from facecast.model.pointsets import point_set  # noqa: E402
from facecast.corpus.reader import Corpus, open_corpus  # noqa: E402
from facecast.speech.align import align_corpus  # noqa: E402
from facecast.speech.inventory import build_inventory, save_inventory  # noqa: E402
from facecast.speech.lipcheck import bilabial_shares  # noqa: E402
from facecast.speech.synth_eval import eval_synth, side_by_side  # noqa: E402


def training_clips(corpus: Corpus, split: str) -> Corpus:
    clips = corpus.clips[:len(corpus.clips) // 2] if split == "by-name" else corpus.clips[0::2]
    return Corpus(corpus.root, tuple(clips))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--corpus", default=str(CORPUS))
    ap.add_argument("--split", choices=["by-name", "interleaved"], default="by-name")
    ap.add_argument("--model", default=None,
                    help="default: out/bench/speech/mouth-centred-<split>.fcm, built if absent")
    ap.add_argument("--skip-align", action="store_true", help="reuse out/speech/align")
    ap.add_argument("--video-clips", type=int, default=4)
    args = ap.parse_args()
    corpus = open_corpus(need_corpus(Path(args.corpus)))
    speech = ROOT / "out" / "speech"
    align_dir, cache = speech / "align", speech / "cache"
    inv_path = speech / f"inventory-{args.split}.npz"
    video = speech / f"side-by-side-{args.split}.mp4"
    result: dict = {"split": args.split, "seconds": {}}
    t = time.perf_counter()
    if not args.skip_align:
        result["align"] = align_corpus(corpus, align_dir, cache=cache, progress=True)
    result["bilabial"] = bilabial_shares(corpus, align_dir)
    result["seconds"]["align"] = round(time.perf_counter() - t, 1)
    model_path = args.model or str(OUT / "speech" / f"mouth-centred-{args.split}.fcm")
    if not Path(model_path).exists():
        t = time.perf_counter()
        built, _report = build_model(training_clips(corpus, args.split), points=point_set("mouth"),
                                     centre=True, progress=True)
        (OUT / "speech").mkdir(parents=True, exist_ok=True)
        save_model(built, model_path)
        result["seconds"]["build"] = round(time.perf_counter() - t, 1)
    model = load_model(model_path)
    result["model"] = {"path": model_path, "model_id": model.model_id, "t": model.t_combined,
                       "points": len(model.meta.get("points") or []) or "all",
                       "centred_clips": bool(model.meta.get("centred_clips"))}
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
    (OUT / f"speech-{args.split}.json").write_text(json.dumps(result, indent=1))
    print(json.dumps(result))


if __name__ == "__main__":
    main()
