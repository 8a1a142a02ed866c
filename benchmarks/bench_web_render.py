"""The browser renderer (web/static/render_gl.js, render_2d.js) in headless Chromium with
software GL (SwiftShader): frames/s and ms per frame, and the face PSNR against the Python
renderer.

The model is a GRID model of clips 1-100 (default out/bench/scale/build-100x1-memory.fcm),
compacted in memory to the codec model a browser receives. Three held-out clips (101-103)
are projected, encoded at --kbps and decoded, as a receiver gets them. In the page, each
renderer draws the decoded frames in a loop at the clips' size (360x288) and at 2x (the
pose scaled by 2 on a 720x576 canvas); the time of render() plus finish() (which waits
for the GPU) is taken per frame, decoding excluded. The CPU stages (reference texture,
geometry) are timed alone too, since they run on the CPU in both renderers. Every
--psnr-every'th frame is read back at 1x and compared with player/renderers.py's render
on the pixels where the Python renderer drew the face.

    python benchmarks/bench_web_render.py [--model M.fcm] [--clips 3] [--kbps 2] [--frames 100]
    python benchmarks/bench_web_render.py --synthetic      # the synthetic talker, no corpus
    python benchmarks/bench_web_render.py --synthetic --segments   # its mam model, in full

With --segments the model is a multi-segment one (mam), sent in full (a codec model keeps
no segments), and each frame carries its open segments' weights, projected from the clip.

Loopback only (127.0.0.1). Prints one JSON object.
"""

from __future__ import annotations

import argparse
import base64
import json
import platform
import sys
import tempfile
from pathlib import Path

import numpy as np
from _common import CORPUS, ROOT, median, need_corpus

sys.path.insert(0, str(ROOT / "tests"))
from page_server import PageServer  # noqa: E402   (the tests' loopback server for web/static)

CHROMIUM = Path("/usr/bin/chromium")
ARGS = ["--no-sandbox", "--disable-background-networking", "--disable-component-update",
        "--disable-sync", "--no-first-run", "--use-gl=angle", "--use-angle=swiftshader",
        "--enable-unsafe-swiftshader"]

TIME_JS = """async ([frames, width, height, scale, kind, n]) => {
  const { readModelFile } = await import('/static/modelfile.js');
  const fmod = await import('/static/facemodel.js');
  const { createRenderer } = await import('/static/render_gl.js');
  if (!window.benchModel) {
    const buf = await (await fetch('/files/model.fcm')).arrayBuffer();
    const t0 = performance.now();
    window.benchModel = await fmod.faceModelOf(await readModelFile(buf));
    window.benchLoadMs = performance.now() - t0;
  }
  const fm = window.benchModel;
  const fr = frames.map((f) => ({ pts: f.pts, pose: Float64Array.from(f.pose, (v) => v * scale),
                                  c: Float64Array.from(f.c),
                                  segments: (f.segments || []).map((w) => w && Float64Array.from(w)) }));
  const canvas = document.createElement('canvas');
  const r = createRenderer(canvas, fm, { width: width * scale, height: height * scale, force2d: kind === '2d' });
  for (let i = 0; i < 5; i++) { r.render(fr[i % fr.length]); r.finish(); }
  const ms = [];
  for (let i = 0; i < n; i++) {
    const t0 = performance.now();
    r.render(fr[i % fr.length]);
    r.finish();
    ms.push(performance.now() - t0);
  }
  // the CPU stages alone
  const tex = []; const geo = []; const state = {}; let out = null;
  for (let i = 0; i < Math.min(n, 50); i++) {
    const f = fr[i % fr.length];
    let t0 = performance.now(); out = fmod.faceTexture(fm, f.c, out); tex.push(performance.now() - t0);
    t0 = performance.now(); fmod.frameGeometry(fm, f.pose, f.c, width * scale, height * scale, state); geo.push(performance.now() - t0);
  }
  return { kind: r.kind, ms, tex, geo, loadMs: window.benchLoadMs };
}"""

