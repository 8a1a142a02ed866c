"""What a receiver joining a broadcast of a full model fetches, and how soon it plays (issue 16, part 7).

For each ``--model`` (a full model file; default the 20- and the 100-clip GRID models under
out/bench, whichever exist), a held-out GRID clip is encoded with it at ``--kbps`` (one
frame a packet, a stream file cached under out/bench) and sent by the real command,
``facecast serve MODEL STREAM --bind tcp://127.0.0.1:* --loop``, three ways:

* ``codec, cold``: MODEL.codec.fcm removed first, so serve makes the codec model at its start;
* ``codec, warm``: serve reads the codec model it kept;
* ``full``: ``--full-model``, the file itself served (the behaviour before).

Each time a fresh receiver (``facecast play --connect EP --frames N --cache EMPTY --json``, its
own process) joins: **the bytes it fetched** (what lands in its model cache, which the model
service sends chunk by chunk: also ``model_requests``, the chunks served, from serve's
``--json``), **its time to the first frame** (play's ``first_frame_s``, from its start; and the
wall time from launching play), and serve's time from launch to bound (its start line). The
time such a fetch takes on a slower link is the bytes over the link rate (``fetch_s_at``,
request overhead left out: one 36-byte request per 256 KiB).

Then **the codec model's cost in quality**: ``--psnr-clips`` held-out clips, each encoded with
the full model at ``--kbps`` (one-pass, as serve does), decoded, and rendered with the full
model and with the codec model (whose decoder reads the same stream, renamed: the decoded
parameters are checked equal): face PSNR (facecast.model.regions, as ``eval codec``) of each,
and how far the two renders of the same parameters are apart (grey levels).

    python benchmarks/bench_net_join.py [--model out/bench/wire-m100.fcm ...] [--kbps 2]

Prints one JSON object and writes out/bench/net_join.json (or ``--out``).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import CORPUS, OUT, need_corpus  # noqa: E402
from bench_net_common import ENV, HELD_OUT_CLIP, facecast  # noqa: E402

DEFAULT_MODELS = (OUT / "serve-m20.fcm", OUT / "wire-m100.fcm")
LINK_MBPS = (1, 10, 100)


def stream_for(model: Path, clip: str, kbps: float) -> Path:
    """The held-out clip encoded with the full model, one frame a packet (cached)."""
    path = OUT / f"join-{model.stem}-{clip}-{kbps:g}kbps.fcs"
    if not path.exists():
        subprocess.run(facecast("encode", model, CORPUS, "--clip", clip, "-o", path, "--kbps", kbps,
                                "--frames-per-packet", 1), check=True, env=ENV,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return path


def start_serve(args: list) -> tuple[subprocess.Popen, dict, float]:
    """``facecast serve ...`` started; (process, its start line, seconds to it)."""
    t0 = time.monotonic()
    proc = subprocess.Popen(facecast("serve", *args), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=ENV)
    line = proc.stderr.readline()
    try:
        return proc, json.loads(line), time.monotonic() - t0
    except json.JSONDecodeError:
        proc.kill()
        raise SystemExit(f"serve did not start: {line}{proc.stderr.read()}")


def join(model: Path, stream: Path, frames: int, full: bool) -> dict:
    """Serve ``stream`` for ``model``, let one fresh receiver play ``frames``, and measure."""
    extra = ["--full-model"] if full else []
    proc, start, start_s = start_serve([model, stream, "--bind", "tcp://127.0.0.1:*", "--loop", "--json",
                                        *extra])
    try:
        with tempfile.TemporaryDirectory(prefix="facecast-join-") as cache:
            t0 = time.monotonic()
            run = subprocess.run(facecast("play", "--connect", start["bound"], "--frames", frames,
                                          "--cache", cache, "--json"),
                                 capture_output=True, text=True, env=ENV, timeout=300)
            wall = time.monotonic() - t0
            if run.returncode != 0:
                raise SystemExit(f"play failed ({run.returncode}): {run.stderr[-2000:]}")
            played = json.loads(run.stdout.strip().splitlines()[-1])
            fetched = sum(f.stat().st_size for f in Path(cache).glob("*.fcm"))
    finally:
        proc.terminate()
        out, _ = proc.communicate(timeout=20)
    served = json.loads(out.strip().splitlines()[-1]) if out.strip() else {}
    return {
        "served": start["model_served"], "model_id": start["model_id"],
        "stream_model_id": played["model_id"], "model_file_bytes": model.stat().st_size,
        "fetched_bytes": fetched, "fetched_mb": round(fetched / 1e6, 3),
        "model_requests": served.get("model_requests"),
        "fetch_s_at": {f"{r} Mbit/s": round(8 * fetched / (r * 1e6), 2) for r in LINK_MBPS},
        "serve_start_s": round(start_s, 3),
        "first_frame_s": played["first_frame_s"], "play_wall_s": round(wall, 3),
        "frames": played["frames"],
    }


def codec_psnr(model_path: Path, clips: int, kbps: float) -> dict:
    """Face PSNR of held-out clips coded with the full model, rendered by each model."""
    import numpy as np

    from facecast.codec.bitstream import Decoder
    from facecast.codec.encoder import encode_all
    from facecast.codec.ratecontrol import plan_stream
    from facecast.corpus.reader import held_out_corpus, open_corpus
    from facecast.model.clips import clip_params
    from facecast.model.combined import render
    from facecast.model.modelio import load_model
    from facecast.model.regions import ErrorPool
    from facecast.net.models import codec_model_path
    from facecast.net.publisher import named_for
    from facecast.net.loopback import source_of

    full = load_model(model_path)
    codec = load_model(codec_model_path(model_path))      # kept by the serve runs before
    pools = {"full": ErrorPool(), "codec": ErrorPool()}
    n_frames, max_param_diff, max_pixel_diff, pixels_differing = 0, 0.0, 0, 0
    corpus = held_out_corpus(full, open_corpus(CORPUS), clips)
    for item in clip_params(full, corpus, keep_images=True):
        seq = item.sequence
        settings = plan_stream(full, kbps, seq.rate, frames_per_packet=1)
        _, packets = encode_all(settings, seq.frames())
        by_full = _decode(Decoder(settings.header, full), packets)
        renamed = named_for(source_of(settings.header, packets), codec.model_id).header
        by_codec = _decode(Decoder(renamed, codec), packets)
        for i, frame in enumerate(seq.frames()):
            f, g = by_full.get(frame.pts), by_codec.get(frame.pts)
            if f is None:
                continue
            max_param_diff = max(max_param_diff, float(np.abs(f.c - g.c).max()),
                                 float(np.abs(f.pose - g.pose).max()))
            image, lm = item.images[i], item.landmarks[i]
            by_full_model = render(full, f.pose, f.c, image)
            by_codec_model = render(codec, g.pose, g.c, image)
            pools["full"].add(image, by_full_model, lm)
            pools["codec"].add(image, by_codec_model, lm)
            diff = np.abs(by_full_model.astype(np.int16) - by_codec_model.astype(np.int16))
            max_pixel_diff = max(max_pixel_diff, int(diff.max()))
            pixels_differing += int(np.count_nonzero(diff))
            n_frames += 1
    psnr = {k: round(p.psnr("face"), 4) for k, p in pools.items()}
    return {"clips": [c.name for c in corpus.clips], "frames": n_frames, "kbps": kbps,
            "psnr_full_db": psnr["full"], "psnr_codec_db": psnr["codec"],
            "psnr_drop_db": round(psnr["full"] - psnr["codec"], 4),
            "decoded_params_max_diff": max_param_diff,
            # the two renders of the same parameters, in grey levels over the whole frame
            "render_max_abs_diff": max_pixel_diff, "render_pixels_differing": pixels_differing}


def _decode(decoder, packets) -> dict:
    return {f.pts: f for p in packets for f in decoder.decode(bytes(p))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", action="append", type=Path, default=None,
                    help="a full model file (repeatable; default the out/bench 20- and 100-clip models)")
    ap.add_argument("--clip", default=HELD_OUT_CLIP, help="the held-out clip sent (default pbai4n)")
    ap.add_argument("--kbps", type=float, default=2.0)
    ap.add_argument("--frames", type=int, default=25, help="frames each receiver plays (default 25)")
    ap.add_argument("--psnr-clips", type=int, default=3, help="held-out clips for the PSNR (default 3)")
    ap.add_argument("--out", type=Path, default=OUT / "net_join.json")
    args = ap.parse_args()
    need_corpus()
    models = args.model or [m for m in DEFAULT_MODELS if m.exists()]
    if not models:
        raise SystemExit("no model: build one, e.g. facecast build ../shared/data/grid-s1 --clips 20 "
                         "-o out/bench/join-m20.fcm, and pass --model")
    result = {"kbps": args.kbps, "clip": args.clip, "link_rates_mbps": list(LINK_MBPS),
              "loadavg_start": list(os.getloadavg()), "models": {}}
    for model in models:
        stream = stream_for(model, args.clip, args.kbps)
        codec_file = Path(f"{model}.codec.fcm")
        codec_file.unlink(missing_ok=True)          # cold: serve makes it
        runs = {"codec_cold": join(model, stream, args.frames, full=False),
                "codec_warm": join(model, stream, args.frames, full=False),
                "full": join(model, stream, args.frames, full=True)}
        runs["psnr"] = codec_psnr(model, args.psnr_clips, args.kbps)
        result["models"][str(model)] = runs
        print(json.dumps({str(model): runs}), file=sys.stderr, flush=True)
    result["loadavg_end"] = list(os.getloadavg())
    OUT.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
