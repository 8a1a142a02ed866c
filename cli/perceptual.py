"""The perceptual commands of the facecast CLI: ``facecast perceptual serve|report|objective``.

* ``serve MODEL CORPUS --port P [--db FILE]``: the equivalence test (design paper
  5.1) as a web application on 127.0.0.1; answers in SQLite.
* ``report DB -o DIR``: Figure 3 from the stored answers (CSV and PNG).
* ``objective MODEL CORPUS -o DIR``: the objective observer's Figure 3 (CSV and PNG).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from facecast.cli.args import number_in, positive_int


_port = number_in(0, 65535, "a port number (0: any free)", kind=int)


def _levels(text: str) -> int:
    value = positive_int(text)
    if not 3 <= value <= 201:
        raise argparse.ArgumentTypeError(f"expected 3..201 levels, got {text!r}")
    return value


def _names(text: str) -> list[str]:
    return [t for t in (s.strip() for s in text.split(",")) if t]


def _check_degradations(names: list[str] | None) -> list[str]:
    from facecast.plugins.degradations import PAPER_ORDER, degradations

    if not names:
        return list(PAPER_ORDER) + [n for n in degradations.names() if n not in PAPER_ORDER]
    for n in names:
        degradations.get(n)               # PluginError naming the known ones
    return names


def cmd_serve(args) -> int:
    from facecast.model.modelio import load_model
    from facecast.corpus.reader import open_corpus
    from facecast.perceptual import store
    from facecast.perceptual.media import prepare_media
    from facecast.perceptual.movies import PAPER_TESTS, parse_tests, variance_share
    from facecast.perceptual.server import Study, serve

    model = load_model(args.model)
    corpus = open_corpus(args.corpus)
    names = _check_degradations(args.degradations)
    specs = parse_tests(args.tests or [t for t in PAPER_TESTS if int(t[1:]) <= model.t_combined],
                        model)
    db = Path(args.db or "perceptual.sqlite")
    media_dir = Path(args.media or f"{db}.media")
    conn = store.connect(db)
    try:
        store.init_study(conn, [{"key": s.key, "label": s.label(model), "kind": s.kind,
                                 "value": s.value,
                                 "variance_share": variance_share(model, int(s.value))
                                 if s.kind == "t" else None} for s in specs],
                         {"model_id": model.model_id, "corpus": str(corpus.root),
                          "repetitions": args.repeats})
    finally:
        conn.close()
    catalogue = prepare_media(model, corpus, specs, names, media_dir, n_clips=args.clips,
                              n_levels=args.levels, max_frames=args.frames, progress=not args.quiet)
    serve(Study(db, media_dir, catalogue, names, repetitions=args.repeats), args.port)
    return 0


def cmd_report(args) -> int:
    from facecast.perceptual.report import run_report

    result = run_report(args.db, args.output)
    print(json.dumps(result) if args.json else
          f"{result['png']}, {result['csv']}: {result['answers']} answers of "
          f"{result['participants']} participants")
    return 0


def cmd_objective(args) -> int:
    from facecast.model.modelio import load_model
    from facecast.corpus.reader import open_corpus
    from facecast.perceptual.objective import run_objective

    model = load_model(args.model)
    corpus = open_corpus(args.corpus)
    result = run_objective(model, corpus, args.output, tests=args.tests,
                           degradations=_check_degradations(args.degradations),
                           n_clips=args.clips, n_levels=args.levels, max_frames=args.frames,
                           progress=not args.quiet)
    if args.json:
        print(json.dumps(result))
    else:
        print(f"{result['png']}, {result['csv']}: {len(result['clips'])} held-out clips, "
              f"tests {', '.join(result['tests'])}", file=sys.stderr)
    return 0


def _common(p, clips_default: int, levels_default: int) -> None:
    p.add_argument("model", help="model file; test movies keep its first t parameters")
    p.add_argument("corpus", help="corpus folder; held-out clips (not trained on) are used")
    p.add_argument("--tests", type=_names, default=None,
                   help="comma-separated: t<N> keeps N parameters, kbps<R> codes at R kbit/s "
                        "(default: those of the paper's t1,t2,t3,t6,t14,t67,t217 the model has; "
                        "objective adds kbps1,kbps4)")
    p.add_argument("--degradations", type=_names, default=None,
                   help="comma-separated degradation plugins (default: all registered)")
    p.add_argument("--clips", type=positive_int, default=clips_default,
                   help=f"held-out clips used (default {clips_default})")
    p.add_argument("--levels", type=_levels, default=levels_default,
                   help=f"rungs of the degradation ladder from 0 to 1 (default {levels_default})")
    p.add_argument("--frames", type=positive_int, default=None, help="only the first N frames of a clip")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bars")


def add_commands(subparsers) -> None:
    """Add ``facecast perceptual`` with its subcommands."""
    p = subparsers.add_parser("perceptual", help="the perceptual equivalence test (paper 5.1)")
    sub = p.add_subparsers(dest="perceptual_command", required=True)

    s = sub.add_parser("serve", help="run the equivalence test as a web page on 127.0.0.1")
    _common(s, clips_default=3, levels_default=21)
    s.add_argument("--port", type=_port, required=True, help="TCP port on 127.0.0.1 (0: any free)")
    s.add_argument("--db", default=None, help="SQLite answer database (default perceptual.sqlite)")
    s.add_argument("--media", default=None, help="folder of pre-rendered movies (default DB.media)")
    s.add_argument("--repeats", type=positive_int, default=3, help="times each test is shown (default 3)")
    s.set_defaults(func=cmd_serve)

    r = sub.add_parser("report", help="Figure 3 from the stored answers: CSV and PNG")
    r.add_argument("db", help="the answer database")
    r.add_argument("-o", "--output", required=True, help="folder to write report.csv, report.png")
    r.add_argument("--json", action="store_true", help="print a JSON summary")
    r.set_defaults(func=cmd_report)

    o = sub.add_parser("objective", help="the objective observer's Figure 3: CSV and PNG")
    _common(o, clips_default=20, levels_default=41)
    o.add_argument("-o", "--output", required=True, help="folder to write objective.csv, .png")
    o.add_argument("--json", action="store_true", help="print a JSON summary")
    o.set_defaults(func=cmd_objective)


def add_eval(eval_subparsers) -> None:
    """No ``facecast eval`` commands in this area."""
