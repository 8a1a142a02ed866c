"""The ``facecast`` command line."""

from __future__ import annotations

import argparse
import os
import sys
from dataclasses import replace
from pathlib import Path

from facecast.cli import batch, enrol, label, landmarks, net, perceptual, speech, track
from facecast.cli.args import emit, fraction, key_value, number_in, positive_int
from facecast.cli.batch import SCHEDULER_HELP, build_runner, memory_size, scheduler_client
from facecast.cli.codec import add_commands, add_eval_codec
from facecast.cli.segments import add_eval as add_eval_segments
from facecast.cli.evalnet import add_eval_net
from facecast.errors import FacecastError, ModelError

# Each area adds its own commands from its own module (tracking, network, speech,
# perceptual test), so that the CLI is not one long file.
AREAS = (landmarks, label, enrol, track, net, speech, perceptual, batch)


def cmd_build(args) -> int:
    from facecast.model.build import build_model
    from facecast.model.modelio import save_model
    from facecast.model.pointsets import point_set
    from facecast.corpus.reader import open_corpus

    params = {"enlarge": args.enlarge} if args.enlarge is not None else None
    points = point_set(args.points)
    corpus = open_corpus(args.corpus, clips=args.clips)
    frames = None
    if args.labels is not None:
        from facecast.corpus.reader import read_labelled_list
        frames = read_labelled_list(args.labels)
    # The textures on disk go beside the model unless told: a folder meant for big files,
    # and on a cluster the one the workers share with this machine.
    scratch = args.scratch if args.scratch is not None else Path(args.output).parent
    with build_runner(args.scheduler, args.memory) as runner:
        model, report = build_model(corpus, variance=args.variance, count=args.count,
                                    reference=args.reference, reference_params=params,
                                    sub_variance=args.sub_variance, pca_method=args.pca,
                                    progress=not args.quiet, frames=frames,
                                    segments=args.segments,
                                    segment_params=dict(args.segment_param or []),
                                    points=points, centre=args.centre_clips, memory=args.memory,
                                    textures=args.textures, runner=runner, scratch=scratch)
    model_id = save_model(model, args.output)
    _store_fitting_appearance(replace(model, model_id=model_id), args.output, corpus, args.quiet)
    segments = "".join(f", {s.name} {s.n_modes} modes ({s.n_open} open frames)"
                       for s in model.segments)
    print(f"{args.output}: model {model_id}, {report.summary()}, t_shape {model.t_shape}, "
          f"t_appearance {model.t_appearance}, t_combined {model.t_combined}, "
          f"{model.reference.n_pixels} pixels{segments}", file=sys.stderr)
    return 0


def _store_fitting_appearance(model, model_path, corpus, quiet: bool) -> None:
    """Keep the tracker's fitting appearance beside a model just built (``MODEL.aam.npz``):
    the model file names its training clips by content, not by path, so this is the one
    moment the training frames are surely at hand."""
    from facecast.track.appearance import store_fitting_appearance

    path = store_fitting_appearance(model, model_path, corpus, progress=not quiet)
    if path is not None:
        # and the tracker's per-model matrices (MODEL.fit.npz), so the first serve starts warm
        from facecast.track.appearance import load_appearance, GROW
        from facecast.track.precompute import fitting_model_for
        try:
            fitting_model_for(model, model_path, load_appearance(path, model.model_id, GROW))
        except ModelError:
            pass        # a model the tracker refuses (a MAM that owns the mouth) has none
        if not quiet:
            print(f"{path}: the tracker's fitting appearance", file=sys.stderr)


def cmd_info(args) -> int:
    from facecast.model.modelio import load_model, model_info

    emit(model_info(load_model(args.model)), args.json)
    return 0


def cmd_eval_reconstruct(args) -> int:
    from facecast.model.modelio import load_model
    from facecast.corpus.reader import open_corpus
    from facecast.evaluation.reconstruct import reconstruct

    model = load_model(args.model)
    corpus = open_corpus(args.corpus, clips=args.clips)
    with scheduler_client(args.scheduler) as client:
        result = reconstruct(model, corpus, progress=not args.quiet, held_out=args.held_out,
                             client=client)
    emit(result, args.json)
    return 0


