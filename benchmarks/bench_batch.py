"""``facecast batch encode`` of the shared clips: one worker against a 2-worker LocalCluster.

Runs ``facecast batch encode MODEL CORPUS -o DIR --kbps R --scheduler local:N --json`` for
each N asked (each into a fresh folder, each in its own child process, timed), then checks
that every stream is byte-identical across the runs and, for ``--verify`` clips, to what
``facecast encode MODEL CORPUS --clip CLIP`` writes alone.

    python benchmarks/bench_batch.py --model out/bench/scale/build-100x1-memory.fcm \\
        [--clips 200] [--kbps 2] [--workers 1 2] [--verify 10] [--in-process]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

from _common import CORPUS, OUT, need_corpus

BATCH = OUT / "batch"


def batch(model: str, corpus: Path, folder: Path, kbps: str, clips: int,
          scheduler: str | None) -> dict:
    shutil.rmtree(folder, ignore_errors=True)
    cmd = [sys.executable, "-m", "facecast", "batch", "encode", model, str(corpus), "-o",
           str(folder), "--kbps", kbps, "--clips", str(clips), "--json", "-q"]
    if scheduler:
        cmd += ["--scheduler", scheduler]
    start = time.perf_counter()
    done = subprocess.run(cmd, capture_output=True, text=True, check=False)
    seconds = time.perf_counter() - start
    if done.returncode != 0:
        sys.exit(f"bench_batch: {' '.join(cmd)} failed:\n{done.stderr[-3000:]}")
    summary = json.loads(done.stdout)
    return {"scheduler": scheduler or "in-process", "seconds": round(seconds, 1),
            "batch_seconds": summary["seconds"], "workers": summary["workers"],
            "done": summary["done"], "failed": summary["failed"],
            "load_average": [round(x, 1) for x in os.getloadavg()]}


def streams(folder: Path) -> dict[str, bytes]:
    return {p.stem: p.read_bytes() for p in sorted(folder.glob("*.fcs"))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", required=True)
    ap.add_argument("--corpus", default=str(CORPUS))
    ap.add_argument("--clips", type=int, default=200)
    ap.add_argument("--kbps", default="2")
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--in-process", action="store_true", help="also run without a scheduler")
    ap.add_argument("--verify", type=int, default=10,
                    help="clips checked against a lone facecast encode (0: none)")
    args = ap.parse_args()
    corpus = need_corpus(Path(args.corpus))
    BATCH.mkdir(parents=True, exist_ok=True)
    runs, folders = [], []
    specs = ([None] if args.in_process else []) + [f"local:{n}" for n in args.workers]
    for spec in specs:
        folder = BATCH / f"streams-{(spec or 'inprocess').replace(':', '')}"
        runs.append(batch(args.model, corpus, folder, args.kbps, args.clips, spec))
        folders.append(folder)
        print(json.dumps(runs[-1]), flush=True)
    first = streams(folders[0])
    same = all(streams(f) == first for f in folders[1:])
    verified = []
    for name in sorted(first)[:: max(1, len(first) // max(args.verify, 1))][:args.verify]:
        out = BATCH / f"single-{name}.fcs"
        subprocess.run([sys.executable, "-m", "facecast", "encode", args.model, str(corpus),
                        "--clip", name, "-o", str(out), "--kbps", args.kbps],
                       check=True, capture_output=True)
        verified.append(out.read_bytes() == first[name])
        out.unlink()
    by = {r["scheduler"]: r for r in runs}
    result = {"benchmark": "batch_encode", "clips": len(first), "kbps": float(args.kbps),
              "runs": runs, "streams_identical_across_runs": same,
              "verified_against_single_encode": f"{sum(verified)}/{len(verified)}"}
    if "local:1" in by and "local:2" in by:
        result["speedup_2_over_1"] = round(by["local:1"]["batch_seconds"] / by["local:2"]["batch_seconds"], 2)
    manifest = json.loads((folders[-1] / "manifest.json").read_text())
    psnr = sorted(e["psnr_db"] for e in manifest["clips"].values() if e["status"] == "done")
    kbps = sorted(e["kbps"] for e in manifest["clips"].values() if e["status"] == "done")
    result.update(psnr_db_median=psnr[len(psnr) // 2], kbps_median=kbps[len(kbps) // 2])
    (BATCH / "bench-batch.json").write_text(json.dumps(result, indent=1))
    print(json.dumps(result))


if __name__ == "__main__":
    main()
