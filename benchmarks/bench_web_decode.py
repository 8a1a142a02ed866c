"""The browser's decoder (web/static/bitstream.js) against the Python reference, on a 2 kbit/s stream.

A held-out GRID clip is encoded at 2 kbit/s (``facecast encode --kbps 2 --intra 0.5
--frames-per-packet 1``, cached in out/bench/) by the 100-clip codec model; then the same
stream file is split and decoded, start to end, by the JS decoder in headless Chromium
(web/static served from 127.0.0.1) and by ``codec.bitstream.Decoder``. Prints, per
decoder, packets/s and µs per frame (medians of ``--runs`` runs of ``--passes`` passes
over the stream), and whether the two decoded every frame to the same binary64 values.

    python benchmarks/bench_web_decode.py [--model out/bench/wire-m100-codec.fcm]
        [--clip pbai4n] [--stream FILE.fcs] [--passes 200] [--runs 5]

Timings are wall-clock on whatever else the machine runs (the JSON says its load average).
"""

from __future__ import annotations

import argparse
import json
import os
import struct
import subprocess
import sys
import time
from pathlib import Path

from _common import CORPUS, OUT, ROOT, median, need_corpus

sys.path.insert(0, str(ROOT / "tests"))
from page_server import PageServer  # noqa: E402   (the tests' loopback server for web/static)

CHROMIUM = Path("/usr/bin/chromium")
ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking",
        "--disable-component-update", "--disable-sync", "--no-first-run"]
DEFAULT_MODEL = OUT / "wire-m100-codec.fcm"


# In the page: split the file, decode it `passes` times (a fresh decoder each), time each run.
JS = r"""
async ([fileHex, model, passes, runs]) => {
  const B = await import('/static/bitstream.js');
  const file = Uint8Array.from(fileHex.match(/../g).map((x) => parseInt(x, 16)));
  const {header, packets} = B.splitStream(file);
  const decodeAll = () => {
    const dec = new B.Decoder(header, model);
    let frames = 0;
    for (const p of packets) frames += dec.decode(p).length;
    return frames;
  };
  for (let i = 0; i < 100; i++) decodeAll();                 // warm the JIT
  const times = [];
  let frames = 0;
  for (let r = 0; r < runs; r++) {
    const t0 = performance.now();
    frames = 0;
    for (let i = 0; i < passes; i++) frames += decodeAll();
    times.push(performance.now() - t0);
  }
  // one pass's frames, as float64 bytes in hex, for the comparison with Python
  const dec = new B.Decoder(header, model);
  const hex = (a) => Array.from(new Uint8Array(Float64Array.from(a).buffer),
                                (x) => x.toString(16).padStart(2, '0')).join('');
  const out = [];
  for (const p of packets) for (const f of dec.decode(p)) out.push([String(f.pts), hex(f.pose), hex(f.c)]);
  return {times, frames, packets: packets.length, decoded: out};
}
"""


def encode_clip(model_path: Path, corpus: Path, clip: str, kbps: float) -> Path:
    """The clip encoded as ``facecast encode --kbps K --intra 0.5 --frames-per-packet 1`` (cached)."""
    path = OUT / f"web-decode-{model_path.stem}-{clip}-{kbps:g}kbps.fcs"
    if not path.exists():
        need_corpus(corpus)
        OUT.mkdir(parents=True, exist_ok=True)
        subprocess.run([sys.executable, "-m", "facecast", "encode", str(model_path), str(corpus), "--clip", clip,
                        "-o", str(path), "--kbps", str(kbps), "--intra", "0.5", "--frames-per-packet", "1"],
                       check=True, stdout=subprocess.DEVNULL)
    return path


def python_decode(header, packets, model, passes: int, runs: int) -> tuple[list[float], list]:
    from facecast.codec.bitstream import Decoder

    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        for _ in range(passes):
            dec = Decoder(header, model)
            for p in packets:
                dec.decode(p)
        times.append((time.perf_counter() - t0) * 1000)
    dec = Decoder(header, model)
    decoded = []
    for p in packets:
        for f in dec.decode(p):
            decoded.append([str(f.pts), struct.pack("<4d", *f.pose).hex(),
                            struct.pack(f"<{len(f.c)}d", *f.c).hex()])
    return times, decoded


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", default=str(DEFAULT_MODEL))
    ap.add_argument("--corpus", default=str(CORPUS))
    ap.add_argument("--clip", default="pbai4n", help="the clip encoded (default pbai4n, held out)")
    ap.add_argument("--kbps", type=float, default=2.0)
    ap.add_argument("--stream", default=None, help="a stream file to decode instead of encoding the clip")
    ap.add_argument("--passes", type=int, default=200, help="JS: decodes of the whole stream per run")
    ap.add_argument("--python-passes", type=int, default=5, help="Python: decodes of the whole stream per run")
    ap.add_argument("--runs", type=int, default=5)
    args = ap.parse_args(argv)
    from facecast.codec.bitstream import read_stream
    from facecast.model.modelio import load_model
    from playwright.sync_api import sync_playwright

    if not CHROMIUM.exists():
        sys.exit(f"benchmark needs {CHROMIUM} (Debian's chromium)")
    model_path = Path(args.model)
    model = load_model(model_path)
    stream = Path(args.stream) if args.stream else encode_clip(model_path, Path(args.corpus), args.clip, args.kbps)
    header, packets = read_stream(stream)
    js_model = {"modelId": model.model_id, "combinedVariances": [float(v) for v in model.combined_variances],
                "segmentVariances": [[float(v) for v in s] for s in (getattr(model, "segment_variances", None) or ())]}

    server = PageServer()
    try:
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=ARGS)
            page = browser.new_page()
            page.goto(server.url)
            js = page.evaluate(JS, [stream.read_bytes().hex(), js_model, args.passes, args.runs])
            version = browser.version
            browser.close()
    finally:
        server.close()
    py_times, py_decoded = python_decode(header, packets, model, args.python_passes, args.runs)

    n_packets, n_frames = len(packets), len(py_decoded)
    seconds = n_frames * header.rate.denominator / header.rate.numerator

    def rates(times_ms, passes):
        ms = median(times_ms)
        return {"packets_per_s": round(n_packets * passes / (ms / 1000)),
                "us_per_packet": round(ms * 1000 / (n_packets * passes), 2),
                "us_per_frame": round(ms * 1000 / (n_frames * passes), 2),
                "realtime_factor": round(seconds * passes / (ms / 1000)),
                "run_ms": [round(t, 1) for t in times_ms], "passes_per_run": passes}

    result = {
        "stream": str(stream.relative_to(ROOT) if stream.is_relative_to(ROOT) else stream),
        "model": str(model_path), "version": header.version, "n_c": header.n_c,
        "packets": n_packets, "frames": n_frames, "stream_seconds": seconds,
        "packet_kbps": round(sum(map(len, packets)) * 8 / seconds / 1000, 3),
        "js": rates(js["times"], args.passes), "python": rates(py_times, args.python_passes),
        "identical": js["decoded"] == py_decoded,
        "chromium": version, "load_average": [round(x, 2) for x in os.getloadavg()],
        "note": "wall clock, medians of runs; a fresh decoder for each pass over the stream",
    }
    result["js_over_python"] = round(result["python"]["us_per_frame"] / result["js"]["us_per_frame"], 1)
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "web_decode.json").write_text(json.dumps(result, indent=1))
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
