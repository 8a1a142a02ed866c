"""The ``facecast label`` command (enrolment; see enrol/).

* ``label VIDEO|DIR ... --port P [-o LABELS] [--frames N]``: the labelling page on
  127.0.0.1: the 68 iBUG points on frames chosen to span the recording, predicted by a
  model of the frames done so far; done frames saved to LABELS as ``labelled.txt`` and
  ``.pts`` files (``facecast enrol --labels`` and ``facecast bootstrap --labels`` read it).
"""

from __future__ import annotations

from facecast.cli.args import number_in


def cmd_label(args) -> int:
    from facecast.enrol.label import open_session, serve

    labelling = open_session(args.inputs, args.output, max_frames=args.frames,
                             progress=not args.quiet)
    serve(labelling, args.port)
    return 0


def add_commands(sub) -> None:
    """Adds ``facecast label`` to the subcommands ``sub``."""
    from facecast.enrol.label_frames import MAX_FRAMES, MAX_FRAMES_LIMIT

    p = sub.add_parser("label", help="label frames of a recording by hand on a web page "
                                     "(127.0.0.1), each predicted from the frames done so far")
    p.add_argument("inputs", nargs="+", metavar="VIDEO|DIR",
                   help="video files, folders of them, or corpus folders (their video/)")
    p.add_argument("--port", type=number_in(0, 65535, "a port number (0: any free)", kind=int),
                   required=True, help="TCP port on 127.0.0.1 (0: any free)")
    p.add_argument("-o", "--output", default="labels",
                   help="labels folder: labelled.txt, pts/, and the page's session.json "
                        "(default labels/); run again with the same folder to resume")
    p.add_argument("--frames", type=number_in(1, MAX_FRAMES_LIMIT, "a number of frames", kind=int),
                   default=MAX_FRAMES,
                   help=f"frames to choose from the videos (default {MAX_FRAMES}); a new "
                        "session only")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_label)


def add_eval(esub) -> None:
    """No ``facecast eval`` subcommand of its own."""
