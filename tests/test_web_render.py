"""The browser renderer (web/static: modelfile.js, facemodel.js, render_gl.js, render_2d.js,
interpolate.js) in headless Chromium, against the Python renderer and plugins.

The page is served from web/static by an http.server on 127.0.0.1 (ES modules need http);
models are written by the Python side and fetched by the page. The face of held-out clips,
decoded from a real bitstream, is rendered in the page and by player/renderers.py on the
same canvas, and compared on the pixels where the Python renderer drew the face. Needs
Debian's chromium and playwright (skipped when either is missing); the GRID test needs
../shared/data/grid-s1 (mark corpus).
"""

from __future__ import annotations

import base64
import functools
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from conftest import GRID_ROOT
from page_server import PageServer
from facecast.model.clips import clip_params
from facecast.model.compact import compact_arrays
from facecast.model.modelfile import write_model_file
from facecast.model.modelio import load_model, save_model
from facecast.model.warp import rasterise
from facecast.net.loopback import encode, reference_decode
from facecast.player.renderers import face_mask, padded_c, renderers

from facecast.params import FrameParams

CHROMIUM = Path("/usr/bin/chromium")
ARGS = ["--no-sandbox", "--disable-background-networking", "--disable-component-update",
        "--disable-sync", "--no-first-run", "--use-gl=angle", "--use-angle=swiftshader",
        "--enable-unsafe-swiftshader"]
MIN_PSNR = 40.0          # dB on the face pixels: the WebGL2 renderer's requirement (issue 15)
# The 2D fallback computes every step as the Python renderer does: most frames come out
# identical, the rest at 87.7 dB at worst on GRID and 89.3 dB on the synthetic talker
# (benchmarks/bench_web_render.py), so a bound far above the requirement.
MIN_PSNR_2D = 70.0
N_FRAMES = 6             # held-out frames per model (synthetic)


@pytest.fixture(scope="module", autouse=True)
def browser_available():
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} is missing (Debian's chromium, installed by .ci/run)")
    pytest.importorskip("playwright.sync_api", reason="playwright is not installed")


@pytest.fixture(scope="module")
def page():
    """A page of the local server in headless Chromium (software GL); files to fetch go in
    ``page.files``."""
    from playwright.sync_api import sync_playwright

    files: dict[str, bytes] = {}
    server = PageServer(files=files)
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=str(CHROMIUM), args=ARGS)
            pg = browser.new_page()
            pg.set_default_timeout(120_000)
            errors = []
            pg.on("pageerror", lambda e: errors.append(str(e)))
            pg.goto(server.url)
            pg.files = files
            yield pg
            assert not errors, errors
            browser.close()
    finally:
        server.close()


RENDER_JS = """async ([name, frames, width, height, force2d]) => {
  const { readModelFile } = await import('/static/modelfile.js');
  const { faceModelOf } = await import('/static/facemodel.js');
  const { createRenderer } = await import('/static/render_gl.js');
  const buf = await (await fetch('/files/' + name)).arrayBuffer();
  const fm = await faceModelOf(await readModelFile(buf));
  const canvas = document.createElement('canvas');
  const r = createRenderer(canvas, fm, { width, height, force2d });
  const out = [];
  for (const f of frames) {
    r.render({ pts: f.pts, pose: Float64Array.from(f.pose), c: Float64Array.from(f.c),
               segments: (f.segments || []).map((s) => s && Float64Array.from(s)) });
    const px = r.readPixels();
    let s = '';
    for (let i = 0; i < px.length; i += 0x8000) s += String.fromCharCode.apply(null, px.subarray(i, i + 0x8000));
    out.push(btoa(s));
  }
  return { kind: r.kind, width: r.width, height: r.height, frames: out };
}"""


def render_in_page(page, name: str, model_bytes: bytes, frames: list[FrameParams], size, force2d=False):
    """Render ``frames`` in the page: (kind, [(h, w, 3) uint8])."""
    page.files[name] = model_bytes
    h, w = size
    payload = [{"pts": int(f.pts), "pose": [float(v) for v in f.pose], "c": [float(v) for v in f.c],
                "segments": [None if s is None else [float(v) for v in s] for s in f.segments]}
               for f in frames]
    res = page.evaluate(RENDER_JS, [name, payload, w, h, force2d])
    out = [np.frombuffer(base64.b64decode(b), np.uint8).reshape(res["height"], res["width"], 4)[..., :3]
           for b in res["frames"]]
    return res["kind"], out


