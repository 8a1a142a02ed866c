"""The batch commands of the facecast CLI (``facecast batch encode``), and the two arguments
the corpus-scale commands share: ``--memory SIZE`` and ``--scheduler local[:N]|ADDRESS``."""

from __future__ import annotations

import argparse
import sys
from contextlib import nullcontext

from facecast.cli.args import (
    emit,
    frames_per_packet,
    interval_seconds,
    kbit_rate,
    positive_int,
)

from facecast.errors import FacecastError

SCHEDULER_HELP = ("run on Dask (the dask extra): local starts a cluster of one worker per core "
                  "on this machine, local:N of N workers; ADDRESS (tcp://host:port) joins a "
                  "running dask.distributed scheduler, whose workers must see the same files "
                  "at the same paths")


def memory_size(text: str) -> int:
    """``--memory``: a size such as 4G or 512M."""
    from facecast.model.outofcore import parse_size

    try:
        return parse_size(text)
    except FacecastError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def scheduler_client(spec: str | None, worker_memory: int | None = None):
    """A context giving a ``distributed.Client`` for ``--scheduler``, or None without one."""
    if spec is None:
        return nullcontext(None)
    from facecast.model.engine import connect

    return connect(spec, worker_memory)


def build_runner(spec: str | None, worker_memory: int | None = None):
    """A context giving the out-of-core build's runner for ``--scheduler`` (None: this process)."""
    if spec is None:
        return nullcontext(None)
    from facecast.model.engine import dask_runner

    return dask_runner(spec, worker_memory)


def cmd_batch_encode(args) -> int:
    from facecast.evaluation.batch import MANIFEST, BatchError, batch_encode

    with scheduler_client(args.scheduler) as client:
        result = batch_encode(args.model, args.corpus, args.output, args.kbps, intra=args.intra,
                              frames_per_packet=args.frames_per_packet, client=client,
                              clips=args.clips, retries=args.retries, progress=not args.quiet)
    summary = result["summary"]
    if args.json:
        emit(summary, True)
    else:
        print(f"{args.output}: {summary['done']} of {summary['clips']} clips done "
              f"({summary['skipped']} already there), {summary['failed']} failed, "
              f"{summary['seconds']} s on {summary['workers']} worker(s)", file=sys.stderr)
    if summary["failed"]:
        failed = [n for n, e in result["clips"].items() if e.get("status") != "done"]
        first = result["clips"][failed[0]].get("error", "")
        raise BatchError(f"{args.output}/{MANIFEST}: {summary['failed']} clip(s) failed, first "
                         f"{failed[0]}: {first}")
    return 0


def add_commands(sub) -> None:
    """``facecast batch encode``."""
    p = sub.add_parser("batch", help="work over a whole corpus (on Dask with --scheduler)")
    bsub = p.add_subparsers(dest="batch_command", required=True)
    e = bsub.add_parser("encode", help="every clip of a corpus to DIR/<clip>.fcs, as facecast "
                                       "encode would; resumable; DIR/manifest.json")
    e.add_argument("model", help="a model file (the workers read it at this path)")
    e.add_argument("corpus", help="a corpus folder")
    e.add_argument("-o", "--output", required=True, metavar="DIR", help="folder of stream files")
    e.add_argument("--kbps", type=kbit_rate, required=True, help="target rate in kbit/s, headers included")
    e.add_argument("--intra", type=interval_seconds, default=0.5,
                   help="seconds between intra frames (default 0.5, as facecast encode)")
    e.add_argument("--frames-per-packet", type=frames_per_packet, default=None,
                   help="1..16; default one packet per intra period (as facecast encode)")
    e.add_argument("--clips", type=positive_int, default=None, help="only the first N clips")
    e.add_argument("--scheduler", default=None, metavar="local[:N]|ADDRESS", help=SCHEDULER_HELP)
    e.add_argument("--retries", type=positive_int, default=3,
                   help="times Dask runs a clip again after its worker died (default 3)")
    e.add_argument("--json", action="store_true", help="print the summary as JSON")
    e.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    e.set_defaults(func=cmd_batch_encode)


def add_eval(esub) -> None:
    """No ``eval`` measures of its own."""
