"""The MAM's validation path: the steps from the paper's MAM to the shipped one, on validation clips.

Models of the first 80 GRID s1 clips (``out/bench/segments/val/``, built once), each
measured through the real codec at 2 kbit/s on the first 12 clips they were not built
from (clips 81-92: inside the 100-clip models' training set, never their held-out
clips), against a whole-face model of the same clips with t + 54 modes. The variants
are ``mam`` parameters, so every row is the stock build and ``eval segments --codec``:

    paper      closed_mouth=0 mouth_importance=1   mouth and eyes (design paper 5.2.1)
    closed     own_mouth=0 mouth_importance=1      + the closed mouth's lips
    important  own_mouth=0                         + mouth importance 2
    shipped    (defaults)                          + the mouth owned by its segments

Prints one JSON object (and writes out/bench/segments-validation.json). About 12
minutes on a quiet 2-core machine.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import CORPUS, OUT, need_corpus  # noqa: E402

VARIANTS = {
    "paper": ["closed_mouth=0", "mouth_importance=1"],
    "closed": ["own_mouth=0", "mouth_importance=1"],
    "important": ["own_mouth=0"],
    "shipped": [],
}
VAL = OUT / "segments" / "val"


def build(path: Path, corpus: Path, clips: int, *args) -> None:
    if not path.exists():
        subprocess.run([sys.executable, "-m", "facecast", "build", str(corpus), "-o", str(path),
                        "--clips", str(clips), "-q", *args], check=True)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--corpus", type=Path, default=CORPUS)
    p.add_argument("--train-clips", type=int, default=80)
    p.add_argument("--clips", type=int, default=12, help="validation clips measured")
    p.add_argument("--kbps", type=float, default=2.0)
    p.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    args = p.parse_args()
    need_corpus(args.corpus)
    from facecast.model.modelio import load_model
    from facecast.corpus.reader import open_corpus
    from facecast.evaluation.segments import eval_segments_codec, summary_rows

    VAL.mkdir(parents=True, exist_ok=True)
    corpus = open_corpus(args.corpus)
    whole = None
    result = {"train_clips": args.train_clips, "clips": args.clips, "kbps": args.kbps, "rows": {}}
    for name in args.variants:
        path = VAL / f"mam-{name}-{args.train_clips}.fcm"
        params = [a for kv in VARIANTS[name] for a in ("--segment-param", kv)]
        build(path, args.corpus, args.train_clips, "--segments", "mam", *params)
        mam = load_model(path)
        if whole is None:     # the first variant's t + 54 (the paper MAM's segment modes)
            n = mam.t_combined + 54
            wpath = VAL / f"whole-{args.train_clips}-{n}.fcm"
            build(wpath, args.corpus, args.train_clips, "--count", str(n))
            whole = load_model(wpath)
        start = time.perf_counter()
        r = eval_segments_codec(mam, corpus, whole, (args.kbps,), args.clips, progress=False)
        row = summary_rows(r)[0]
        result["rows"][name] = {"params": VARIANTS[name], "t_combined": mam.t_combined,
                                "segments": [s.name for s in mam.segments],
                                "seconds": round(time.perf_counter() - start, 1),
                                **{k: v for k, v in row.items() if k != "comparison"},
                                "kbps_whole": r["results"][f"whole@{args.kbps:g}"]["kbps"],
                                "kbps_mam": r["results"][f"mam@{args.kbps:g}"]["kbps"]}
        print(json.dumps({name: result["rows"][name]}), file=sys.stderr, flush=True)
    result["whole_model"] = whole.model_id if whole is not None else None
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "segments-validation.json").write_text(json.dumps(result, indent=1))
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
