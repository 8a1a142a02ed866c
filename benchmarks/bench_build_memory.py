"""Peak memory and time of ``facecast build`` against corpus length, in memory and out of core.

The corpus is the first N shared clips (default 100, ~7,500 frames) repeated R times: a
folder of symlinks ``rep<k>_<clip>`` (video, landmarks, alignment) under out/bench/scale,
so R = 10 is ~75,000 frames without copying a byte. Each build runs in its own child
under an address-space limit (``--limit``, default 8G: the shared machine must not be
pushed further), and its peak resident memory and CPU time come from ``os.wait4`` on
that child alone.

    python benchmarks/bench_build_memory.py --repeats 1 2 4 [--textures auto disk memory] \
        [--memory 4G] [--clips 100] [--passes 3] [--limit 8G] [--eval]

``--eval`` also scores each model of the un-repeated corpus on the held-out clips
(``facecast eval reconstruct MODEL CORPUS --held-out``): the out-of-core build against
the in-memory one. One JSON object per build on stdout, the list at the end.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

from _common import CORPUS, OUT, need_corpus

SCALE = OUT / "scale"


def repeated_corpus(corpus: Path, clips: int, repeats: int) -> Path:
    """A corpus of the first ``clips`` clips, ``repeats`` times, as symlinks (made once)."""
    root = SCALE / f"corpus-{clips}x{repeats}"
    names = sorted(p.stem for p in (corpus / "video").iterdir() if not p.name.startswith("."))[:clips]
    for sub in ("video", "landmarks", "align"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    for k in range(1, repeats + 1):
        for name in names:
            for sub in ("video", "landmarks", "align"):
                for src in (corpus / sub).glob(f"{name}.*"):
                    link = root / sub / f"rep{k:02d}_{src.name}"
                    if not link.is_symlink():
                        link.symlink_to(src.resolve())
    return root


def run_child(cmd: list[str], limit: int, env: dict) -> dict:
    """Measure ``cmd`` alone: a fresh helper process runs it, so RUSAGE_CHILDREN is its own."""
    helper = ("import json, resource, subprocess, sys, time\n"
              "limit, cmd = int(sys.argv[1]), sys.argv[2:]\n"
              "cap = lambda: resource.setrlimit(resource.RLIMIT_AS, (limit, limit))\n"
              "t = time.perf_counter()\n"
              "done = subprocess.run(cmd, preexec_fn=cap, capture_output=True, text=True)\n"
              "u = resource.getrusage(resource.RUSAGE_CHILDREN)\n"
              "print(json.dumps({'returncode': done.returncode, 'seconds': round(time.perf_counter() - t, 1),"
              " 'cpu_seconds': round(u.ru_utime + u.ru_stime, 1),"
              " 'peak_rss_gb': round(u.ru_maxrss / 1024 ** 2, 3), 'stdout': done.stdout[-2000:],"
              " 'stderr': done.stderr[-2000:]}))\n")
    done = subprocess.run([sys.executable, "-c", helper, str(limit), *cmd], capture_output=True,
                          text=True, env=env, check=True)
    return json.loads(done.stdout)


# The child that builds: ``facecast build`` with the out-of-core passes set (argv[1], or
# the default when empty), or, with a scheduler (argv[2]), the same build on a Dask
# cluster, reporting each worker's own peak memory as well.
BUILD = """
import json, resource, sys, time
from pathlib import Path
from facecast.model import outofcore
if sys.argv[1]:
    outofcore.PASSES = int(sys.argv[1])

def main():
    if not sys.argv[2]:
        from facecast.cli.main import main as facecast
        sys.exit(facecast(sys.argv[3:]))
    from facecast.cli.main import make_parser
    from facecast.corpus.reader import open_corpus
    from facecast.model.build import build_model
    from facecast.model.engine import dask_runner
    from facecast.model.modelio import save_model
    args = make_parser().parse_args(sys.argv[3:])
    with dask_runner(sys.argv[2], worker_memory=args.memory) as runner:
        runner.client.wait_for_workers(runner.workers)
        start = time.perf_counter()
        scratch = args.scratch or Path(args.output).parent
        model, _ = build_model(open_corpus(args.corpus, clips=args.clips), memory=args.memory,
                               runner=runner, scratch=scratch, progress=False)
        seconds = time.perf_counter() - start
        peaks = runner.client.run(lambda: resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
        workers = len(peaks)
    model_id = save_model(model, args.output)
    print(json.dumps({"build_seconds": round(seconds, 1), "workers": workers,
                      "worker_peak_rss_gb": sorted(round(v / 1024 ** 2, 3) for v in peaks.values()),
                      "client_peak_rss_gb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
                                                  / 1024 ** 2, 3), "model_id": model_id}))

