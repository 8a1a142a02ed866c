"""``facecast eval segments``: whole against multi-segment models (facecast.evaluation.segments)."""

from __future__ import annotations

import math

from facecast.cli.args import emit, positive_int
from facecast.errors import ModelError
from facecast.evaluation.segments import (DEFAULT_KBPS, eval_segments, eval_segments_codec,
                                          summary_rows)


def add_eval(esub) -> None:
    e = esub.add_parser("segments", help="whole against multi-segment (mam): PSNR by region, "
                                         "mouth sharpness, at equal rate and size")
    e.add_argument("model", help="a model built with --segments mam (or another segment plugin)")
    e.add_argument("corpus")
    e.add_argument("--kbps", type=float, nargs="+", default=list(DEFAULT_KBPS),
                   help="total rates for the stand-in quantiser (default 1 2 4)")
    e.add_argument("--whole-model", default=None,
                   help="a whole-face model of the same clips built with --count t + K "
                        "(the equal-parameter comparison, and the whole side at each rate)")
    e.add_argument("--importance", type=float, default=1.0,
                   help="weight of segment pixels in the stand-in's allocation (default 1: face MSE)")
    e.add_argument("--clips", type=positive_int, default=None, help="only the first N held-out clips")
    e.add_argument("--frame-step", type=positive_int, default=1, help="every k-th frame only")
    e.add_argument("--codec", action="store_true",
                   help="code through the real bitstream instead of the stand-in quantiser "
                        "(two-pass per clip; slow: use --clips)")
    e.add_argument("--json", action="store_true", help="one JSON object")
    e.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    e.set_defaults(func=cmd_eval_segments)


def cmd_eval_segments(args) -> int:
    from facecast.model.modelio import load_model
    from facecast.corpus.reader import open_corpus

    if any(not (r > 0 and math.isfinite(r)) for r in args.kbps):
        raise ModelError(f"--kbps: rates must be positive, got {args.kbps}")
    if not (args.importance > 0 and math.isfinite(args.importance)):
        raise ModelError(f"--importance: must be positive, got {args.importance}")
    model = load_model(args.model)
    whole = None if args.whole_model is None else load_model(args.whole_model)
    if args.codec:
        result = eval_segments_codec(model, open_corpus(args.corpus), whole, tuple(args.kbps),
                                     args.clips, progress=not args.quiet)
    else:
        result = eval_segments(model, open_corpus(args.corpus), kbps=tuple(args.kbps),
                               whole_model=whole, clips=args.clips, progress=not args.quiet,
                               frame_step=args.frame_step, importance=args.importance)
    result["summary"] = summary_rows(result)
    if args.json:
        emit(result, True)
    else:
        for row in result["summary"]:
            print(f"{row['comparison']:>28}: face {row['psnr_db_whole']:.2f} -> {row['psnr_db_mam']:.2f}, "
                  f"mouth {row['mouth_psnr_db_whole']:.2f} -> {row['mouth_psnr_db_mam']:.2f}, "
                  f"eyes {row['eyes_psnr_db_whole']:.2f} -> {row['eyes_psnr_db_mam']:.2f} dB, "
                  f"sharpness {row['mouth_sharpness_ratio_whole']:.3f} -> "
                  f"{row['mouth_sharpness_ratio_mam']:.3f}")
    return 0