PIXELS_JS = """async ([frames, width, height, kind]) => {
  const { createRenderer } = await import('/static/render_gl.js');
  const fm = window.benchModel;
  const r = createRenderer(document.createElement('canvas'), fm, { width, height, force2d: kind === '2d' });
  return frames.map((f) => {
    r.render({ pts: f.pts, pose: Float64Array.from(f.pose), c: Float64Array.from(f.c),
               segments: (f.segments || []).map((w) => w && Float64Array.from(w)) });
    const px = r.readPixels();
    let s = '';
    for (let i = 0; i < px.length; i += 0x8000) s += String.fromCharCode.apply(null, px.subarray(i, i + 0x8000));
    return btoa(s);
  });
}"""


def psnr(a, b, mask) -> float:
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64))[mask] ** 2))
    return float("inf") if mse == 0 else float(10 * np.log10(255.0 ** 2 / mse))


def decoded_clips(model, corpus, kbps: float):
    """[(clip name, (h, w), [FrameParams])] of every clip of ``corpus``, encoded and decoded."""
    from facecast.model.clips import clip_params
    from facecast.net.loopback import encode, reference_decode

    from facecast.params import FrameParams

    out = []
    for cp in clip_params(model, corpus, keep_images=True):
        header, packets = encode(model, cp.sequence.pose, cp.sequence.c, kbps=kbps)
        vectors = reference_decode(header, packets, model)
        frames = [FrameParams(int(p), v[:4], v[4:]) for p, v in sorted(vectors.items())]
        out.append((cp.clip.name, cp.images[0].shape[:2], frames))
    return out


def segment_clips(model, corpus):
    """Like decoded_clips, but (pose, c) projected, not coded, and each frame with its open
    segments' weights (the bitstream's own segment coding is not what is measured here)."""
    from facecast.model.clips import clip_params
    from facecast.model.combined import project
    from facecast.model.segments import is_open, segment_weights

    from facecast.params import FrameParams

    out = []
    for cp in clip_params(model, corpus, keep_images=True):
        frames = []
        for k, (image, lm) in enumerate(zip(cp.images, cp.landmarks)):
            pose, c = project(model, image, lm)
            frames.append(FrameParams(k, pose, c, tuple(segment_weights(model, image, lm, pose, c,
                                                                       is_open(model, lm)))))
        out.append((cp.clip.name, cp.images[0].shape[:2], frames))
    return out