if __name__ == "__main__":
    main()
"""


def size(text: str) -> int:
    units = {"K": 1 << 10, "M": 1 << 20, "G": 1 << 30}
    return int(float(text[:-1]) * units[text[-1].upper()]) if text[-1].upper() in units else int(text)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--corpus", default=str(CORPUS))
    ap.add_argument("--clips", type=int, default=100)
    ap.add_argument("--repeats", type=int, nargs="+", default=[1, 2, 4])
    ap.add_argument("--textures", nargs="+", default=["auto"], choices=["auto", "memory", "disk"])
    ap.add_argument("--memory", default="4G", help="the build's --memory")
    ap.add_argument("--limit", default="8G", help="address-space limit of each build")
    ap.add_argument("--threads", default="1",
                    help="BLAS threads of the build (default 1: the shared machine thrashes "
                         "with more)")
    ap.add_argument("--eval", action="store_true", help="held-out PSNR of the 1x models")
    ap.add_argument("--passes", type=int, nargs="+", default=[0],
                    help="out-of-core passes before the variance check (0: the default)")
    ap.add_argument("--scheduler", default="",
                    help="build on this Dask cluster (e.g. local:2) instead of in one process; "
                         "reports each worker's peak memory")
    args = ap.parse_args()
    corpus = need_corpus(Path(args.corpus))
    SCALE.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, OPENBLAS_NUM_THREADS=args.threads, OMP_NUM_THREADS=args.threads)
    results = []
    for repeats in args.repeats:
        root = repeated_corpus(corpus, args.clips, repeats) if repeats > 1 else corpus
        for textures, passes in [(t, p) for t in args.textures for p in args.passes]:
            tag = f"{textures}" + (f"-p{passes}" if passes else "") + \
                (f"-{args.scheduler.replace(':', '')}" if args.scheduler else "")
            model = SCALE / f"build-{args.clips}x{repeats}-{tag}.fcm"
            cmd = [sys.executable, "-c", BUILD, str(passes or ""), args.scheduler,
                   "build", str(root), "-o", str(model), "-q", "--memory", args.memory]
            if not args.scheduler:
                cmd += ["--textures", textures]
            if repeats == 1:
                cmd += ["--clips", str(args.clips)]
            r = run_child(cmd, size(args.limit), env)
            row = {"benchmark": "build_memory", "clips": args.clips, "repeats": repeats,
                   "textures": textures, "passes": passes or None, "scheduler": args.scheduler or None,
                   "memory": args.memory, "limit": args.limit, **r}
            if args.scheduler and r["returncode"] == 0:
                row.update(json.loads(r["stdout"].strip().splitlines()[-1]))
            row.pop("stdout", None)
            if r["returncode"] == 0:
                info = json.loads(subprocess.run(
                    [sys.executable, "-m", "facecast", "info", str(model), "--json"],
                    check=True, capture_output=True, text=True).stdout)
                row.update(n_train=info["n_train"], t_appearance=info["t_appearance"],
                           t_combined=info["t_combined"], model_id=info["model_id"],
                           seconds_per_frame=round(r["seconds"] / info["n_train"], 5),
                           cpu_seconds_per_frame=round(r["cpu_seconds"] / info["n_train"], 5))
                row["stderr"] = r["stderr"].strip().splitlines()[-1:] if r["stderr"] else []
                if args.eval and repeats == 1:
                    done = subprocess.run([sys.executable, "-m", "facecast", "eval", "reconstruct",
                                           str(model), str(corpus), "--held-out", "--json", "-q"],
                                          check=True, capture_output=True, text=True, env=env)
                    score = json.loads(done.stdout)
                    row.update({k: score[k] for k in score if k.endswith("psnr_db") or k == "frames"})
            print(json.dumps(row), flush=True)
            results.append(row)
    (SCALE / "build-memory.json").write_text(json.dumps(results, indent=1))
    print(json.dumps(results))


if __name__ == "__main__":
    main()
