"""`facecast serve MODEL VIDEO`: time to the first message, and live tracking lag, quiet and loaded.

1. **Start.** ``facecast serve MODEL VIDEO --bind tcp://127.0.0.1:PORT`` started as a new
   user would (no ``OPENBLAS_NUM_THREADS`` or ``OMP_NUM_THREADS`` in its environment), a
   subscriber on loopback already connecting: seconds from the command's start to the
   first message received. Four conditions side by side, interleaved, ``--runs`` times
   each (medians): the tracker's matrices not kept yet (``cold``: ``MODEL.fit.npz``
   removed) or kept (``warm``), on the machine as it is (``quiet``) or with two busy
   processes beside it (``loaded``).
2. **Lag.** ``facecast serve MODEL VIDEO --loop --json`` for ``--lag-seconds`` (a GRID
   clip looped), quiet and loaded: the server's own capture-to-send delay per frame
   (p50/p99/max), the share of frames whose fit was cut short or skipped, and, seen
   from the subscriber, each packet's arrival against its place in the stream (one frame
   per packet: the envelope's counter over the clip's frame rate; ``arrival_ms``: the
   delay beyond the earliest packet's, p50/p99/max; it grows without bound when the
   server falls behind a paced source).

The load generator (``--load``) is two processes each running a pure-Python busy loop
(``python``: one core each, no BLAS of their own) or numpy 400x400 matmuls with
their default thread pools (``numpy``). The machine is shared: its load average before
each measurement is in the JSON.

``--checkout DIR`` (repeatable) runs the serve command from other checkouts (e.g. the
old code: ``git worktree add /tmp/old HEAD``), each laid out as the ``facecast`` package
through symlinks by its own pyproject's package-dir, interleaved run by run with each
other (and with the installed code if ``--checkout current`` is among them), so that
a machine whose load changes affects them alike; the model and its ``MODEL.aam.npz``
are the same. The old code has no matrix cache (cold and warm are alike) and ignored
``--loop`` for a video (its lag run ends with the clip, 3 s).

    python benchmarks/bench_serve_start.py [--runs 5] [--lag-seconds 20] [--load python]
    python benchmarks/bench_serve_start.py --checkout /tmp/old --checkout current
    python benchmarks/bench_serve_start.py --without-threadpoolctl [--blas-threads 1]

``--without-threadpoolctl`` hides threadpoolctl from the serve command (the BLAS pools are
then as the environment sets them: ``--blas-threads N`` sets ``OPENBLAS_NUM_THREADS``, the
documented setting, before numpy's import), to compare the two ways of limiting them. A
``--checkout`` may carry them for itself, to interleave the variants in one run:
``--checkout /tmp/new --checkout /tmp/new,no-threadpoolctl --checkout /tmp/new,no-threadpoolctl,blas=1``.

Prints one JSON object and writes out/bench/serve_start.json (or ``--out``).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import zmq

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import CORPUS, OUT, ROOT, median
from bench_net_common import HELD_OUT_CLIP, free_port

MODEL = OUT / "serve-m20.fcm"            # a whole-face model of the first 20 GRID clips
LOADS = {
    "python": "while True: pass",
    "numpy": "import numpy as np\na = np.random.rand(400, 400)\nwhile True: a @ a",
}
START_TIMEOUT_S = 300.0
# The serve command runs in an empty folder: ``python -m facecast`` from the checkout's root
# would import its facecast/ folder ahead of PYTHONPATH (``--checkout``).
RUN_DIR = tempfile.mkdtemp(prefix="facecast-bench-serve-")


def new_user_env(pythonpath: str | None = None) -> dict:
    """The environment of a user who set nothing: no BLAS thread settings."""
    env = {k: v for k, v in os.environ.items()
           if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")}
    if pythonpath:
        env["PYTHONPATH"] = pythonpath + os.pathsep + env.get("PYTHONPATH", "")
    return env


def package_of(checkout: Path) -> str:
    """A folder holding ``facecast`` laid out from ``checkout`` by its pyproject's package-dir."""
    text = (checkout / "pyproject.toml").read_text()
    block = text.split("[tool.setuptools.package-dir]", 1)[1].split("\n[", 1)[0]
    folder = Path(tempfile.mkdtemp(prefix="facecast-checkout-"))
    pkg = folder / "facecast"
    pkg.mkdir()
    for name, path in re.findall(r'^"([\w.]+)"\s*=\s*"([^"]+)"', block, re.MULTILINE):
        if name == "facecast":
            for item in (checkout / path).iterdir():
                (pkg / item.name).symlink_to(item)
        else:
            (pkg / name.split(".", 1)[1]).symlink_to(checkout / path)
    return str(folder)