def frame_json(f) -> dict:
    return {"pts": int(f.pts), "pose": [float(v) for v in f.pose], "c": [float(v) for v in f.c],
            "segments": [None if w is None else [float(v) for v in w] for w in f.segments]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--corpus", default=str(CORPUS))
    ap.add_argument("--model", default=str(ROOT / "out" / "bench" / "scale" / "build-100x1-memory.fcm"))
    ap.add_argument("--clips", type=int, default=3, help="held-out clips, from clip 101 on")
    ap.add_argument("--kbps", type=float, default=2.0)
    ap.add_argument("--frames", type=int, default=100, help="frames timed per renderer and scale")
    ap.add_argument("--psnr-every", type=int, default=5)
    ap.add_argument("--synthetic", action="store_true", help="the synthetic talker instead of GRID")
    ap.add_argument("--segments", action="store_true", help="with --synthetic: a mam model and its segments")
    args = ap.parse_args()
    if not CHROMIUM.exists():
        raise SystemExit(f"benchmark needs Debian's chromium at {CHROMIUM}")
    from facecast.corpus.reader import Corpus, open_corpus
    from facecast.model.compact import compact_arrays
    from facecast.model.modelfile import write_model_file
    from facecast.model.modelio import load_model, save_model
    from facecast.player.renderers import face_mask, renderers
    from playwright.sync_api import sync_playwright

    tmp = Path(tempfile.mkdtemp(prefix="bench-web-render-"))
    if args.synthetic:
        from facecast.corpus.synthetic import write_synthetic_corpus
        from facecast.model.build import build_model

        corpus = open_corpus(write_synthetic_corpus(tmp / "corpus", n_clips=4, n_frames=30, progress=False))
        built, _ = build_model(Corpus(corpus.root, corpus.clips[:3]), variance=0.95, progress=False,
                               segments="mam" if args.segments else "whole")
        save_model(built, tmp / "model.fcm")
        source = load_model(tmp / "model.fcm")
        held_out = Corpus(corpus.root, corpus.clips[3:4])
        kbps = max(args.kbps, 16.0)
    else:
        corpus = open_corpus(need_corpus(Path(args.corpus)))
        source = load_model(args.model)
        held_out = Corpus(corpus.root, corpus.clips[100:100 + args.clips])
        kbps = args.kbps
    if args.segments:
        if not args.synthetic:
            raise SystemExit("--segments needs --synthetic")
        model = source
        clips = segment_clips(model, held_out)
        (tmp / "codec.fcm").write_bytes((tmp / "model.fcm").read_bytes())
    else:
        meta, arrays = compact_arrays(source)
        write_model_file(tmp / "codec.fcm", meta, arrays)
        model = load_model(tmp / "codec.fcm")
        clips = decoded_clips(model, held_out, kbps)
    size = clips[0][1]
    all_frames = [f for _, _, frames in clips for f in frames]

    files = {"model.fcm": (tmp / "codec.fcm").read_bytes()}
    server = PageServer(files=files)
    result = {"benchmark": "web_render", "model": "synthetic" if args.synthetic else args.model,
              "segments": [s.name for s in getattr(model, "segments", ())],
              "frames_with_open_segments": sum(any(w is not None for w in f.segments) for f in all_frames),
              "codec_model_id": model.model_id, "kbps": kbps, "canvas": [size[1], size[0]],
              "held_out_clips": [name for name, _, _ in clips], "frames_timed": args.frames,
              "machine": f"{platform.machine()}, 2 cores shared with other jobs (timings under load)",
              "gl": "headless Chromium, ANGLE on SwiftShader (software)"}
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=str(CHROMIUM), args=ARGS)
            page = browser.new_page()
            page.set_default_timeout(600_000)
            page.goto(server.url)
            result["renderer_info"] = page.evaluate("""() => { const g = document.createElement('canvas').getContext('webgl2');
              const d = g && g.getExtension('WEBGL_debug_renderer_info');
              return g ? (d ? g.getParameter(d.UNMASKED_RENDERER_WEBGL) : 'webgl2') : null; }""")
            payload = [frame_json(f) for f in all_frames]
            timing = {}
            for kind in ("webgl2", "2d"):
                for scale in (1, 2):
                    res = page.evaluate(TIME_JS, [payload, size[1], size[0], scale, kind, args.frames])
                    assert res["kind"] == kind, res["kind"]
                    ms = median(res["ms"])
                    timing[f"{kind}_{scale}x"] = {
                        "canvas": [size[1] * scale, size[0] * scale],
                        "ms_per_frame_median": round(ms, 3),
                        "ms_per_frame_p90": round(float(np.percentile(res["ms"], 90)), 3),
                        "fps": round(1000.0 / ms, 1),
                        "cpu_texture_ms_median": round(median(res["tex"]), 3),
                        "cpu_geometry_ms_median": round(median(res["geo"]), 3)}
                    result["model_load_ms"] = round(res["loadMs"], 1)
            result["timing"] = timing
            python = renderers.get("model")
            quality = {}
            for kind in ("webgl2", "2d"):
                per_clip = {}
                for name, csize, frames in clips:
                    chosen = frames[:: args.psnr_every]
                    got = page.evaluate(PIXELS_JS, [[frame_json(f) for f in chosen], csize[1], csize[0], kind])
                    values = []
                    for f, b in zip(chosen, got):
                        image = np.frombuffer(base64.b64decode(b), np.uint8).reshape(csize + (4,))[..., :3]
                        expected = python.render(model, f, np.full(csize + (3,), 128, np.uint8))
                        values.append(psnr(image, expected, face_mask(model, f, csize)))
                    finite = [v for v in values if np.isfinite(v)]
                    per_clip[name] = {"frames": len(values), "identical_frames": len(values) - len(finite),
                                      "face_psnr_db_min": round(min(finite), 2) if finite else "inf",
                                      "face_psnr_db_mean": round(float(np.mean(finite)), 2) if finite else "inf"}
                quality[kind] = per_clip
            result["face_psnr_vs_python"] = quality
            browser.close()
    finally:
        server.close()
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
