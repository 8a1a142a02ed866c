"""The soak: a long broadcast through a relay at 10 % loss; memory, crashes and concealment (issue 16).

``facecast serve MODEL STREAM --loop`` (a held-out GRID clip encoded at --kbps, one frame
per packet, sent for ever; the full model's codec model served) → ``facecast relay`` →
``facecast play --simulate-loss 0.1 --timeout MINUTES``, each a process of its own on
127.0.0.1, the relay and the player fetching the model (fresh caches). Every
--interval seconds the resident memory (VmRSS of /proc/PID/status) of the three is
sampled, and whether each is still running.

At the end: start and end RSS of each, the slope of a least-squares line through the
samples after the first minute (MB/hour: a flat memory is near 0), the exit statuses
(play ends by its timeout with status 0; serve and relay are then stopped with
SIGTERM and must exit 0 too: no crash), the frames played against those expected
(``(MINUTES * 60 - first_frame_s) * fps``), and whether every gap was concealed.

"Every gap concealed", from what ``play --json`` reports (one frame per packet, output
at the stream's rate, so each lost packet is one output frame whose display time has
no decoded frame):

* ``concealed_frames >= lost_packets + undecodable_packets``: every lost (or
  undecodable) packet's frame was shown, interpolated from its neighbours (the timeline
  marks it concealed), none left out;
* ``skipped_frames == 0``: no frame passed over because the display fell behind;
* ``reanchored_gaps == 0``, ``resubscribed == 0`` and one session: the display never
  jumped, never went silent for 2 s, never restarted;
* frames played within 1 % of the frames expected (one a display period): the display
  never stalled.

``concealed_beyond_lost`` (concealed frames with no lost packet behind them: late
arrivals) is reported beside it. The player cannot tell a frame held still (a burst
longer than its extrapolation) from one interpolated: both are "concealed".

    python benchmarks/bench_net_soak.py [--minutes 30] [--model out/bench/serve-m20.fcm]
        [--corpus ../shared/data/grid-s1] [--clip NAME] [--kbps 2] [--loss 0.1]
        [--interval 10] [--output out/bench/net/soak.json]

Prints one JSON object and writes it, with every sample, to --output (rewritten after
each sample, so a run cut short leaves its samples).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import CORPUS, OUT, ROOT, need_corpus  # noqa: E402

import numpy as np  # noqa: E402

from facecast.evaluation.net import (  # noqa: E402
    LOOPBACK,
    facecast_command,
    one_thread_env,
    read_json_lines,
    rss_mb,
    spawn_command,
    start_command,
    stop_command,
)

RESULT = OUT / "net" / "soak.json"
FIRST_MINUTE_S = 60.0           # samples before this are the start-up, left out of the slope
GRACE_S = 120.0                 # play has this long past its timeout to end and report
FRAMES_TOLERANCE = 0.01         # frames played within 1 % of those expected


def main(argv=None) -> int:
    args = _parse_args(argv)
    need_corpus(Path(args.corpus))
    clip = args.clip or _first_held_out(args.model, args.corpus)
    stream = _stream_file(args.model, args.corpus, clip, args.kbps)
    run = args.output.with_name(args.output.stem + "-run")    # logs and model caches
    shutil.rmtree(run, ignore_errors=True)          # fresh caches: the model is fetched
    seconds = args.minutes * 60.0
    started = time.time()
    serve = start_command(facecast_command("serve", args.model, stream, "--bind", LOOPBACK,
                                           "--loop", "--json"), "serve", run)
    relay = start_command(facecast_command("relay", "--connect", serve.info["bound"], "--bind",
                                           LOOPBACK, "--cache", run / "relay-cache", "--json"),
                          "relay", run)
    play = spawn_command(facecast_command("play", "--connect", relay.info["bound"], "--json",
                                          "--simulate-loss", args.loss, "--cache", run / "play-cache",
                                          "--timeout", seconds), "play", run)
    procs = {"serve": serve.proc, "relay": relay.proc, "play": play.proc}
    samples: list[dict] = []
    meta = {"model": str(args.model), "clip": clip, "stream": str(stream), "kbps_target": args.kbps,
            "loss": args.loss, "minutes": args.minutes, "interval_s": args.interval,
            "pids": {k: p.pid for k, p in procs.items()}, "started_unix": round(started, 1),
            "machine": "shared 2-core machine, loaded by other jobs"}
    t0 = time.monotonic()
    try:
        while True:
            now = time.monotonic() - t0
            samples.append(_sample(now, procs))
            _write(args.output, meta, samples, None)
            if play.proc.poll() is not None or now > seconds + GRACE_S:
                break
            time.sleep(max(0.0, args.interval - (time.monotonic() - t0 - now)))
        crashed_early = {k: p.returncode for k, p in procs.items()
                         if k != "play" and p.poll() is not None}
    finally:
        play_status = stop_command(play.proc) if play.proc.poll() is None else play.proc.returncode
        relay_status = stop_command(relay.proc)
        serve_status = stop_command(serve.proc)
    result = _result(meta, samples, play, relay, serve,
                     {"play": play_status, "relay": relay_status, "serve": serve_status},
                     crashed_early, seconds)
    _write(args.output, meta, samples, result)
    print(json.dumps(result))
    return 0 if result["passed"] else 1


def _parse_args(argv) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--minutes", type=float, default=30.0)
    ap.add_argument("--model", default=str(ROOT / "out" / "bench" / "serve-m20.fcm"),
                    help="a full model (its codec model is what the relay and player fetch)")
    ap.add_argument("--corpus", default=str(CORPUS))
    ap.add_argument("--clip", default=None, help="the clip looped (default the first held-out one)")
    ap.add_argument("--kbps", type=float, default=2.0)
    ap.add_argument("--loss", type=float, default=0.1, help="play --simulate-loss (default 0.1)")
    ap.add_argument("--interval", type=float, default=10.0, help="seconds between samples")
    ap.add_argument("--output", type=Path, default=RESULT, help=f"the JSON written (default {RESULT})")
    args = ap.parse_args(argv)
    if not args.minutes > 0 or not args.interval > 0 or not 0 <= args.loss < 1:
        ap.error("--minutes and --interval must be positive, --loss in [0, 1)")
    return args


def _first_held_out(model_path, corpus_path) -> str:
    from facecast.corpus.reader import held_out_corpus, open_corpus
    from facecast.model.modelio import load_model

    return held_out_corpus(load_model(model_path), open_corpus(corpus_path), 1).clips[0].name


def _stream_file(model, corpus, clip: str, kbps: float) -> Path:
    """The clip encoded one frame per packet with ``facecast encode`` (cached under out/bench/net)."""
    path = OUT / "net" / f"soak-{Path(model).stem}-{clip}-{kbps:g}kbps.fcs"
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        subprocess.run(facecast_command("encode", model, corpus, "--clip", clip, "-o", path,
                                        "--kbps", kbps, "--frames-per-packet", 1),
                       check=True, env=one_thread_env(), stdout=subprocess.DEVNULL)
    return path


def _sample(t: float, procs: dict) -> dict:
    out = {"t_s": round(t, 1)}
    for name, proc in procs.items():
        out[f"{name}_rss_mb"] = None if proc.poll() is not None else _round(rss_mb(proc.pid))
        out[f"{name}_running"] = proc.poll() is None
    return out


def _round(value, digits: int = 2):
    return None if value is None else round(float(value), digits)


def _memory(samples: list[dict], name: str) -> dict:
    """Start, end and peak RSS of one process, and the slope after the first minute."""
    # A process sampled while it is still being exec'd has no resident pages yet (0 MB).
    points = [(s["t_s"], s[f"{name}_rss_mb"]) for s in samples if s[f"{name}_rss_mb"]]
    if not points:
        return {"start_mb": None, "end_mb": None, "max_mb": None, "slope_mb_per_hour": None}
    late = [(t, v) for t, v in points if t >= FIRST_MINUTE_S]
    slope = None
    if len(late) >= 3:
        t, v = np.array(late).T
        slope = float(np.polyfit(t / 3600.0, v, 1)[0])
    after = late[0][1] if late else None
    return {"start_mb": points[0][1], "after_first_minute_mb": after, "end_mb": points[-1][1],
            "max_mb": max(v for _, v in points), "slope_mb_per_hour": _round(slope, 3)}


def _result(meta, samples, play, relay, serve, statuses: dict, crashed_early: dict,
            seconds: float) -> dict:
    played = (read_json_lines(play.stdout) or [{}])[-1]
    relayed = (read_json_lines(relay.stdout) or [{}])[-1]
    sent = (read_json_lines(serve.stdout) or [{}])[-1]
    fps = float(played.get("fps") or 25.0)
    first = played.get("first_frame_s")
    expected = round((seconds - first) * fps) if first is not None else None
    frames, skipped = played.get("frames", 0), played.get("skipped_frames", 0)
    lost = played.get("lost_packets", 0) + played.get("undecodable_packets", 0)
    concealed = played.get("concealed_frames", 0)
    checks = {
        "every_lost_frame_concealed": concealed >= lost,
        "no_frame_skipped": skipped == 0,
        "no_gap_reanchored": played.get("reanchored_gaps", 0) == 0,
        "never_resubscribed": played.get("resubscribed", 0) == 0,
        "one_session": played.get("sessions", 0) == 1,
        "frames_as_expected": expected is not None and
        abs(frames - expected) <= FRAMES_TOLERANCE * expected,
    }
    no_crash = all(v == 0 for v in statuses.values()) and not crashed_early and \
        all(s["serve_running"] and s["relay_running"] for s in samples[:-1])
    memory = {name: _memory(samples, name) for name in ("relay", "play", "serve")}
    return {
        **meta,
        "samples_taken": len(samples),
        "memory": memory,
        "exit_status": statuses,
        "stopped_early": crashed_early,
        "no_crash": no_crash,
        "frames_played": frames,
        "frames_expected": expected,
        "skipped_frames": skipped,
        "lost_packets": played.get("lost_packets"),
        "undecodable_packets": played.get("undecodable_packets"),
        "guessed_reference_packets": played.get("guessed_reference_packets"),
        "simulated_drops": played.get("simulated_drops"),
        "concealed_frames": concealed,
        "concealed_beyond_lost": concealed - lost,
        "every_gap_concealed": all(checks.values()),
        "checks": checks,
        "latency_ms_p50": played.get("latency_ms_p50"),
        "latency_ms_p99": played.get("latency_ms_p99"),
        "wire_kbps": played.get("wire_kbps"),
        "play": played,
        "relay": relayed,
        "serve": sent,
        "passed": no_crash and all(checks.values()),
    }


def _write(path: Path, meta: dict, samples: list[dict], result: dict | None) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    body = dict(result or meta, samples=samples, finished=result is not None)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(body, indent=1))
    tmp.replace(path)


if __name__ == "__main__":
    sys.exit(main())
