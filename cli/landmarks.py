"""The ``facecast landmarks`` command (enrolment; see enrol/detect.py)."""

from __future__ import annotations

import sys

from facecast.cli.args import emit, number_in


def cmd_landmarks(args) -> int:
    # The detector module imports dlib only when a Detector is made, so this command
    # (and `facecast --help`) loads without the extra and fails with one line.
    from facecast.enrol.detect import write_landmarks_corpus

    summary = write_landmarks_corpus(args.videos, args.output, copy=args.copy, face=args.face,
                                     progress=not args.quiet)
    for source in summary["no_face"]:
        print(f"{source}: no face found in any frame; left out of the corpus", file=sys.stderr)
    if args.json:
        emit(summary, True)
    else:
        print(f"{summary['output']}: {summary['clips']} clips ({summary['written']} written, "
              f"{summary['skipped']} already done), {summary['frames']} frames, a face in "
              f"{summary['detected']} ({100 * summary['detection_rate']:.1f}%)", file=sys.stderr)
    return 0


def add_commands(sub) -> None:
    """Adds ``facecast landmarks`` to the subcommands ``sub``."""
    p = sub.add_parser("landmarks", help="a corpus from videos alone: 68 landmarks per frame by "
                                         "dlib (the optional extra facecast[landmarks])")
    p.add_argument("videos", nargs="+", metavar="VIDEO|DIR",
                   help="video files, or folders whose video files (by suffix) are taken")
    p.add_argument("-o", "--output", required=True, metavar="CORPUS",
                   help="corpus folder to write (video/, landmarks/, detect/); clips already "
                        "done from the same video are skipped")
    p.add_argument("--copy", action="store_true",
                   help="copy the videos into CORPUS/video/ (default: symbolic links)")
    p.add_argument("--face", type=number_in(1, 100, "a face rank", kind=int), default=None,
                   metavar="N", help="when several faces are in view, follow the N-th largest "
                                     "(default 1, the largest)")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_landmarks)


def add_eval(esub) -> None:
    """No ``facecast eval`` subcommand of its own."""
