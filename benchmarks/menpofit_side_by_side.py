"""facecast's tracker against menpofit 0.7.1 on the same clips, the same starts, one run.

Both sides: a model of the 50 labelled GRID frames, 10 held-out clips (the first
10 in name order that the model was not built from; 750 frames), the first
frame of each clip from OpenCV's Haar cascade with the same box-to-shape rule,
every later frame from the previous fit; one thread each (OMP/OpenBLAS = 1),
decoding excluded from the time. menpofit: HolisticAAM on gray pixels,
diagonal 150, scales (0.5, 1.0), n_shape [5, 15], n_appearance [30, 100],
15 iterations a frame, project-out and Wiberg inverse compositional. It runs in
its own venv (out/menpofit-venv, made here on first use: menpofit imports only
with numpy<2 and scipy<1.14), through benchmarks/menpofit_runner.py.

The sides alternate (facecast, menpofit PO, facecast, menpofit Wiberg) so a
change in the machine's load hits both; facecast's fps is the median of its runs.
Both wall-clock and CPU-time frames/s are reported (on a machine with more jobs
than cores, the wall clock includes waiting for a core).

    python benchmarks/menpofit_side_by_side.py [--clips 10] [--no-wiberg]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import venv
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import CORPUS, OUT, ROOT, median, need_corpus  # noqa: E402

VENV = ROOT / "out" / "menpofit-venv"
RUNNER = Path(__file__).resolve().parent / "menpofit_runner.py"
REQUIREMENTS = ["numpy<2", "scipy<1.14", "menpofit==0.7.1", "menpo", "opencv-python-headless", "av"]
ONE_THREAD = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def ensure_venv() -> Path:
    python = VENV / "bin" / "python"
    if not python.exists():
        print(f"making {VENV} (menpofit 0.7.1, numpy<2, scipy<1.14)", file=sys.stderr)
        venv.EnvBuilder(with_pip=True).create(VENV)
        subprocess.run([str(python), "-m", "pip", "install", "-q", *REQUIREMENTS], check=True)
    return python


def labelled_model(corpus: Path, labels: Path):
    from facecast.model.build import build_model
    from facecast.model.modelio import load_model, save_model
    from facecast.corpus.reader import open_corpus, read_labelled_list

    path = OUT / "track-l50.fcm"
    if not path.exists():
        model, _ = build_model(open_corpus(corpus), frames=read_labelled_list(labels), progress=False)
        save_model(model, path)
    return load_model(path), path


def run_facecast(model, path, corpus, clips: int) -> dict:
    from facecast.corpus.reader import open_corpus
    from facecast.track.aam import FittingModel
    from facecast.track.appearance import fitting_appearance
    from facecast.track.evaluate import evaluate_tracking, held_out_clips

    chosen = held_out_clips(model, open_corpus(corpus), clips=clips)
    appearance, _ = fitting_appearance(model, path, open_corpus(corpus))
    fitting = FittingModel(model, appearance=appearance)
    result = evaluate_tracking(model, fitting, chosen, progress=False, psnr=False)
    result["clip_names"] = [c.name for c in chosen.clips]
    return result


def run_menpofit(python: Path, corpus: Path, labels: Path, clip_names, algorithm: str) -> dict:
    env = dict(os.environ, **ONE_THREAD)
    done = subprocess.run([str(python), str(RUNNER), str(corpus), str(labels), "--clips", *clip_names,
                           "--algorithm", algorithm], env=env, capture_output=True, text=True)
    if done.returncode != 0:
        sys.exit(f"menpofit runner failed:\n{done.stderr[-3000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--corpus", type=Path, default=CORPUS)
    p.add_argument("--clips", type=int, default=10)
    p.add_argument("--no-wiberg", action="store_true", help="skip menpofit's (slow) Wiberg run")
    args = p.parse_args()
    for k, v in ONE_THREAD.items():
        os.environ.setdefault(k, v)
    corpus = need_corpus(args.corpus)
    import cv2

    cv2.setNumThreads(1)              # one core: no OpenCV worker threads either
    labels = corpus / "labelled-50.txt"
    python = ensure_venv()
    model, path = labelled_model(corpus, labels)

    facecast_runs = [run_facecast(model, path, corpus, args.clips)]
    names = facecast_runs[0]["clip_names"]
    po = run_menpofit(python, corpus, labels, names, "po")
    facecast_runs.append(run_facecast(model, path, corpus, args.clips))
    wiberg = None if args.no_wiberg else run_menpofit(python, corpus, labels, names, "wiberg")
    if wiberg is not None:
        facecast_runs.append(run_facecast(model, path, corpus, args.clips))
    fc = dict(facecast_runs[0])
    fc["fps_runs"] = [r["fps"] for r in facecast_runs]
    fc["fps"] = round(median(fc["fps_runs"]), 1)
    fc["cpu_fps_runs"] = [r["cpu_fps"] for r in facecast_runs]
    fc["cpu_fps"] = round(median(fc["cpu_fps_runs"]), 1)
    result = {
        "clips": len(names), "frames": fc["frames"], "clip_names": names,
        "facecast": {k: fc[k] for k in ("nme", "nme_p95", "lost_frames", "fps", "fps_runs",
                                        "cpu_fps", "cpu_fps_runs", "flagged_frames")},
        "menpofit_po": po, "menpofit_wiberg": wiberg,
        "speed_ratio_vs_po": round(fc["fps"] / po["fps"], 2),
        "speed_ratio_vs_wiberg": None if wiberg is None else round(fc["fps"] / wiberg["fps"], 2),
        # the same in CPU time: each side's work, without its waits for a core
        "cpu_speed_ratio_vs_po": round(fc["cpu_fps"] / po["cpu_fps"], 2),
        "cpu_speed_ratio_vs_wiberg": None if wiberg is None else round(fc["cpu_fps"] / wiberg["cpu_fps"], 2),
        "load_average": os.getloadavg(),
    }
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "track_side_by_side.json").write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