def cmd_demo(args) -> int:
    from facecast.cli.demo import run_demo

    result = run_demo(args.output, args.corpus, train_clips=args.train_clips,
                      variance=args.variance, progress=not args.quiet,
                      synthetic=args.synthetic)
    print(f"wrote {result['video']} (original | reconstruction), {result['frames']} frames of "
          f"held-out clip {result['held_out_clip']}, model of {result['train_frames']} frames, "
          f"t = {result['t_combined']} parameters")
    print(f"PSNR: face {result['psnr_db']} dB, mouth {result['mouth_psnr_db']} dB, "
          f"eyes {result['eyes_psnr_db']} dB")
    return 0


def cmd_figure1(args) -> int:
    from facecast.evaluation.figure1 import run_figure1

    run_figure1(args.corpus, args.output, sizes=args.sizes, repeats=args.repeats,
                seed=args.seed, progress=not args.quiet)
    return 0


def cmd_figure4(args) -> int:
    from facecast.model.modelio import load_model
    from facecast.corpus.reader import open_corpus
    from facecast.evaluation.figure4 import figure4

    whole = None if args.whole_model is None else load_model(args.whole_model)
    info = figure4(load_model(args.model), open_corpus(args.corpus), args.output, args.kbps,
                   args.clip, args.frame, whole_model=whole)
    print(f"wrote {info['output']}: clip {info['clip']} frame {info['frame']}", file=sys.stderr)
    return 0


def cmd_synthetic(args) -> int:
    from facecast.corpus.synthetic import write_synthetic_corpus

    root = write_synthetic_corpus(args.output, n_clips=args.clips, n_frames=args.frames,
                                  progress=not args.quiet)
    print(f"wrote a synthetic corpus of {args.clips} clips to {root}", file=sys.stderr)
    return 0


def _add_build(sub) -> None:
    """``facecast build``."""
    p = sub.add_parser("build", help="build a combined model from a corpus")
    p.add_argument("corpus", help="corpus folder with video/, landmarks/ (and align/)")
    p.add_argument("-o", "--output", required=True, help="model file to write")
    p.add_argument("--variance", type=fraction, default=0.95,
                   help="fraction of the combined variance kept (default 0.95)")
    p.add_argument("--count", type=positive_int, default=None,
                   help="keep exactly this many combined parameters instead")
    p.add_argument("--sub-variance", type=fraction, default=None,
                   help="fraction kept by the shape and appearance PCAs (default: --variance)")
    p.add_argument("--reference", default="mean", help="reference-shape plugin: mean | canonical | ...")
    p.add_argument("--enlarge", type=float, default=None,
                   help="canonical reference: eye and mouth magnification (default 1.5)")
    p.add_argument("--clips", type=positive_int, default=None, help="use only the first N clips")
    p.add_argument("--labels", default=None,
                   help="build from only the (clip, frame) pairs listed in this file "
                        "(the format of labelled-50.txt)")
    p.add_argument("--pca", default="auto", choices=["auto", "gram", "randomized"],
                   help="appearance PCA method (default auto)")
    p.add_argument("--segments", default="whole",
                   help="segment-model plugin: whole (none) | mam (mouth and eyes) | ...")
    p.add_argument("--segment-param", type=key_value, action="append", default=None,
                   metavar="KEY=VALUE", help="a parameter of the segment model (repeatable)")
    p.add_argument("--points", default="all",
                   help="landmarks to model: all (the face) | mouth (nose base and lips, the "
                        "speech model for synthesis)")
    p.add_argument("--centre-clips", action="store_true",
                   help="remove each clip's mean before the PCAs: model the variation inside "
                        "recordings, not between them (for synthesis)")
    p.add_argument("--memory", type=memory_size, default=None, metavar="SIZE",
                   help="memory the build may use, e.g. 4G (default); the textures go to disk "
                        "when the in-memory build would not fit")
    p.add_argument("--textures", default="auto", choices=["auto", "memory", "disk"],
                   help="where the training textures are kept: auto (memory while it fits "
                        "--memory), memory, or disk (the out-of-core build)")
    p.add_argument("--scratch", type=Path, default=None, metavar="DIR",
                   help="folder for the textures on disk (default: the model's folder)")
    p.add_argument("--scheduler", default=None, metavar="local[:N]|ADDRESS",
                   help="build out of core on Dask: " + SCHEDULER_HELP)
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_build)


def _add_info(sub) -> None:
    """``facecast info``."""
    p = sub.add_parser("info", help="describe a model file")
    p.add_argument("model")
    p.add_argument("--json", action="store_true", help="one JSON object")
    p.set_defaults(func=cmd_info)


