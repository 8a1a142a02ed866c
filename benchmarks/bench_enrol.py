"""``facecast enrol`` end to end: GRID s1, one 3-second clip, the other talkers, another synthetic talker.

Each case runs the command (``facecast enrol ... --json``, one thread) and prints its
JSON with, where ground truth exists, two references on the *same* held-out frames:

* ``corpus_build``: ``facecast build`` of the corpus's own landmarks of the same
  training frames, projected with the corpus landmarks of the held-out frames;
  ``corpus_build_equal_t`` the same with ``--count`` the enrolled model's t;
* ``enrolled_on_corpus_landmarks``: the enrolled model projected with the corpus
  landmarks instead of the tracked ones (so tracking and model are told apart);
* ``held_out_nme``: the tracked landmarks of the held-out frames against the corpus's
  (GRID: dlib's, themselves 1-2 px off; synthetic: exact), or against the detector's
  where there is no ground truth (the other talkers).

Cases (``--cases``, default all):

* ``grid``: the first ``--clips`` (20) clips named in labelled-50.txt, in that order,
  labelled with their corpus landmarks on 50 frames spread over the training part
  (the frames ``--auto`` would try), ``--segments mam --compact``;
* ``grid50``: the 50 clips of labelled-50.txt with exactly its 50 labelled frames
  (those in the held-out tail dropped);
* ``one_clip``: one GRID clip (bbaf2n), with ``--auto`` and with 20 corpus labels;
* ``other``: each clip of ../shared/data/other-talkers with ``--auto`` and with ``--auto
  --detect sample``; the detector's landmarks of every frame stand for corpus landmarks
  (GRID s1's are dlib's too);
* ``synthetic``: another synthetic talker (tests/test_enrol.py ``write_other_talker``:
  another geometry, size, position and texture), 8 clips of 75 frames at 240x200,
  labelled with its exact landmarks on 50 frames; and with ``--auto``.

    python benchmarks/bench_enrol.py [--cases grid one_clip other synthetic] [--clips 20]

JSON to stdout and out/bench/enrol/enrol.json (the cases not run keep their last rows).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import CORPUS, OUT, ROOT, median, need_corpus

OTHER = CORPUS.parent / "other-talkers"
BENCH = OUT / "enrol"
CASES = ("grid", "grid50", "one_clip", "other", "synthetic")


def run_enrol(videos, output: Path, *options, may_fail: bool = False) -> dict:
    """``facecast enrol VIDEOS -o OUTPUT OPTIONS --json`` in a fresh process; with ``may_fail``
    an error is returned as ``{"error": its line}``."""
    output.parent.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "facecast", "enrol", *map(str, videos), "-o", str(output),
           *map(str, options), "--json", "-q"]
    done = subprocess.run(cmd, check=False, capture_output=True, text=True)
    if done.returncode and may_fail:
        return {"error": done.stderr.strip().splitlines()[-1]}
    if done.returncode:
        sys.exit(f"{' '.join(cmd)}: {done.stderr.strip()}")
    return json.loads(done.stdout)


def recordings_of(videos, work: Path):
    from facecast.enrol.enrol_inputs import (
        count_recordings,
        find_videos,
        split_recordings,
    )

    return split_recordings(count_recordings(find_videos(videos), work, progress=False))


def labels_from(truth, frames, folder: Path) -> Path:
    """A labels folder of ``truth[clip][frame]`` for each (clip, frame) of ``frames``."""
    from facecast.enrol.labels import write_labels

    write_labels(folder, {(c, i): truth[c][i] for c, i in frames})
    return folder


def compare(result: dict, truth, recordings, folder: Path) -> dict:
    """The references on the same held-out frames (module doc)."""
    import numpy as np
    from facecast.corpus.reader import open_corpus
    from facecast.enrol.enrol_inputs import write_corpus
    from facecast.enrol.pipeline import split_rows
    from facecast.evaluation.reconstruct import reconstruct
    from facecast.model.build import build_model
    from facecast.model.modelio import load_model
    from facecast.track.evaluate import nme

    write_corpus(folder / "train", [r for r in recordings if r.train],
                 lambda r: split_rows(truth[r.name], r, False))
    write_corpus(folder / "held-out", [r for r in recordings if r.held_out],
                 lambda r: split_rows(truth[r.name], r, True))
    held = open_corpus(folder / "held-out")
    train = open_corpus(folder / "train")
    built, _ = build_model(train, progress=False)
    ref = reconstruct(built, held, progress=False)
    # at the enrolled model's number of parameters, which is often far fewer
    equal, _ = build_model(train, count=result["t_combined"], progress=False)
    ref_equal = reconstruct(equal, held, progress=False)
    enrolled = reconstruct(load_model(result["model"]), held, progress=False)
    work = Path(result["work"])
    errors = [nme(t, g) for rec in recordings if rec.held_out
              for t, g in zip(np.load(work / "tracked" / f"{rec.name}.npy")[rec.train:],
                              np.asarray(truth[rec.name])[rec.train:])
              if np.isfinite(t).all() and np.isfinite(g).all()]
    return {"corpus_build": {"psnr_db": ref["psnr_db"], "mouth_psnr_db": ref["mouth_psnr_db"],
                             "eyes_psnr_db": ref["eyes_psnr_db"], "frames": ref["frames"],
                             "t_combined": built.t_combined},
            "corpus_build_equal_t": {"psnr_db": ref_equal["psnr_db"],
                                     "mouth_psnr_db": ref_equal["mouth_psnr_db"],
                                     "eyes_psnr_db": ref_equal["eyes_psnr_db"],
                                     "t_combined": equal.t_combined},
            "enrolled_on_corpus_landmarks": {"psnr_db": enrolled["psnr_db"],
                                             "mouth_psnr_db": enrolled["mouth_psnr_db"],
                                             "eyes_psnr_db": enrolled["eyes_psnr_db"]},
            "held_out_nme": round(float(np.mean(errors)), 4) if errors else None,
            "held_out_minus_build_db": round(result["held_out_psnr_db"] - ref["psnr_db"], 3)}


def corpus_truth(names):
    from facecast.corpus.reader import open_corpus, read_landmarks

    corpus = open_corpus(CORPUS)
    return {n: read_landmarks(corpus.clip(n)) for n in names}


def grid_case(clips: int | None, name: str) -> dict:
    """GRID s1 with corpus landmarks as labels (module doc: ``grid``, ``grid50``)."""
    from facecast.corpus.reader import read_labelled_list
    from facecast.enrol.pipeline import sample_frames

    listed = read_labelled_list(CORPUS / "labelled-50.txt")
    names = list(dict.fromkeys(c for c, _ in listed))[:clips]
    videos = [next((CORPUS / "video").glob(f"{n}.*")) for n in names]
    folder = BENCH / name
    recs = recordings_of(videos, folder / "talker.work")
    truth = corpus_truth(names)
    frames = listed if clips is None else sample_frames(recs, 50)
    labels = labels_from(truth, frames, folder / "labels")
    extra = ("--segments", "mam", "--compact") if clips is not None else ()
    result = run_enrol(videos, folder / "talker.fcm", "--labels", labels, *extra)
    return {"enrol": result, **compare(result, truth, recs, folder / "reference")}


def one_clip_case() -> dict:
    from facecast.enrol.pipeline import sample_frames

    video = CORPUS / "video" / "bbaf2n.mpg"
    truth = corpus_truth(["bbaf2n"])
    out = {}
    for how in ("auto", "labels"):
        folder = BENCH / f"one_clip_{how}"
        recs = recordings_of([video], folder / "talker.work")
        options = ("--auto",) if how == "auto" else \
            ("--labels", labels_from(truth, sample_frames(recs, 20), folder / "labels"))
        result = run_enrol([video], folder / "talker.fcm", *options)
        out[how] = {"enrol": result, **compare(result, truth, recs, folder / "reference")}
    return out


def other_case() -> dict:
    """Each other talker with --auto (the detector on every training frame) and with
    --auto --detect sample (on 100 frames, the tracker's points training the model); the
    references from the detector's landmarks of every frame, which stand for the corpus
    landmarks GRID s1 has (dlib's too)."""
    from facecast.enrol.detect import detect_clip

    rows = []
    for video in sorted(OTHER.glob("*.mpg")):
        detected, _ = detect_clip(video)       # every frame: the talker's "corpus landmarks"
        row = {"clip": video.stem}
        for how, options in (("all", ()), ("sample", ("--detect", "sample"))):
            folder = BENCH / "other" / (video.stem if how == "all" else f"{video.stem}-sample")
            result = run_enrol([video], folder / "talker.fcm", "--auto", *options)
            recs = recordings_of([video], folder / "talker.work")
            row[how] = {"enrol": result,
                        **compare(result, {video.stem: detected}, recs, folder / "reference")}
        rows.append(row)
    keys = ("held_out_psnr_db", "held_out_mouth_psnr_db", "held_out_eyes_psnr_db", "seconds")
    summary = {}
    for how in ("all", "sample"):
        summary[how] = {k: median([r[how]["enrol"][k] for r in rows]) for k in keys}
        summary[how]["held_out_nme_vs_detector"] = median([r[how]["held_out_nme"] for r in rows])
        summary[how]["psnr_on_detector_landmarks_db"] = median(
            [r[how]["enrolled_on_corpus_landmarks"]["psnr_db"] for r in rows])
        summary[how]["lost_frames"] = sum(r[how]["enrol"]["lost_frames"] for r in rows)
    return {"clips": rows, "median": summary}


def synthetic_case() -> dict:
    sys.path.insert(0, str(ROOT / "tests"))
    from facecast.enrol.pipeline import sample_frames
    from test_enrol import write_other_talker

    folder = BENCH / "synthetic"
    truth = write_other_talker(folder / "videos", n_clips=8, n_frames=75, size=(240, 200))
    videos = [folder / "videos" / f"{n}.mp4" for n in truth]
    out = {}
    for how in ("labels", "auto"):
        sub = folder / how
        recs = recordings_of(videos, sub / "talker.work")
        options = ("--auto",) if how == "auto" else \
            ("--labels", labels_from(truth, sample_frames(recs, 50), sub / "labels"))
        # the detector may not take the drawn face for one: then its error line is the result
        result = run_enrol(videos, sub / "talker.fcm", *options, may_fail=how == "auto")
        out[how] = {"enrol": result,
                    **({} if "error" in result else compare(result, truth, recs, sub / "reference"))}
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cases", nargs="+", choices=CASES, default=list(CASES))
    p.add_argument("--clips", type=int, default=20, help="GRID clips of the grid case (default 20)")
    args = p.parse_args()
    need_corpus()
    report = {}
    for case in args.cases:
        if case == "grid":
            report[case] = grid_case(args.clips, "grid")
        elif case == "grid50":
            report[case] = grid_case(None, "grid50")
        elif case == "one_clip":
            report[case] = one_clip_case()
        elif case == "other":
            report[case] = other_case()
        else:
            report[case] = synthetic_case()
        print(f"{case}: done", file=sys.stderr)
    BENCH.mkdir(parents=True, exist_ok=True)
    # the cases not run this time keep their last rows
    path = BENCH / "enrol.json"
    kept = json.loads(path.read_text()) if path.is_file() else {}
    path.write_text(json.dumps(kept | report, indent=1) + "\n")
    print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
