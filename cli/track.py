"""The track commands of the facecast CLI: track, bootstrap, import-landmarks, eval track."""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from facecast.cli.args import emit, fraction, positive_int
from facecast.cli.batch import SCHEDULER_HELP, scheduler_client
from facecast.errors import CorpusError


def fitting_for(model, model_path, corpus, progress: bool):
    from facecast.track.aam import FittingModel
    from facecast.track.appearance import fitting_appearance

    appearance, source = fitting_appearance(model, model_path, corpus, progress=progress)
    if progress:
        print(f"fitting appearance: {source}", file=sys.stderr)
    return FittingModel(model, appearance=appearance)


@dataclass(frozen=True)
class TrackJob:
    """One video to track into one parameter file."""

    video: Path
    output: Path
    threshold: float
    start: np.ndarray | None = None     # landmarks of its first frame, instead of the detector
    progress: bool = False


def track_one(job: TrackJob, model, fitting) -> dict:
    """``facecast track`` of one video (here, or as a Dask task): its summary."""
    from facecast.track.video import track_video

    return track_video(model, fitting, job.video, job.output, threshold=job.threshold,
                       progress=job.progress, start=job.start)


def track_jobs(videos: list[str], output: str, threshold: float,
               start: np.ndarray | None, progress: bool) -> tuple[list[TrackJob], bool]:
    """(the jobs, whether OUTPUT is a folder): one video file to the parameter file OUTPUT,
    as ever; several videos, or a folder of them (a corpus folder's video/), each to
    OUTPUT/<clip>.npz."""
    from facecast.corpus.reader import list_videos

    if len(videos) == 1 and not Path(videos[0]).is_dir():
        return [TrackJob(Path(videos[0]), Path(output), threshold, start, progress)], False
    if start is not None:
        raise CorpusError("--start: gives the first frame of one video; it cannot be used "
                          "with several videos or a folder")
    found = list_videos(videos)
    folder = Path(output)
    if folder.exists() and not folder.is_dir():
        raise CorpusError(f"--output {folder}: not a folder; with several videos (or a folder) "
                          "OUTPUT is the folder of their parameter files")
    folder.mkdir(parents=True, exist_ok=True)
    # Resolved: a worker of a cluster may run in another folder.
    return [TrackJob(v.resolve(), (folder / f"{v.stem}.npz").resolve(), threshold)
            for v in found], True


def cmd_track(args) -> int:
    from facecast.model.engine import in_order
    from facecast.model.modelio import load_model
    from facecast.corpus.reader import open_corpus
    from facecast.progress import track

    model = load_model(args.model)
    corpus = open_corpus(args.corpus) if args.corpus else None
    fitting = fitting_for(model, args.model, corpus, not args.quiet)
    start = None
    if args.start is not None:
        from facecast.corpus.landmark_import import first_face

        start = first_face(args.start)
    with scheduler_client(args.scheduler) as client:
        jobs, many = track_jobs(args.video, args.output, args.threshold, start,
                                progress=not args.quiet and client is None)
        results = in_order(track_one, jobs, (model, fitting), client)
        if not many:
            emit(next(results), args.json)
            return 0
        clips = {job.video.stem: summary for job, summary in
                 zip(jobs, track(results, "tracking videos", total=len(jobs),
                                 enabled=not args.quiet))}
    emit({"output": str(args.output), "videos": len(clips),
          "frames": sum(c["frames"] for c in clips.values()),
          "lost_frames": sum(c["lost_frames"] for c in clips.values()), "clips": clips}, args.json)
    return 0


def cmd_bootstrap(args) -> int:
    from facecast.track.bootstrap import bootstrap

    summary = bootstrap(args.corpus, args.labels, args.output, work=args.work,
                        variance=args.variance, threshold=args.threshold,
                        build_clips=args.build_clips, progress=not args.quiet)
    emit(summary, args.json)
    return 0


def cmd_import_landmarks(args) -> int:
    from facecast.corpus.landmark_import import import_landmarks, save_landmarks

    landmarks = import_landmarks(args.source, frames=args.frames)
    save_landmarks(args.output, landmarks)
    print(f"{args.output}: {len(landmarks)} frames of {landmarks.shape[1]} points", file=sys.stderr)
    return 0


