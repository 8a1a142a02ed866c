"""``facecast eval net``: serve and play every held-out clip on loopback, and measure
(facecast.evaluation.net)."""

from __future__ import annotations

import argparse
from pathlib import Path

from facecast.cli.args import emit, frames_per_packet, interval_seconds, kbit_rate, number_in, positive_int

_loss = number_in(0, 0.9, "a loss rate")
_burst = number_in(1, 100, "a burst length in messages", kind=int)
_jitter = number_in(1, 250, "a jitter buffer in frames", kind=int)
_warmup = number_in(0.5, 60, "seconds")


def _wire_delay(text: str) -> int:
    from facecast.net.wire import MAX_DELAY_MS

    return number_in(0, MAX_DELAY_MS, "milliseconds", kind=int)(text)


def add_eval_net(eval_subparsers) -> None:
    """Register ``net`` under ``facecast eval``."""
    e = eval_subparsers.add_parser(
        "net", help="serve and play every held-out clip on 127.0.0.1 and measure what is shown",
        description="Encode each held-out clip at --kbps (two-pass, as facecast encode), send it "
                    "with facecast serve on 127.0.0.1, play it with facecast play's player "
                    "(with --loss simulated on arrival) and score the face PSNR of what was shown "
                    "against the corpus's frames, as facecast eval codec does. psnr_lossless_db is "
                    "the same stream decoded whole, without loss. sync_error_ms_p99 is the audio/"
                    "video sync error the player reports (av_sync_ms_p99), with each clip's sound "
                    "sent beside it; null with --no-audio or a clip without sound. Progress on stderr, the JSON "
                    "last on stdout. The clips play in real time, one serve process each: about 10 s "
                    "a 3 s GRID clip.")
    e.add_argument("model")
    e.add_argument("corpus")
    e.add_argument("--kbps", type=kbit_rate, required=True, help="the stream's rate, kbit/s")
    e.add_argument("--loss", type=_loss, default=0.0,
                   help="share of PACKET messages dropped on arrival, 0..0.9 (default 0), as "
                        "facecast play --simulate-loss")
    e.add_argument("--burst", type=_burst, default=1,
                   help="losses come in bursts of N messages, 1..100 (default 1: independent)")
    e.add_argument("--clips", type=positive_int, default=None, help="only the first N clips")
    e.add_argument("--seed", type=int, default=0, help="of the loss pattern (default 0)")
    e.add_argument("--all-clips", action="store_true",
                   help="every clip, not only those the model was not trained on")
    e.add_argument("--intra", type=interval_seconds, default=0.5,
                   help="seconds between intra packets (default 0.5)")
    e.add_argument("--frames-per-packet", type=frames_per_packet, default=1,
                   help="frames per packet (default 1)")
    e.add_argument("--wire-delay", type=_wire_delay, default=120, metavar="MS",
                   help="serve --wire-delay: milliseconds a packet may wait to share a message "
                        "(default 120)")
    e.add_argument("--jitter", type=_jitter, default=3, help="play --jitter, frames (default 3)")
    e.add_argument("--interp", default="linear", help="play --interp: the concealing plugin "
                                                      "(default linear)")
    e.add_argument("--warmup", type=_warmup, default=2.0,
                   help="serve --warmup: seconds before the first packet, for the player to "
                        "subscribe (default 2)")
    e.add_argument("--no-render", action="store_true",
                   help="the player times, decodes and conceals every frame but draws none (the "
                        "scoring renders them afterwards): on a loaded machine the drawing alone "
                        "makes the display fall behind and skip frames (skipped_frames)")
    e.add_argument("--no-audio", action="store_true",
                   help="send the face alone (default: each clip's sound too, serve --audio-from "
                        "its video, so that sync_error_ms_p99 is measured)")
    e.add_argument("--json", action="store_true", help="one JSON object")
    e.add_argument("-q", "--quiet", action="store_true", help="no progress")
    e.set_defaults(func=cmd_eval_net)


def cmd_eval_net(args: argparse.Namespace) -> int:
    from facecast.evaluation.net import NetSettings, eval_net
    from facecast.plugins.interpolation import interpolators

    interpolators.get(args.interp)          # an unknown name fails before any work
    settings = NetSettings(args.kbps, intra_s=args.intra, frames_per_packet=args.frames_per_packet,
                           wire_delay_ms=args.wire_delay, jitter=args.jitter, interp=args.interp,
                           warmup_s=args.warmup, render=not args.no_render, audio=not args.no_audio)
    log = (lambda text: None) if args.quiet else None
    result = eval_net(Path(args.model), Path(args.corpus), args.kbps, args.loss, args.burst,
                      args.clips, args.seed, held_out=not args.all_clips, settings=settings,
                      progress=False, log=log)
    emit(result, args.json)
    return 0