def hiding_threadpoolctl() -> str:
    """A folder whose ``threadpoolctl`` fails to import, for the front of PYTHONPATH."""
    folder = Path(tempfile.mkdtemp(prefix="facecast-no-threadpoolctl-"))
    (folder / "threadpoolctl.py").write_text('raise ImportError("hidden by bench_serve_start")\n')
    return str(folder)


def ensure_model(model: Path) -> None:
    if model.exists():
        return
    model.parent.mkdir(parents=True, exist_ok=True)
    subprocess.run([sys.executable, "-m", "facecast", "build", str(CORPUS), "-o", str(model),
                    "--clips", "20", "--segments", "whole", "-q"], check=True)


class Load:
    """``n`` busy processes while in use."""

    def __init__(self, kind: str | None, n: int = 2):
        self.kind, self.n, self.procs = kind, n, []

    def __enter__(self):
        if self.kind:
            self.procs = [subprocess.Popen([sys.executable, "-c", LOADS[self.kind]],
                                           env=new_user_env()) for _ in range(self.n)]
            time.sleep(0.5)              # running before the measured command starts
        return self

    def __exit__(self, *exc):
        for p in self.procs:
            p.kill()
            p.wait()


def serve_command(model: Path, video: Path, port: int, *extra) -> list[str]:
    return [sys.executable, "-m", "facecast", "serve", str(model), str(video),
            "--bind", f"tcp://127.0.0.1:{port}", *map(str, extra)]


def subscriber(ctx: zmq.Context, port: int) -> zmq.Socket:
    sub = ctx.socket(zmq.SUB)
    sub.setsockopt(zmq.RECONNECT_IVL, 10)      # retry every 10 ms until the server binds
    sub.setsockopt(zmq.SUBSCRIBE, b"")
    sub.setsockopt(zmq.LINGER, 0)
    sub.connect(f"tcp://127.0.0.1:{port}")
    return sub