def cmd_eval_track(args) -> int:
    import cv2

    from facecast.model.modelio import load_model
    from facecast.corpus.reader import open_corpus
    from facecast.track.evaluate import evaluate_tracking, held_out_clips

    cv2.setNumThreads(1)          # fps is quoted for one thread, OpenCV's workers included
    model = load_model(args.model)
    corpus = open_corpus(args.corpus)
    fitting = fitting_for(model, args.model, corpus, not args.quiet)
    chosen = held_out_clips(model, corpus, held_out=not args.all, clips=args.clips)
    with scheduler_client(args.scheduler) as client:
        result = evaluate_tracking(model, fitting, chosen, threshold=args.threshold,
                                   progress=not args.quiet, client=client)
    emit(result, args.json)
    return 0


def _threshold(p) -> None:
    p.add_argument("--threshold", type=fraction, default=0.5,
                   help="fit quality below which a frame is lost and the detector restarts (default 0.5)")


def add_commands(subparsers) -> None:
    """Add this area's top-level commands to the CLI."""
    p = subparsers.add_parser("track", help="track a face through a video: pose, c, quality per frame")
    p.add_argument("model", help="model file (.fcm)")
    p.add_argument("video", nargs="+", metavar="VIDEO|DIR",
                   help="any video PyAV reads; or several, or a folder of them (a corpus "
                        "folder's video/), each tracked to OUTPUT/<clip>.npz")
    p.add_argument("-o", "--output", required=True,
                   help="parameter file to write (.npz); the folder of them for several videos")
    p.add_argument("--corpus", default=None,
                   help="the model's training corpus, for its fitting appearance "
                        "(checked against its clip hashes; default: MODEL.aam.npz, which build writes)")
    p.add_argument("--start", default=None,
                   help="landmarks for the first frame instead of the detector: a .npy (corpus "
                        "format), .pts or OpenFace .csv; its first frame with a face is used")
    _threshold(p)
    p.add_argument("--scheduler", default=None, metavar="local[:N]|ADDRESS",
                   help="each video a task: " + SCHEDULER_HELP)
    p.add_argument("--json", action="store_true", help="one JSON object")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_track)

    p = subparsers.add_parser("bootstrap", help="model of the labelled frames -> track the corpus -> full model")
    p.add_argument("corpus")
    p.add_argument("--labels", required=True, help="(clip, frame) list, the format of labelled-50.txt")
    p.add_argument("-o", "--output", required=True, help="the full model to write")
    p.add_argument("--work", default=None,
                   help="folder for the tracked corpus (default OUTPUT with suffix .work)")
    p.add_argument("--variance", type=fraction, default=0.95)
    p.add_argument("--build-clips", type=positive_int, default=None,
                   help="build the full model from the first N tracked clips only (the rest stay held out)")
    _threshold(p)
    p.add_argument("--json", action="store_true", help="one JSON object")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_bootstrap)

    p = subparsers.add_parser("import-landmarks",
                              help="iBUG .pts files or an OpenFace CSV -> landmarks .npy (corpus format)")
    p.add_argument("source", help="a .pts file, a folder of .pts files, or an OpenFace .csv")
    p.add_argument("-o", "--output", required=True, help=".npy to write: float32 (frames, 68, 2)")
    p.add_argument("--frames", type=positive_int, default=None,
                   help="pad with NaN rows (no face) to this many frames")
    p.set_defaults(func=cmd_import_landmarks)


def add_eval(eval_subparsers) -> None:
    """Add this area's `facecast eval ...` commands."""
    e = eval_subparsers.add_parser("track", help="track held-out clips from the detector; nme, fps, PSNR")
    e.add_argument("model")
    e.add_argument("corpus")
    e.add_argument("--json", action="store_true", help="one JSON object")
    e.add_argument("--clips", type=positive_int, default=None,
                   help="evaluate only the first N clips (after skipping the training clips)")
    e.add_argument("--all", action="store_true",
                   help="include the model's training clips (default: held out only)")
    _threshold(e)
    e.add_argument("--scheduler", default=None, metavar="local[:N]|ADDRESS",
                   help="each clip a task: " + SCHEDULER_HELP)
    e.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    e.set_defaults(func=cmd_eval_track)