def _add_eval(sub) -> None:
    """``facecast eval`` and its measures, each area adding its own."""
    p = sub.add_parser("eval", help="measure a model")
    esub = p.add_subparsers(dest="what", required=True)
    e = esub.add_parser("reconstruct", help="project and re-render every frame; PSNR by region")
    e.add_argument("model")
    e.add_argument("corpus")
    e.add_argument("--json", action="store_true", help="one JSON object")
    e.add_argument("--held-out", action="store_true", help="skip the clips the model was trained on")
    e.add_argument("--clips", type=positive_int, default=None, help="use only the first N clips")
    e.add_argument("--scheduler", default=None, metavar="local[:N]|ADDRESS",
                   help="each clip a task: " + SCHEDULER_HELP)
    e.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    e.set_defaults(func=cmd_eval_reconstruct)
    add_eval_codec(esub)
    add_eval_segments(esub)
    add_eval_net(esub)              # eval net: cli/evalnet.py
    for area in AREAS:
        area.add_eval(esub)


def _add_demo(sub) -> None:
    """``facecast demo``: the main job."""
    p = sub.add_parser("demo", help="the main job: build, rebuild a held-out clip, write an mp4")
    p.add_argument("--corpus", default=None,
                   help="corpus folder (default ../shared/data/grid-s1, else a synthetic talker)")
    p.add_argument("-o", "--output", default="out", help="output folder (default out/)")
    p.add_argument("--synthetic", action="store_true", help="use the synthetic talker even if a corpus is found")
    p.add_argument("--train-clips", type=positive_int, default=20, help="clips to train on (default 20)")
    p.add_argument("--variance", type=fraction, default=0.95)
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_demo)


def _add_figures(sub) -> None:
    """``facecast figure1`` and ``figure4``: the design paper's figures."""
    p = sub.add_parser("figure1", help="the design paper's Figure 1: parameters against training images")
    p.add_argument("corpus")
    p.add_argument("-o", "--output", required=True, help="folder for figure1.csv and figure1.png")
    p.add_argument("--sizes", type=positive_int, nargs="+", default=None,
                   help="training-set sizes (default 50 100 200 500 1000 2000 5000 10000 all)")
    p.add_argument("--repeats", type=positive_int, default=20, help="random models per size (default 20)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_figure1)


    p = sub.add_parser("figure4", help="the design paper's Figure 4: original, whole-face model and "
                                       "multi-segment model, segments outlined")
    p.add_argument("model", help="a model built with --segments mam (or another segment plugin)")
    p.add_argument("corpus")
    p.add_argument("-o", "--output", default="docs/figure4.png", help="PNG to write")
    p.add_argument("--kbps", type=number_in(0.05, 1000, "kbit/s"), default=None,
                   help="rebuild at this rate (stand-in quantiser; default unquantised)")
    p.add_argument("--clip", default=None, help="clip to show (default: the first held-out clip)")
    p.add_argument("--frame", type=number_in(0, 1e6, "a frame index", kind=int), default=None,
                   help="frame to show (default: the widest-open mouth)")
    p.add_argument("--whole-model", default=None,
                   help="the whole-face model to show (same clips, no segments); needed when "
                        "the segments own pixels, as the built-in mam's mouth does")
    p.set_defaults(func=cmd_figure4)


def _add_synthetic(sub) -> None:
    """``facecast synthetic``."""
    p = sub.add_parser("synthetic", help="write the synthetic talker corpus")
    p.add_argument("output")
    p.add_argument("--clips", type=positive_int, default=6)
    p.add_argument("--frames", type=positive_int, default=50)
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_synthetic)


def make_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="facecast", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    for add in (_add_build, _add_info, _add_eval, _add_demo, _add_figures, _add_synthetic):
        add(sub)
    add_commands(sub)
    for area in AREAS:
        area.add_commands(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = make_parser().parse_args(argv)
    if args.command == "eval" and "numpy" not in sys.modules:
        # fps is quoted for one thread (a decoder renders one stream per core);
        # BLAS reads this only when numpy is first imported.
        for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
            os.environ.setdefault(var, "1")
    try:
        status = args.func(args)
        sys.stdout.flush()            # inside the try: a reader that has gone shows up here
        return status
    except FacecastError as exc:
        print(f"facecast: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("facecast: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # `facecast info MODEL | head`: the reader has gone, which is not an error of ours.
        # Point stdout at /dev/null so that the interpreter's final flush does not raise again.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141


if __name__ == "__main__":
    sys.exit(main())