def stop(proc: subprocess.Popen) -> tuple[str, str]:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        out, err = proc.communicate(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
    return out, err


def first_message(ctx, model: Path, video: Path, env: dict) -> dict:
    port = free_port()
    sub = subscriber(ctx, port)
    t0 = time.monotonic()
    proc = subprocess.Popen(serve_command(model, video, port, "--loop"), env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=RUN_DIR)
    try:
        got = sub.poll(int(START_TIMEOUT_S * 1000))
        seconds = time.monotonic() - t0
    finally:
        _out, err = stop(proc)
        sub.close()
    if not got:
        raise SystemExit(f"no message within {START_TIMEOUT_S} s: {err[-2000:]}")
    start = {}
    for line in err.splitlines():
        if line.startswith("{"):
            start = json.loads(line)
            break
    return {"first_message_s": round(seconds, 3), "fitting": start.get("fitting", "(old code)"),
            "source_file": start.get("source", "")}


def start_times(ctx, model: Path, video: Path, envs: dict, runs: int, load: str) -> dict:
    """{code: {condition: medians and runs}}, the codes and conditions interleaved."""
    cache = Path(str(model) + ".fit.npz")
    rows = {code: {f"{state}_{where}": [] for state in ("cold", "warm") for where in ("quiet", "loaded")}
            for code in envs}
    for _ in range(runs):
        for code, env in envs.items():
            for where in ("quiet", "loaded"):
                for state in ("cold", "warm"):
                    if state == "cold":
                        cache.unlink(missing_ok=True)
                    load_before = os.getloadavg()[0]
                    with Load(load if where == "loaded" else None):
                        r = first_message(ctx, model, video, env)
                    r["load_average_before"] = round(load_before, 2)
                    rows[code][f"{state}_{where}"].append(r)
    return {code: {key: {"first_message_s_median": round(median([r["first_message_s"] for r in rs]), 3),
                         "first_message_s": [r["first_message_s"] for r in rs],
                         "fitting": rs[-1]["fitting"],
                         "load_average_before": [r["load_average_before"] for r in rs]}
                   for key, rs in conditions.items()}
            for code, conditions in rows.items()}


def lag(ctx, model: Path, video: Path, env: dict, seconds: float, load: str | None) -> dict:
    import av
    from facecast.net import wire

    with av.open(str(video)) as container:
        fps = float(container.streams.video[0].average_rate or 25)
    port = free_port()
    sub = subscriber(ctx, port)
    load_before = os.getloadavg()[0]
    arrivals = []            # (arrival time, pts, fps)
    with Load(load):
        proc = subprocess.Popen(serve_command(model, video, port, "--loop", "--json"), env=env,
                                text=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                cwd=RUN_DIR)
        try:
            end = None
            deadline = time.monotonic() + START_TIMEOUT_S
            while time.monotonic() < (end or deadline):
                if not sub.poll(100):
                    if proc.poll() is not None:
                        break
                    continue
                frames = sub.recv_multipart()
                now = time.monotonic()
                msg = wire.parse_message(frames)
                if msg.envelope.kind == wire.PACKET:
                    end = end or now + seconds
                    # version 2: several packets a message, counted from its counter (a
                    # run is far below 2**16 packets, so no unwrapping is needed)
                    for i in range(len(msg.packets)):
                        arrivals.append((now, msg.envelope.counter + i, fps))
                elif msg.envelope.kind == wire.END:
                    break
        finally:
            out, _err = stop(proc)
            sub.close()
    report = {}
    for line in out.splitlines()[::-1]:
        if line.startswith("{"):
            report = json.loads(line).get("tracking", {})
            break
    result = {"load": load or "none", "load_average_before": round(load_before, 2),
              "frames_received": len(arrivals), "server": report}
    if arrivals:
        t = np.array([a[0] - a[1] / a[2] for a in arrivals])
        late = (t - t.min()) * 1000
        # After the first 2 s: the first frame needs the detector (0.15-0.5 s) and the
        # frames behind it catch up; then the steady state.
        steady = late[np.array([a[0] for a in arrivals]) >= arrivals[0][0] + 2.0]
        result.update(arrival_ms_p50=round(float(np.percentile(late, 50)), 1),
                      arrival_ms_p99=round(float(np.percentile(late, 99)), 1),
                      arrival_ms_max=round(float(late.max()), 1),
                      arrival_ms_last=round(float(late[-1]), 1),
                      seconds_received=round(arrivals[-1][0] - arrivals[0][0], 2))
        if len(steady):
            result.update(arrival_ms_p99_after_2s=round(float(np.percentile(steady, 99)), 1),
                          arrival_ms_max_after_2s=round(float(steady.max()), 1))
    return result


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", type=Path, default=MODEL)
    ap.add_argument("--clip", default=HELD_OUT_CLIP, help="the GRID clip served (held out)")
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--lag-seconds", type=float, default=20.0)
    ap.add_argument("--load", choices=sorted(LOADS), default="python")
    ap.add_argument("--checkout", action="append", default=None,
                    help="run serve from this checkout (e.g. the old commit's worktree); "
                         "repeatable, 'current' for the installed code")
    ap.add_argument("--blas-threads", type=int, default=None,
                    help="set OPENBLAS_NUM_THREADS for the serve command (the documented setting)")
    ap.add_argument("--without-threadpoolctl", action="store_true",
                    help="hide threadpoolctl from the serve command")
    ap.add_argument("--skip-start", action="store_true")
    ap.add_argument("--skip-lag", action="store_true")
    ap.add_argument("--out", default="serve_start.json")
    args = ap.parse_args(argv)
    ensure_model(args.model)
    video = CORPUS / "video" / f"{args.clip}.mpg"
    envs = {}
    for code in args.checkout or ["current"]:
        where, *flags = code.split(",")
        hide = args.without_threadpoolctl or "no-threadpoolctl" in flags
        blas = next((f.split("=", 1)[1] for f in flags if f.startswith("blas=")), args.blas_threads)
        paths = [hiding_threadpoolctl()] if hide else []
        if where != "current":
            paths.append(package_of(Path(where)))
        env = new_user_env(os.pathsep.join(paths) or None)
        if blas is not None:
            env["OPENBLAS_NUM_THREADS"] = str(blas)
        envs[code] = env
    ctx = zmq.Context()
    which = "import facecast.net.publisher as p; print(p.__file__)"
    imported = {code: subprocess.run([sys.executable, "-c", which], env=env, cwd=RUN_DIR, check=True,
                                     capture_output=True, text=True).stdout.strip()
                for code, env in envs.items()}
    result = {"machine": "shared 2-core machine (other jobs may run: load averages below)",
              "code": {code: str(ROOT) if code.startswith("current") else code for code in envs},
              "publisher_imported_from": imported, "model": str(args.model), "clip": args.clip,
              "load_generator": f"2 processes: {args.load} ({LOADS[args.load]!r})",
              "OPENBLAS_NUM_THREADS": str(args.blas_threads) if args.blas_threads is not None
              else "unset",
              "threadpoolctl": "hidden" if args.without_threadpoolctl else "as installed"}
    if not args.skip_start:
        result["start"] = start_times(ctx, args.model, video, envs, args.runs, args.load)
    if not args.skip_lag:
        result["lag"] = {code: {where: lag(ctx, args.model, video, env, args.lag_seconds,
                                           args.load if where == "loaded" else None)
                                for where in ("quiet", "loaded")}
                         for code, env in envs.items()}
    ctx.term()
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / args.out).write_text(json.dumps(result, indent=1))
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
