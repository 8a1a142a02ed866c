"""A publisher restart does not crash receivers, which resume.

A player (``facecast play --json``, writing an mp4, stopped by SIGTERM at the end) and a
publisher on a fixed port; the publisher is killed with SIGKILL (no END message,
no goodbye) ``--kill-after`` seconds in, and a new one starts on the same endpoint
``--down`` seconds later. Repeated ``--restarts`` times. The player must play
through every restart (holding the last face meanwhile), exit with status 0 when
stopped, see one session per publisher run, and resume each within one intra
interval (plus reconnection) of the new publisher's bind.

    python benchmarks/bench_net_restart.py [--restarts 2] [--kill-after 4] [--down 1]

Prints one JSON object and writes out/bench/net_restart.json.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_net_common import ENV, OUT, facecast, free_port, serve, stream_file  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--restarts", type=int, default=2)
    ap.add_argument("--kill-after", type=float, default=4.0)
    ap.add_argument("--down", type=float, default=1.0)
    args = ap.parse_args(argv)

    path = stream_file(2.0, 0.5)
    endpoint = f"tcp://127.0.0.1:{free_port()}"
    runs = args.restarts + 1
    frames = 100000                           # the player is stopped with SIGTERM, as a user would
    proc, _ = serve(path, endpoint)
    player = subprocess.Popen(facecast("play", "--connect", endpoint, "--json", "--frames", frames,
                                       "--cache", OUT / "net-player-cache", "-o", OUT / "net-restart.mp4",
                                       "--timeout", 600),
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)
    while True:                               # the kill timer starts at the player's first frame
        line = player.stderr.readline()
        if not line or "playing: first frame" in line:
            break
    starts = [time.time()]
    for _ in range(args.restarts):
        time.sleep(max(0.0, starts[-1] + args.kill_after - time.time()))
        proc.kill()
        proc.wait()
        time.sleep(args.down)
        proc, _ = serve(path, endpoint)
        starts.append(time.time())          # the new publisher has bound its socket
    time.sleep(args.kill_after)               # play the last publisher's stream a while
    player.terminate()
    out, err = player.communicate(timeout=60)
    proc.kill()
    proc.wait()
    if player.returncode != 0:
        print(err, file=sys.stderr)
    r = json.loads(out.strip().splitlines()[-1]) if out.strip() else {}
    firsts = r.get("session_first_wall", [])
    result = {
        "player_exit_status": player.returncode, "frames": r.get("frames"),
        "publisher_runs": runs, "sessions_seen": r.get("sessions"),
        # From each new publisher's bind to the player's first decoded frame of its session:
        # ZeroMQ's reconnection (100 ms interval) plus the wait for an intra packet.
        "resume_s": [round(f - s, 3) for f, s in zip(firsts[1:], starts[1:])],
        "concealed_frames": r.get("concealed_frames"), "malformed": r.get("malformed"),
        "latency_ms_p50": r.get("latency_ms_p50"), "latency_ms_p99": r.get("latency_ms_p99"),
        "machine": "shared 2-core machine, loaded by other jobs",
    }
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "net_restart.json").write_text(json.dumps(result, indent=1))
    print(json.dumps(result))
    return 0 if player.returncode == 0 and r.get("sessions") == runs else 1


if __name__ == "__main__":
    sys.exit(main())
