"""Issue 14's enrolment figures on 100 GRID clips: video alone against the corpus landmarks.

Everything is a ``facecast`` command in a fresh process (one BLAS thread), timed by
wall clock and by the process's own CPU time and peak resident memory (``os.wait4``:
the rusage of that child and everything it waited for). In one run:

* ``landmarks``: ``facecast landmarks`` on the videos of the first ``--clips`` (100)
  clips in name order: frames/s by wall clock and by CPU time, and the points' nme
  against the corpus's landmarks (outer-eye-corner distance; GRID's landmarks are
  dlib's, so this is agreement);
* ``auto``: ``facecast enrol VIDEOS --auto``, VIDEOS a folder of links to those
  videos only (no landmarks anywhere near them): wall time, CPU time, peak memory;
* ``auto_sample``: the same with ``--detect sample`` (the detector on 100 frames only,
  the model trained on the tracker's points: ``--auto`` before the detector ran on
  every training frame);
* ``labels``: ``facecast enrol VIDEOS --labels L``, ``L`` a labels folder
  (``enrol.labels.write_labels``) of the corpus landmarks of the labelled-50.txt frames
  that lie in those clips (the paper's way: its hand labels stand in for these);
* ``build``: ``facecast build`` of a corpus of links to the same clips' videos and
  corpus landmarks (``corpus_all``), and of its first 90 % of clips (``corpus_train``:
  the frames enrol trains on, its last 10 % of the timeline being held out);
* ``eval``: ``facecast eval reconstruct MODEL HELD --json`` for every model, ``HELD``
  a corpus of links to the next ``--clips`` clips (101-200) with their corpus
  landmarks: the same frames, the same landmarks for every model;
* ``equal_t``: the number of modes told apart from the landmarks: ``corpus_all`` again
  with ``--count`` the ``--auto`` model's t (an enrolled model keeps far fewer modes at
  the same 95 %), and each enrolled model's own training corpus (``WORK/train``, the
  tracked landmarks) built with ``--count`` the corpus model's t; evaluated the same way;
* ``track``: ``facecast eval track MODEL HELD --clips 20 --json`` for the enrolled models
  and ``corpus_all``: the first 20 held-out clips followed from the detector, as the
  model is used, PSNR with the tracked landmarks beside the corpus landmarks'.

    python benchmarks/bench_enrol_grid.py [--clips 100] [--steps landmarks auto labels build eval]
        [--models auto corpus_all ...]     # the models eval, equal_t and track measure

Each step's JSON is kept in out/bench/enrol_grid/<step>.json; ``--steps`` runs some
again and the report is assembled from all that exist (so ``eval`` alone re-measures the
models already built). The report: stdout and out/bench/enrol_grid/report.json.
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

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

sys.path.insert(0, str(Path(__file__).resolve().parent))
import numpy as np
from _common import CORPUS, OUT, need_corpus

BENCH = OUT / "enrol_grid"
STEPS = ("landmarks", "auto", "auto_sample", "labels", "build", "eval", "equal_t", "track")
ENROLMENTS = {"auto": ["--auto"], "auto_sample": ["--auto", "--detect", "sample"]}
TRACK_CLIPS = 20             # held-out clips the "track" step follows from the detector
EYE_CORNERS = (36, 45)
TARGET_AUTO_DB = 0.5         # the targets: enrolled within this of the corpus model
TARGET_LABELS_DB = 0.7


# --------------------------------------------------------------------------- running


def run(cmd: list[str], log: Path) -> dict:
    """``facecast CMD`` in a fresh process: its JSON (if it printed one), wall and CPU
    seconds and peak RSS (MB) of the process tree it waited for. Stops on failure."""
    full = [sys.executable, "-m", "facecast", *map(str, cmd)]
    log.parent.mkdir(parents=True, exist_ok=True)
    load_before = [round(x, 2) for x in os.getloadavg()]
    with open(log, "w") as err:
        start = time.perf_counter()
        proc = subprocess.Popen(full, stdout=subprocess.PIPE, stderr=err, text=True)
        out = proc.stdout.read()
        _, status, usage = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - start
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode:
        sys.exit(f"{' '.join(full)}: exit {proc.returncode}; see {log}:\n"
                 + "\n".join(log.read_text().splitlines()[-5:]))
    result = json.loads(out) if out.strip().startswith("{") else {}
    return {"json": result, "wall_s": round(wall, 1),
            "cpu_s": round(usage.ru_utime + usage.ru_stime, 1),
            "peak_rss_mb": round(usage.ru_maxrss / 1024, 1),   # Linux: kilobytes
            "load_avg_before": load_before}


def fresh(path: Path) -> Path:
    """``path`` removed if it exists (a timed run must not resume an earlier one)."""
    if path.is_dir():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()
    return path


def save(step: str, result: dict) -> dict:
    BENCH.mkdir(parents=True, exist_ok=True)
    result["load_avg_after"] = [round(x, 2) for x in os.getloadavg()]
    (BENCH / f"{step}.json").write_text(json.dumps(result, indent=1) + "\n")
    print(f"{step}: done in {result.get('seconds', '?')} s", file=sys.stderr)
    return result


# --------------------------------------------------------------------------- inputs


def clip_names(n: int) -> tuple[list[str], list[str]]:
    """The first ``n`` clips in name order and the next ``n``."""
    names = sorted(p.stem for p in (CORPUS / "video").iterdir())
    if len(names) < 2 * n:
        sys.exit(f"{CORPUS}: {len(names)} clips, {2 * n} needed")
    return names[:n], names[n:2 * n]


def video_of(name: str) -> Path:
    return next((CORPUS / "video").glob(f"{name}.*"))


def link_corpus(folder: Path, names: list[str], landmarks: bool = True) -> Path:
    """A folder of links: ``video/`` (and ``landmarks/``) of ``names`` only."""
    fresh(folder)
    (folder / "video").mkdir(parents=True)
    if landmarks:
        (folder / "landmarks").mkdir()
    for name in names:
        video = video_of(name)
        (folder / "video" / video.name).symlink_to(video)
        if landmarks:
            (folder / "landmarks" / f"{name}.npy").symlink_to(CORPUS / "landmarks" / f"{name}.npy")
    return folder


def labels_folder(folder: Path, names: list[str]) -> dict:
    """The labelled-50.txt frames that lie in ``names`` as a labels folder of their
    corpus landmarks; how many were listed, kept, and dropped for having no face."""
    from facecast.corpus.reader import read_labelled_list
    from facecast.enrol.labels import write_labels

    listed = read_labelled_list(CORPUS / "labelled-50.txt")
    wanted = set(names)
    labels, no_face = {}, []
    for clip, frame in listed:
        if clip not in wanted:
            continue
        points = np.load(CORPUS / "landmarks" / f"{clip}.npy")[frame]
        if np.isfinite(points).all():
            labels[(clip, frame)] = points
        else:
            no_face.append([clip, frame])
    write_labels(fresh(folder), labels)
    return {"listed": len(listed), "in_clips": len(labels) + len(no_face),
            "written": len(labels), "no_face": no_face}


def prepare(n: int) -> dict:
    train, held = clip_names(n)
    inputs = BENCH / "inputs"
    link_corpus(inputs / "videos", train, landmarks=False)
    # enrol takes the folder's video files; a folder with video/ would be a corpus
    # folder, so give it the video/ subfolder itself
    link_corpus(inputs / "train", train)
    link_corpus(inputs / "held", held)
    labels = labels_folder(inputs / "labels50", train)
    return {"train_clips": [train[0], train[-1], len(train)],
            "held_clips": [held[0], held[-1], len(held)], "labels50": labels}


# --------------------------------------------------------------------------- steps


def nme_rows(points: np.ndarray, truth: np.ndarray) -> np.ndarray:
    iod = np.linalg.norm(truth[:, EYE_CORNERS[0]] - truth[:, EYE_CORNERS[1]], axis=1)
    return np.linalg.norm(points - truth, axis=2).mean(axis=1) / iod


def step_landmarks(names: list[str]) -> dict:
    out = fresh(BENCH / "landmarks")
    done = run(["landmarks", BENCH / "inputs" / "videos" / "video", "-o", out, "--json", "-q"],
               BENCH / "logs" / "landmarks.log")
    errors = []
    for name in names:
        found = np.load(out / "landmarks" / f"{name}.npy")
        truth = np.load(CORPUS / "landmarks" / f"{name}.npy")
        errors.append(nme_rows(found, truth))
    errors = np.concatenate(errors)
    frames = done["json"].get("frames") or len(errors)
    return {**done, "frames": frames,
            "fps_wall": round(frames / done["wall_s"], 1), "fps_cpu": round(frames / done["cpu_s"], 1),
            "nme_median": round(float(np.nanmedian(errors)), 5),
            "nme_p90": round(float(np.nanpercentile(errors, 90)), 5),
            "nme_mean": round(float(np.nanmean(errors)), 5),
            "frames_compared": int(np.isfinite(errors).sum()),
            "seconds": done["wall_s"]}


def step_enrol(how: str) -> dict:
    folder = fresh(BENCH / how)
    options = ENROLMENTS.get(how) or ["--labels", BENCH / "inputs" / "labels50"]
    done = run(["enrol", BENCH / "inputs" / "videos" / "video", "-o", folder / "talker.fcm",
                *options, "--json", "-q"], BENCH / "logs" / f"{how}.log")
    return {**done, "seconds": done["wall_s"]}


def step_build(n: int) -> dict:
    folder = fresh(BENCH / "build")
    folder.mkdir(parents=True)
    out = {}
    for name, clips in (("corpus_all", n), ("corpus_train", n - -(-n * 10 // 100))):
        path = folder / f"{name}.fcm"
        done = run(["build", BENCH / "inputs" / "train", "-o", path, "--clips", clips, "-q"],
                   BENCH / "logs" / f"build_{name}.log")
        info = run(["info", path, "--json"], BENCH / "logs" / f"info_{name}.log")["json"]
        out[name] = {**done, "clips": clips, "model": str(path),
                     "t_combined": info.get("t_combined"), "n_train": info.get("n_train")}
    out["seconds"] = sum(v["wall_s"] for v in out.values())
    return out


def models() -> dict[str, Path]:
    return {"auto": BENCH / "auto" / "talker.fcm",
            "auto_sample": BENCH / "auto_sample" / "talker.fcm",
            "labels": BENCH / "labels" / "talker.fcm",
            "corpus_all": BENCH / "build" / "corpus_all.fcm",
            "corpus_train": BENCH / "build" / "corpus_train.fcm"}


def step_eval(names) -> dict:
    """eval reconstruct of ``names`` (all models if None), kept beside the earlier rows."""
    out = {k: v for k, v in (load("eval") or {}).items() if isinstance(v, dict)}
    for name, path in models().items():
        if names is not None and name not in names:
            continue
        if not path.is_file():
            print(f"eval: {path} missing, skipped", file=sys.stderr)
            continue
        out[name] = eval_row(path, name)
    out["seconds"] = sum(v["wall_s"] for k, v in out.items() if names is None or k in names)
    return out


def eval_row(path: Path, name: str) -> dict:
    done = run(["eval", "reconstruct", path, BENCH / "inputs" / "held", "--json", "-q"],
               BENCH / "logs" / f"eval_{name}.log")
    keep = ("frames", "clips", "frames_skipped", "psnr_db", "mouth_psnr_db", "eyes_psnr_db",
            "t_combined", "model_id")
    return {k: done["json"].get(k) for k in keep} | {"wall_s": done["wall_s"]}


def step_equal_t() -> dict:
    """The modes told apart from the landmarks (module doc)."""
    out = {}
    t_auto = load("auto")["json"]["t_combined"]
    t_corpus = load("build")["corpus_all"]["t_combined"]
    builds = [(f"corpus_all_t{t_auto}", BENCH / "inputs" / "train", t_auto)]
    builds += [(f"{how}_train_t{t_corpus}", BENCH / how / "talker.work" / "train", t_corpus)
               for how in ("auto", "labels")]
    for name, corpus, t in builds:
        path = BENCH / "build" / f"{name}.fcm"
        built = run(["build", corpus, "-o", path, "--count", t, "-q"],
                    BENCH / "logs" / f"build_{name}.log")
        out[name] = eval_row(path, name) | {"build_wall_s": built["wall_s"],
                                            "build_peak_rss_mb": built["peak_rss_mb"]}
    out["seconds"] = sum(v["wall_s"] + v["build_wall_s"] for v in out.values())
    return out


def step_track(names) -> dict:
    out = {k: v for k, v in (load("track") or {}).items() if isinstance(v, dict)}
    for name in names or ("auto", "auto_sample", "labels", "corpus_all"):
        done = run(["eval", "track", models()[name], BENCH / "inputs" / "held", "--clips",
                    TRACK_CLIPS, "--json", "-q"], BENCH / "logs" / f"track_{name}.log")
        out[name] = done["json"] | {"wall_s": done["wall_s"]}
    out["seconds"] = sum(v["wall_s"] for v in out.values())
    return out


# --------------------------------------------------------------------------- report


def load(step: str) -> dict | None:
    path = BENCH / f"{step}.json"
    return json.loads(path.read_text()) if path.is_file() else None


def report(setup: dict) -> dict:
    steps = {s: load(s) for s in STEPS}
    ev = dict(steps["eval"] or {})
    for name, row in (steps["equal_t"] or {}).items():
        if isinstance(row, dict):
            ev[name] = row
    rep: dict = {"setup": setup, "load_avg_now": [round(x, 2) for x in os.getloadavg()]}
    if "corpus_all" in ev:
        base = ev["corpus_all"]["psnr_db"]
        rows = {}
        for name, r in ev.items():
            if isinstance(r, dict):
                rows[name] = {"face_db": r["psnr_db"], "mouth_db": r["mouth_psnr_db"],
                              "eyes_db": r["eyes_psnr_db"], "t": r["t_combined"],
                              "frames": r["frames"], "minus_corpus_all_db": round(r["psnr_db"] - base, 3)}
        for how, target in (("auto", TARGET_AUTO_DB), ("auto_sample", TARGET_AUTO_DB),
                            ("labels", TARGET_LABELS_DB)):
            if how in rows:
                rows[how]["target_db"] = -target
                rows[how]["met"] = rows[how]["minus_corpus_all_db"] >= -target
        rep["held_out_clips_101_200"] = rows
    for how in ("auto", "auto_sample", "labels"):
        s = steps[how]
        if s:
            j = s["json"]
            rep[f"enrol_{how}"] = {
                "wall_s": s["wall_s"], "cpu_s": s["cpu_s"], "peak_rss_mb": s["peak_rss_mb"],
                "load_avg": [s["load_avg_before"], s["load_avg_after"]],
                **{k: j.get(k) for k in ("frames", "frames_used", "lost_frames", "held_out_frames",
                                         "labels_given", "labelled_frames", "detector_frames",
                                         "detected_training_frames",
                                         "t_combined", "model_bytes", "held_out_psnr_db",
                                         "held_out_mouth_psnr_db", "held_out_eyes_psnr_db",
                                         "step_seconds")}}
    if steps["landmarks"]:
        s = steps["landmarks"]
        rep["landmarks"] = {k: s[k] for k in ("frames", "wall_s", "cpu_s", "fps_wall", "fps_cpu",
                                             "peak_rss_mb", "nme_median", "nme_p90", "nme_mean",
                                             "frames_compared", "load_avg_before", "load_avg_after")}
    if steps["track"]:
        keep = ("frames", "nme", "nme_p95", "lost_frames", "psnr_db", "psnr_landmarks_db", "mouth_psnr_db",
                "mouth_psnr_landmarks_db", "fps")
        rep["tracked_first_20_held_out_clips"] = {
            k: {f: v.get(f) for f in keep} for k, v in steps["track"].items() if isinstance(v, dict)}
    if steps["build"]:
        rep["build"] = {k: {f: v[f] for f in ("wall_s", "cpu_s", "peak_rss_mb", "t_combined",
                                               "n_train", "clips")}
                        for k, v in steps["build"].items() if isinstance(v, dict)}
    return rep


def main() -> int:
    global BENCH
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--clips", type=int, default=100, help="training clips (and held-out clips)")
    p.add_argument("--steps", nargs="*", choices=STEPS, default=list(STEPS),
                   help="steps to run (again); the report uses every step's saved JSON")
    p.add_argument("--models", nargs="*", choices=("auto", "auto_sample", "labels", "corpus_all",
                                                    "corpus_train"), default=None,
                   help="the models eval and track measure (default all); rows of others kept")
    p.add_argument("--out", type=Path, default=BENCH, help=f"folder of the run (default {BENCH})")
    args = p.parse_args()
    BENCH = args.out.resolve()
    need_corpus()
    setup = prepare(args.clips)
    train, _ = clip_names(args.clips)
    for step in args.steps:
        if step == "landmarks":
            save(step, step_landmarks(train))
        elif step in ("auto", "auto_sample", "labels"):
            save(step, step_enrol(step))
        elif step == "build":
            save(step, step_build(args.clips))
        elif step == "eval":
            save(step, step_eval(args.models))
        elif step == "equal_t":
            save(step, step_equal_t())
        else:
            save(step, step_track(args.models))
    rep = report(setup)
    (BENCH / "report.json").write_text(json.dumps(rep, indent=1) + "\n")
    print(json.dumps(rep, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
