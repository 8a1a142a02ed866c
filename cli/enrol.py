"""The ``facecast enrol`` command (enrolment; see enrol/pipeline.py)."""

from __future__ import annotations

import time

from facecast.cli.args import UsageError, emit, fraction, positive_int
from facecast.cli.batch import SCHEDULER_HELP, scheduler_client

# Here, not imported from enrol.pipeline: the parser is built for every command, and the
# pipeline's imports (the model, the tracker) are not needed to print --help.
DETECT_MODES = ("all", "sample")


def held_out_report(model_path, held_out_root, prefix: str = "", progress: bool = False,
                    client=None) -> dict:
    """``facecast eval reconstruct MODEL WORK/held-out``'s PSNRs as enrol's held-out fields:
    each held-out frame projected with its tracked landmarks, rendered back, compared."""
    from facecast.corpus.reader import open_corpus
    from facecast.evaluation.reconstruct import reconstruct
    from facecast.model.modelio import load_model

    result = reconstruct(load_model(model_path), open_corpus(held_out_root), progress=progress,
                         client=client)
    return {f"{prefix}held_out_psnr_db": result["psnr_db"],
            f"{prefix}held_out_mouth_psnr_db": result["mouth_psnr_db"],
            f"{prefix}held_out_eyes_psnr_db": result["eyes_psnr_db"],
            f"{prefix}held_out_scored": result["frames"]}


def run_enrol(args, detect_clip=None) -> dict:
    """``facecast enrol`` on parsed ``args``: the enrolment, then its held-out report."""
    from facecast.enrol.pipeline import enrol

    start = time.perf_counter()
    progress = not args.quiet
    with scheduler_client(args.scheduler) as client:
        done = enrol(args.videos, args.output, labels=args.labels, auto=args.auto, work=args.work,
                     segments=args.segments, compact=args.compact, variance=args.variance,
                     threshold=args.threshold, auto_frames=args.auto_frames,
                     detect=args.detect or "all", detect_clip=detect_clip, progress=progress, client=client)
        result = done.summary()
        if done.held_out_frames > done.held_out_lost:
            result.update(held_out_report(done.model, done.held_out, progress=progress,
                                          client=client))
            if done.segment_model is not None:
                result.update(held_out_report(done.segment_model, done.held_out, "segment_",
                                              progress, client))
    if done.held_out_frames <= done.held_out_lost:     # lost in every held-out frame: nothing to score
        result.update(held_out_psnr_db=None, held_out_mouth_psnr_db=None,
                      held_out_eyes_psnr_db=None, held_out_scored=0)
    result["seconds"] = round(time.perf_counter() - start, 1)
    return result


def cmd_enrol(args) -> int:
    if args.detect is not None and not args.auto:
        raise UsageError("enrol: --detect goes with --auto (it says where the detector runs), "
                         "not with --labels")
    emit(run_enrol(args), args.json)
    return 0


def add_commands(sub) -> None:
    """Adds ``facecast enrol`` to the subcommands ``sub``."""
    p = sub.add_parser("enrol", help="a new talker's videos -> landmarks -> bootstrap tracking -> "
                                     "the full model, with the last 10%% of the frames held out")
    p.add_argument("videos", nargs="+", metavar="VIDEO|DIR",
                   help="video files, or folders of them (in name order; a corpus folder's "
                        "video/), taken in the order given as one timeline")
    p.add_argument("-o", "--output", required=True, help="the full model to write (TALKER.fcm)")
    how = p.add_mutually_exclusive_group(required=True)
    how.add_argument("--auto", action="store_true",
                     help="landmarks from the detector (--detect; needs facecast[landmarks])")
    how.add_argument("--labels", default=None, metavar="FOLDER",
                     help="a labels folder (facecast label), or its labelled.txt")
    p.add_argument("--segments", default=None, metavar="NAME",
                   help="also build this segment model (mam), written as TALKER.NAME.fcm")
    p.add_argument("--compact", action="store_true",
                   help="also write the codec model of the full model, with a background plate, "
                        "as TALKER.fcm.codec.fcm (where serve TALKER.fcm looks for it)")
    p.add_argument("--work", default=None,
                   help="working folder, kept for resuming and inspection (default TALKER.work)")
    p.add_argument("--variance", type=fraction, default=0.95,
                   help="fraction of the variance every model keeps (default 0.95)")
    p.add_argument("--threshold", type=fraction, default=0.5,
                   help="fit quality below which a tracked frame is lost (default 0.5)")
    p.add_argument("--detect", choices=DETECT_MODES, default=None,
                   help="with --auto: the detector on every training frame, its points train "
                        "the model (all, the default), or on --auto-frames frames only, the "
                        "tracker's points train it (sample: a quarter of the time)")
    p.add_argument("--auto-frames", type=positive_int, default=None,
                   help="frames of the detector's that start the bootstrap (with --detect "
                        "sample: the frames it tries; default 100, enrol.pipeline.AUTO_FRAMES)")
    p.add_argument("--scheduler", default=None, metavar="local[:N]|ADDRESS",
                   help="track each recording as a task and build out of core on Dask "
                        "(the textures in --work): " + SCHEDULER_HELP)
    p.add_argument("--json", action="store_true", help="one JSON object")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress")
    p.set_defaults(func=cmd_enrol)


def add_eval(esub) -> None:
    """No ``facecast eval`` subcommand of its own."""