def python_render(model, frame: FrameParams, size) -> np.ndarray:
    return renderers.get("model").render(model, frame, np.full(size + (3,), 128, np.uint8))


def face_psnr(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float:
    err = (a.astype(np.float64) - b.astype(np.float64))[mask]
    mse = float(np.mean(err ** 2))
    return float("inf") if mse == 0 else 10 * np.log10(255.0 ** 2 / mse)


def decoded_frames(model, corpus, n_frames: int, kbps: float = 4.0) -> tuple[list[FrameParams], tuple]:
    """The first ``n_frames`` frames of the corpus's first clip, projected, encoded and
    decoded (what a receiver renders), and the clip's (h, w)."""
    clip = next(clip_params(model, corpus, keep_images=True))
    seq = clip.sequence
    header, packets = encode(model, seq.pose, seq.c, kbps=kbps)
    vectors = reference_decode(header, packets, model)
    frames = [FrameParams(int(p), v[:4], v[4:]) for p, v in sorted(vectors.items())[:n_frames]]
    return frames, clip.images[0].shape[:2]


def _file_bytes(path) -> bytes:
    return Path(path).read_bytes()


@pytest.fixture(scope="module")
def model_files(model, tmp_path_factory):
    """The default synthetic model saved in full and as a codec model: {form: (bytes, loaded)}."""
    folder = tmp_path_factory.mktemp("web-render")
    full = folder / "talker.fcm"
    save_model(model, full)
    codec = folder / "talker.codec.fcm"
    meta, arrays = compact_arrays(model)
    write_model_file(codec, meta, arrays)
    return {"full": (_file_bytes(full), load_model(full)), "codec": (_file_bytes(codec), load_model(codec))}


@pytest.fixture(scope="module")
def held_out(loaded, held_out_corpus):
    frames, size = decoded_frames(loaded, held_out_corpus, N_FRAMES, kbps=16.0)
    assert len(frames[0].c) >= 3       # the stream carries appearance, not just a pose
    return frames, size


# ---------------------------------------------------------------- renders agree with Python


@pytest.mark.parametrize("form", ["codec", "full"])
@pytest.mark.parametrize("force2d", [False, True], ids=["webgl2", "2d"])
def test_browser_render_matches_the_python_renderer(page, model_files, held_out, form, force2d):
    data, loaded = model_files[form]
    frames, size = held_out
    kind, images = render_in_page(page, f"{form}.fcm", data, frames, size, force2d)
    assert kind == ("2d" if force2d else "webgl2")
    for frame, image in zip(frames, images):
        expected = python_render(loaded, frame, size)
        mask = face_mask(loaded, frame, size)
        assert mask.sum() > 1000
        assert face_psnr(image, expected, mask) >= (MIN_PSNR_2D if force2d else MIN_PSNR)
        # off the face: the grey the Python player draws on
        assert np.array_equal(image[~mask], expected[~mask])


def test_a_stream_shorter_than_the_model_and_an_off_canvas_face(page, model_files, held_out):
    data, loaded = model_files["codec"]
    frames, size = held_out
    short = FrameParams(0, frames[0].pose, frames[0].c[:3])
    away = FrameParams(1, np.array([frames[0].pose[0], frames[0].pose[1], -500.0, -500.0]), frames[0].c)
    _, images = render_in_page(page, "codec.fcm", data, [short, away], size)
    mask = face_mask(loaded, short, size)
    assert face_psnr(images[0], python_render(loaded, short, size), mask) >= MIN_PSNR
    assert np.all(images[1] == 128)


def test_the_rasteriser_covers_exactly_the_pixels_cv2_covers(page, model):
    """facemodel.js rasterise against model/warp.py rasterise (cv2.fillConvexPoly) on posed
    and randomly jittered meshes, some partly off the window: identical index maps."""
    rng = np.random.default_rng(3)
    ref = model.reference
    cases = []
    for k in range(12):
        scale = rng.uniform(0.6, 2.5)
        pts = ref.points * scale + rng.normal(0, 1.5, ref.points.shape) + rng.uniform(-20, 20, 2)
        w, h = int(rng.integers(40, 260)), int(rng.integers(40, 260))
        cases.append((pts, w, h, int(rng.integers(-10, 10)), int(rng.integers(-10, 10))))
    got = page.evaluate("""async (cases) => {
      const { rasterise } = await import('/static/facemodel.js');
      return cases.map(([pts, tri, w, h, x0, y0]) =>
        Array.from(rasterise(Float64Array.from(pts), Int32Array.from(tri), w, h, x0, y0)));
    }""", [[p.ravel().tolist(), ref.triangles.ravel().tolist(), w, h, x0, y0] for p, w, h, x0, y0 in cases])
    for (pts, w, h, x0, y0), index in zip(cases, got):
        expected = rasterise(pts, ref.triangles, (h, w), (x0, y0))
        np.testing.assert_array_equal(np.array(index).reshape(h, w), expected)


def test_the_bicubic_is_cv2_remaps(page):
    """render_2d.js remapCubic against cv2.remap (INTER_CUBIC, constant border) at random
    positions, the border and beyond it included: the same bytes."""
    import cv2

    rng = np.random.default_rng(0)
    tex = cv2.GaussianBlur(rng.integers(0, 256, (40, 50, 4), dtype=np.uint8), (5, 5), 1.0)
    mx = rng.uniform(-4, 54, 3000).astype(np.float32)
    my = rng.uniform(-4, 44, 3000).astype(np.float32)
    mx[:40], my[:40] = np.arange(40, dtype=np.float32), np.arange(40, dtype=np.float32)  # whole pixels
    expected = cv2.remap(tex, mx[None], my[None], cv2.INTER_CUBIC, borderMode=cv2.BORDER_CONSTANT)[0]
    got = page.evaluate("""async ([tex, mx, my]) => {
      const { remapCubic } = await import('/static/render_2d.js');
      const src = Uint8Array.from(tex); const out = new Uint8Array(4 * mx.length);
      for (let i = 0; i < mx.length; i++) remapCubic(src, 50, 40, Math.fround(mx[i]), Math.fround(my[i]), out, 4 * i, true);
      return Array.from(out);
    }""", [tex.ravel().tolist(), mx.tolist(), my.tolist()])
    np.testing.assert_array_equal(np.array(got, np.uint8).reshape(-1, 4), expected)


def test_the_reference_texture_is_the_python_one(page, model_files, held_out):
    """faceTexture (mean + basis c, rounded, edge ring from the 5x5 chamfer's nearest pixel)
    against model/combined.py Renderer.texture."""
    data, loaded = model_files["codec"]
    frames, _ = held_out
    page.files["codec.fcm"] = data
    got = page.evaluate("""async (c) => {
      const { readModelFile } = await import('/static/modelfile.js');
      const fm = await (await import('/static/facemodel.js')).faceModelOf(
        await readModelFile(await (await fetch('/files/codec.fcm')).arrayBuffer()));
      const { faceTexture } = await import('/static/facemodel.js');
      return Array.from(faceTexture(fm, Float64Array.from(c)));
    }""", [float(v) for v in frames[2].c])
    h, w = loaded.reference.size
    tex = np.array(got, np.uint8).reshape(h, w, 4)
    expected = loaded.renderer.texture(padded_c(loaded, frames[2].c))
    assert np.abs(tex[..., :3].astype(int) - expected).max() <= 1
    assert np.mean(tex[..., :3] != expected) < 1e-3


# ---------------------------------------------------------------- the background plate


def test_plate_compositing_agrees_with_the_numpy_reference(page, model, held_out, tmp_path):
    from facecast.model.plate import Plate, composite, feather_alpha, read_plate

    frames, size = held_out
    h, w = size
    rng = np.random.default_rng(5)
    yy, xx = np.mgrid[0:h, 0:w]
    image = np.stack([xx * 255 // w, yy * 255 // h, (xx + yy) % 256], axis=-1).astype(np.uint8)
    image = np.clip(image.astype(int) + rng.integers(-20, 20, image.shape), 0, 255).astype(np.uint8)
    plate = Plate(image, feather_alpha(model.reference), "syn000", 0)
    meta, arrays = compact_arrays(model, plate=plate)
    path = tmp_path / "plate.fcm"
    write_model_file(path, meta, arrays)
    loaded = load_model(path)
    plate = read_plate(meta, arrays, loaded.reference.n_pixels, str(path))
    for force2d in (False, True):
        kind, images = render_in_page(page, "plate.fcm", path.read_bytes(), frames[:3], (h + 40, w + 40), force2d)
        for frame, got in zip(frames[:3], images):
            assert got.shape == (h, w, 3)           # the plate's size, not the size asked for
            expected = composite(loaded, plate, frame.pose, padded_c(loaded, frame.c), plate.image)
            mask = face_mask(loaded, frame, size)
            assert face_psnr(got, expected, mask) >= MIN_PSNR, kind
            assert np.array_equal(got[~mask], image[~mask])        # off the face: the plate itself


# ---------------------------------------------------------------- interpolators


INTERP_JS = """async ([name, times, values, query]) => {
  const { interpolateVectors, interpolators } = await import('/static/interpolate.js');
  const vec = interpolateVectors(name, times, values.map((r) => Float64Array.from(r)), query).map((r) => Array.from(r));
  const frames = times.map((t, i) => ({ pts: t, pose: Float64Array.from(values[i].slice(0, 4)),
    c: Float64Array.from(values[i].slice(4)), segments: [i] }));
  const viaFrames = query.map((q) => { const f = interpolators[name](frames, q);
    return [Array.from(f.pose).concat(Array.from(f.c)), f.segments, f.pts]; });
  return { vec, viaFrames };
}"""


def test_interpolators_agree_with_the_python_plugins(page):
    from facecast.plugins.interpolation import interpolators

    names = page.evaluate("async () => Object.keys((await import('/static/interpolate.js')).interpolators)")
    assert sorted(names) == sorted(interpolators.names())
    rng = np.random.default_rng(11)
    for name in names:
        plugin = interpolators.get(name)
        for times in (np.arange(7.0), np.arange(3.0, 12.0, 2.0), np.array([0.0, 1, 2, 4, 5, 9, 10]),
                      np.array([2.0]), np.array([0.0, 1.0])):
            values = rng.normal(0, 3, (len(times), 9))
            query = np.concatenate([rng.uniform(times[0] - 3, times[-1] + 3, 12), times])
            got = page.evaluate(INTERP_JS, [name, times.tolist(), values.tolist(), query.tolist()])
            expected = plugin.interpolate(times, values, query)
            np.testing.assert_allclose(np.array(got["vec"]), expected, rtol=0, atol=1e-9, err_msg=name)
            via = np.array([v for v, _, _ in got["viaFrames"]])
            np.testing.assert_allclose(via, expected, rtol=0, atol=1e-9, err_msg=name)
            for q, (_, segments, pts) in zip(query, got["viaFrames"]):
                newest = [i for i, t in enumerate(times) if t <= q + 1e-6]
                assert segments == ([newest[-1]] if newest else []) and pts == q


def test_interpolators_refuse_bad_frames(page):
    msgs = page.evaluate("""async () => {
      const { interpolators } = await import('/static/interpolate.js');
      const f = (pts, n) => ({ pts, pose: new Float64Array(4), c: new Float64Array(n), segments: [] });
      const out = [];
      for (const [frames, t] of [[[], 0], [[f(1, 3), f(1, 3)], 0], [[f(1, 3), f(2, 4)], 0], [[f(1, 3)], NaN]]) {
        try { interpolators.linear(frames, t); out.push('accepted'); } catch (e) { out.push(e.name + ': ' + e.message); }
      }
      return out;
    }""")
    assert all(m.startswith("RangeError: interpolate:") for m in msgs), msgs


# ---------------------------------------------------------------- the model file reader


READ_JS = """async ([name, expectId]) => {
  const { readModelFile, decoderModel } = await import('/static/modelfile.js');
  const buf = await (await fetch('/files/' + name)).arrayBuffer();
  try {
    const m = await readModelFile(buf, { expectId });
    const d = decoderModel(m);
    return { ok: true, id: m.id, meta: m.meta, var_c: Array.from(d.combinedVariances),
      basis: Array.from(m.arrays.appearance_basis.data.subarray(0, 50)),
      shapes: Object.fromEntries(Object.entries(m.arrays).map(([k, v]) => [k, [v.dtype, v.shape]])) };
  } catch (e) { return { ok: false, name: e.name, message: e.message }; }
}"""


def test_modelfile_reads_a_codec_model_as_python_does(page, model, tmp_path):
    from facecast.model.modelfile import read_model_file

    meta, arrays = compact_arrays(model)
    path = tmp_path / "m.fcm"
    model_id = write_model_file(path, meta, arrays)
    page.files["m.fcm"] = path.read_bytes()
    got = page.evaluate(READ_JS, ["m.fcm", model_id])
    assert got["ok"], got
    pmeta, parrays, pid = read_model_file(path)
    assert got["id"] == pid == model_id
    assert got["meta"]["format"] == "facecast-codec-model" and got["meta"]["shape_weight"] == pmeta["shape_weight"]
    assert got["shapes"] == {k: [v.dtype.str.replace("|", "<"), list(v.shape)] for k, v in parrays.items()}
    np.testing.assert_array_equal(got["var_c"], parrays["combined_variances"])
    np.testing.assert_array_equal(np.array(got["basis"], np.float32),
                                  parrays["appearance_basis"].ravel()[:50].astype(np.float32))


def _corrupt_cases(good: bytes, model_id: str):
    flipped = bytearray(good)
    flipped[len(good) // 2] ^= 0x40
    magic = bytearray(good)
    magic[0:2] = b"XX"
    version = bytearray(good)
    version[8] = 2
    return {
        "hash": (bytes(flipped), None, "corrupt: content hash mismatch"),
        "truncated": (good[: len(good) - 100], None, "truncated"),
        "short": (good[:10], None, "too short"),
        "magic": (bytes(magic), None, "not a facecast model file"),
        "version": (bytes(version), None, "version 2 is not supported"),
        "trailing": (good + b"\0" * 64, None, "trailing garbage"),
        "empty": (b"", None, "too short"),
        "other-id": (good, "0" * 32, model_id),
    }


@pytest.mark.parametrize("case", ["hash", "truncated", "short", "magic", "version", "trailing", "empty", "other-id"])
def test_modelfile_rejects_corrupt_files(page, model, tmp_path, case):
    meta, arrays = compact_arrays(model)
    path = tmp_path / "m.fcm"
    model_id = write_model_file(path, meta, arrays)
    data, expect, phrase = _corrupt_cases(path.read_bytes(), model_id)[case]
    page.files[f"bad-{case}.fcm"] = data
    got = page.evaluate(READ_JS, [f"bad-{case}.fcm", expect])
    assert not got["ok"] and got["name"] == "ModelFileError", got
    assert phrase in got["message"] and got["message"].startswith("model file:"), got
    if case == "other-id":
        assert "0" * 32 in got["message"]


def test_modelfile_rejects_a_non_canonical_header_and_float_shapes(page, tmp_path):
    """R14 (a shape entry that is a float) and R18 (a float32) need the msgpack families,
    which decoding alone loses: the reader's walk of the header keeps them."""
    import hashlib

    import msgpack

    def container(header: dict, payload: bytes) -> bytes:
        packed = msgpack.packb(header, use_bin_type=True, use_single_float=False)
        start = -(-(14 + len(packed)) // 64) * 64
        body = b"FCMODEL\0" + (1).to_bytes(2, "little") + len(packed).to_bytes(4, "little") + packed
        body += b"\0" * (start - len(body)) + payload
        return body + hashlib.sha256(body).digest()

    entry = {"dtype": "<f8", "name": "x", "nbytes": 16, "offset": 0, "shape": [2.0]}
    page.files["float-shape.fcm"] = container({"arrays": [entry], "meta": {}}, b"\0" * 16)
    got = page.evaluate(READ_JS, ["float-shape.fcm", None])
    assert not got["ok"] and "non-negative ints" in got["message"], got
    f32 = msgpack.packb({"arrays": [], "meta": {"a": 1.5}}, use_single_float=True)
    start = -(-(14 + len(f32)) // 64) * 64
    body = b"FCMODEL\0" + (1).to_bytes(2, "little") + len(f32).to_bytes(4, "little") + f32
    body += b"\0" * (start - len(body))
    page.files["f32.fcm"] = body + hashlib.sha256(body).digest()
    got = page.evaluate(READ_JS, ["f32.fcm", None])
    assert not got["ok"] and "not in canonical form" in got["message"], got


# ---------------------------------------------------------------- GRID


@pytest.mark.corpus
@pytest.mark.skipif(not (GRID_ROOT / "video").is_dir(), reason="needs ../shared/data/grid-s1")
def test_grid_model_renders_as_python_does(page, tmp_path):
    """A small GRID model (clips 1-4), a held-out clip (101), 4 decoded frames, both renderers."""
    from facecast.corpus.reader import Corpus, open_corpus
    from facecast.model.build import build_model

    corpus = open_corpus(GRID_ROOT)
    model, _ = build_model(Corpus(corpus.root, corpus.clips[:4]), variance=0.95, progress=False)
    meta, arrays = compact_arrays(model)
    path = tmp_path / "grid.codec.fcm"
    write_model_file(path, meta, arrays)
    loaded = load_model(path)
    frames, size = decoded_frames(loaded, Corpus(corpus.root, corpus.clips[100:101]), 4, kbps=2.0)
    for force2d in (False, True):
        kind, images = render_in_page(page, "grid.fcm", path.read_bytes(), frames, size, force2d)
        for frame, image in zip(frames, images):
            mask = face_mask(loaded, frame, size)
            assert face_psnr(image, python_render(loaded, frame, size), mask) >= MIN_PSNR, kind


# ---------------------------------------------------------------- segment sub-models


def test_segments_are_composited_as_python_does(page, train_corpus, held_out_corpus, tmp_path):
    """A multi-segment model (mam: mouth, closed mouth, eyes), its open segments' weights
    projected from held-out frames: the page blends them as render_with_segments does."""
    from facecast.model.build import build_model
    from facecast.model.combined import project
    from facecast.model.segments import is_open, segment_weights

    built, _ = build_model(train_corpus, variance=0.95, segments="mam", progress=False)
    path = tmp_path / "mam.fcm"
    save_model(built, path)
    loaded = load_model(path)
    clip = next(clip_params(loaded, held_out_corpus, keep_images=True))
    frames = []
    for k in range(0, 30, 6):
        image, lm = clip.images[k], clip.landmarks[k]
        pose, c = project(loaded, image, lm)
        weights = segment_weights(loaded, image, lm, pose, c, is_open(loaded, lm))
        frames.append(FrameParams(k, pose, c, tuple(weights)))
    assert sum(w is not None for f in frames for w in f.segments) >= 5
    size = clip.images[0].shape[:2]
    for force2d in (False, True):
        kind, images = render_in_page(page, "mam.fcm", path.read_bytes(), frames, size, force2d)
        for frame, image in zip(frames, images):
            expected = python_render(loaded, frame, size)
            whole = python_render(loaded, replace(frame, segments=()), size)
            mask = face_mask(loaded, frame, size)
            assert face_psnr(image, expected, mask) >= MIN_PSNR, kind
            if any(w is not None for w in frame.segments):
                assert face_psnr(whole, expected, mask) < MIN_PSNR   # the segments matter here


# ---------------------------------------------------------------- fallback and hostile content


def test_a_canvas_without_webgl2_gets_the_2d_renderer(page, model_files, held_out):
    """A canvas that already has a 2D context gives no WebGL2 one: createRenderer falls back."""
    data, loaded = model_files["codec"]
    frames, size = held_out
    page.files["codec.fcm"] = data
    got = page.evaluate("""async ([pose, c, w, h]) => {
      const { readModelFile } = await import('/static/modelfile.js');
      const fm = await (await import('/static/facemodel.js')).faceModelOf(
        await readModelFile(await (await fetch('/files/codec.fcm')).arrayBuffer()));
      const { createRenderer } = await import('/static/render_gl.js');
      const canvas = document.createElement('canvas');
      canvas.getContext('2d');
      const r = createRenderer(canvas, fm, { width: w, height: h });
      r.render({ pts: 0, pose: Float64Array.from(pose), c: Float64Array.from(c), segments: [] });
      return [r.kind, canvas.width, canvas.height, Array.from(r.readPixels())];
    }""", [list(map(float, frames[0].pose)), list(map(float, frames[0].c)), size[1], size[0]])
    kind, w, h, pixels = got
    assert (kind, w, h) == ("2d", size[1], size[0])
    image = np.array(pixels, np.uint8).reshape(h, w, 4)[..., :3]
    assert face_psnr(image, python_render(loaded, frames[0], size), face_mask(loaded, frames[0], size)) >= MIN_PSNR


FACE_JS = """async (name) => {
  const { readModelFile } = await import('/static/modelfile.js');
  const { faceModelOf } = await import('/static/facemodel.js');
  try {
    await faceModelOf(await readModelFile(await (await fetch('/files/' + name)).arrayBuffer()));
    return 'accepted';
  } catch (e) { return e.name + ': ' + e.message; }
}"""


def _plate_case(model, case):
    from facecast.model.plate import Plate, encode_png, feather_alpha

    image = np.full((40, 50, 3), 90, np.uint8)
    meta, arrays = compact_arrays(model, plate=Plate(image, feather_alpha(model.reference), "syn000", 0))
    if case == "no-alpha":
        del arrays["plate_alpha"]
        return meta, arrays, "together"
    if case == "size":
        meta["plate"] = dict(meta["plate"], width=51)
        return meta, arrays, "meta 'plate' says"
    if case == "not-png":
        arrays["plate_png"] = np.frombuffer(b"GIF89a" + bytes(40), np.uint8)
        return meta, arrays, "is not a PNG"
    if case == "grey-png":
        import cv2
        arrays["plate_png"] = np.frombuffer(cv2.imencode(".png", image[..., 0])[1].tobytes(), np.uint8)
        return meta, arrays, "8-bit RGB"
    if case == "corrupt-png":
        png = bytearray(encode_png(image).tobytes())
        png[40:len(png) - 12] = bytes(len(png) - 52)        # the image data zeroed
        arrays["plate_png"] = np.frombuffer(bytes(png), np.uint8)
        return meta, arrays, "does not decode"
    if case == "alpha-length":
        arrays["plate_alpha"] = arrays["plate_alpha"][:-1]
        return meta, arrays, "plate_alpha' must be <u1"
    raise AssertionError(case)


@pytest.mark.parametrize("case", ["no-alpha", "size", "not-png", "grey-png", "corrupt-png", "alpha-length"])
def test_a_bad_plate_is_refused(page, model, tmp_path, case):
    meta, arrays, phrase = _plate_case(model, case)
    path = tmp_path / "bad-plate.fcm"
    write_model_file(path, meta, arrays)
    page.files[f"plate-{case}.fcm"] = path.read_bytes()
    got = page.evaluate(FACE_JS, f"plate-{case}.fcm")
    assert got.startswith("ModelFileError:") and phrase in got, got


@pytest.mark.parametrize("case", ["triangle-index", "nan", "pixels-outside", "basis-rows"])
def test_inconsistent_model_content_is_refused(page, model, tmp_path, case):
    meta, arrays = compact_arrays(model)
    arrays = dict(arrays)
    if case == "triangle-index":
        tri = arrays["triangles"].copy()
        tri[3, 1] = model.n_landmarks
        arrays["triangles"], phrase = tri, "does not exist"
    elif case == "nan":
        mean = arrays["appearance_mean"].copy()
        mean[7] = np.nan
        arrays["appearance_mean"], phrase = mean, "NaN"
    elif case == "pixels-outside":
        px = arrays["pixels"].copy()
        px[0, 0] = 4000
        arrays["pixels"], phrase = px, "outside the reference shape"
    else:
        arrays["appearance_basis"], phrase = arrays["appearance_basis"][:-3], "appearance_basis must be (3N, t)"
    path = tmp_path / "bad.fcm"
    write_model_file(path, meta, arrays)
    page.files[f"content-{case}.fcm"] = path.read_bytes()
    got = page.evaluate(FACE_JS, f"content-{case}.fcm")
    assert got.startswith("ModelFileError: model file: not a consistent facecast model") and phrase in got, got


def test_a_frame_the_model_cannot_draw_is_refused(page, model_files):
    page.files["codec.fcm"] = model_files["codec"][0]
    t = model_files["codec"][1].t_combined
    msgs = page.evaluate("""async (t) => {
      const { readModelFile } = await import('/static/modelfile.js');
      const fm = await (await import('/static/facemodel.js')).faceModelOf(
        await readModelFile(await (await fetch('/files/codec.fcm')).arrayBuffer()));
      const { createRenderer } = await import('/static/render_gl.js');
      const out = [];
      for (const force2d of [false, true]) {
        const r = createRenderer(document.createElement('canvas'), fm, { width: 64, height: 64, force2d });
        for (const [pose, c] of [[[1, 0, 0], [0]], [[1, 0, 0, 0], new Array(t + 1).fill(0)], [[1, NaN, 0, 0], [0]]]) {
          try { r.render({ pts: 0, pose: Float64Array.from(pose), c: Float64Array.from(c), segments: [] }); out.push('drawn'); }
          catch (e) { out.push(e.name + ': ' + e.message); }
        }
      }
      return out;
    }""", t)
    assert len(msgs) == 6 and all(m.startswith("RangeError: render: frame.") for m in msgs), msgs


def _container(header, payload: bytes = b"", pad: int = 0) -> bytes:
    """A model file around any header object (msgpack-packed as given) and payload."""
    import hashlib

    import msgpack

    packed = header if isinstance(header, bytes) else msgpack.packb(header, use_bin_type=True)
    start = -(-(14 + len(packed)) // 64) * 64
    body = b"FCMODEL\0" + (1).to_bytes(2, "little") + len(packed).to_bytes(4, "little") + packed
    body += bytes([pad]) * (start - len(body)) + payload
    return body + hashlib.sha256(body).digest()


def _entry(name="x", dtype="<f8", shape=(2,), offset=0, nbytes=None):
    nbytes = 8 * int(np.prod(shape)) if nbytes is None else nbytes
    return {"dtype": dtype, "name": name, "nbytes": nbytes, "offset": offset, "shape": list(shape)}


HOSTILE = {   # case -> (file, the spec's phrase: both readers must refuse with it)
    "R9": (_container([1, 2]), "header must be a map"),
    "R10": (_container({"arrays": [], "meta": {}, "more": 1}), "exactly the keys"),
    "R11": (_container({"arrays": [], "meta": [1]}), "'meta' must be a map"),
    "R12-bin": (_container({"arrays": [], "meta": {"a": b"\x01"}}), "which meta may not hold"),
    "R12-deep": (_container({"arrays": [], "meta": {"a": functools.reduce(lambda x, _: [x], range(40), 0)}}),
                 "nested deeper than 32"),
    "R13": (_container({"arrays": {}, "meta": {}}), "'arrays' must be a list"),
    "R14-map": (_container({"arrays": [3], "meta": {}}), "must be a map"),
    "R14-keys": (_container({"arrays": [dict(_entry(), extra=1)], "meta": {}}, bytes(16)), "unexpected keys"),
    "R14-name": (_container({"arrays": [_entry(name="")], "meta": {}}, bytes(16)), "name must be a non-empty str"),
    "R14-order": (_container({"arrays": [_entry("b"), _entry("a", offset=64)], "meta": {}}, bytes(80)),
                  "duplicated or out of order"),
    "R14-dtype": (_container({"arrays": [_entry(dtype="<c8")], "meta": {}}, bytes(16)), "unknown dtype"),
    "R14-shape": (_container({"arrays": [dict(_entry(), shape=2)], "meta": {}}, bytes(16)), "shape must be a list"),
    "R14-ndim": (_container({"arrays": [_entry(shape=(1,) * 33)], "meta": {}}, bytes(8)), "dimensions (at most 32)"),
    "R14-negative": (_container({"arrays": [dict(_entry(), shape=[-2])], "meta": {}}, bytes(16)), "non-negative ints"),
    "R14-nbytes": (_container({"arrays": [_entry(nbytes=24)], "meta": {}}, bytes(24)), "does not match"),
    "R14-align": (_container({"arrays": [_entry(offset=8)], "meta": {}}, bytes(24)), "not a multiple of 64"),
    "R14-beyond": (_container({"arrays": [_entry(shape=(2**40,))], "meta": {}}, bytes(16)), "runs beyond the end of the payload"),
    "R14-gap": (_container({"arrays": [_entry(offset=64)], "meta": {}}, bytes(80)), "leaves a gap"),
    "R15": (_container({"arrays": [_entry()], "meta": {}}, bytes(20)), "trailing garbage"),
    "R17": (_container({"arrays": [], "meta": {}}, pad=1), "nonzero padding between header and payload"),
    "R18": (_container(b"\x82\xa4meta\x80\xa6arrays\x90"), "not in canonical form"),
    "R8": (_container(b"\x82\xa6arrays\x90\xa4meta\x81"), "not valid msgpack"),
}


@pytest.mark.parametrize("case", sorted(HOSTILE))
def test_modelfile_refuses_what_the_reference_reader_refuses(page, tmp_path, case):
    """spec/model.md R8..R18: the Python reference reader and modelfile.js refuse each file
    with the spec's phrase."""
    from facecast.model.modelfile import read_model_file

    from facecast.errors import ModelFileError

    data, phrase = HOSTILE[case]
    path = tmp_path / "hostile.fcm"
    path.write_bytes(data)
    with pytest.raises(ModelFileError, match=None) as python:
        read_model_file(path)
    assert phrase in str(python.value), str(python.value)
    page.files[f"hostile-{case}.fcm"] = data
    got = page.evaluate(READ_JS, [f"hostile-{case}.fcm", None])
    assert not got["ok"] and got["name"] == "ModelFileError" and phrase in got["message"], got
