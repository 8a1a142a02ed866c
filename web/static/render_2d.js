// The 2D-canvas renderer: the whole frame rasterised on the CPU into ImageData.
//
//   createRenderer2d(canvas, faceModel, {width, height}) -> {render(frame), readPixels(), finish(), kind: '2d'}
//     frame: {pts, pose: Float64Array(4) (a, b, tx, ty), c: Float64Array,
//             segments: [Float64Array | null]} (the decoder's frame; c and segment weights
//             shorter than the model's are zero-padded, as player/renderers.py pads them);
//     render draws it into `canvas` (width x height, or the plate's size when the model has
//     a plate); readPixels() -> Uint8Array RGBA, rows top to bottom.
//   Also exported for render_gl.js and the tests: cubic1d(x), remapCubic(...).
//
// It is the Python renderer step by step (model/combined.py Renderer.render, then
// model/segments.py SegmentRenderer.composite for each open segment), with cv2.remap's
// bicubic (float32 weights of the exact fraction, constant border, see remapCubic)
// written out.
// Background: grey 128, or the model's plate with the face composited by its opacity:
// out = (plate (255 - A) + face A + 127) / 255 (integer division), A the bicubic alpha.

import { frameGeometry, faceTexture, segmentPoints, segmentTexture, rasterise, triangleAffines,
  faceBox } from './facemodel.js';

function roundEven(v) {                 // cvRound / np.rint: nearest, ties to even
  const r = Math.round(v);
  return (r - v === 0.5 && r % 2 !== 0) ? r - 1 : r;
}

/** cv2 interpolateCubic (A = -0.75) at fraction x, in float32: the 4 tap weights. */
export function cubic1d(x) {
  const f = Math.fround;
  const A = -0.75;
  const x1 = f(x + 1);
  const c0 = f(f(f(f(f(f(A * x1) - 5 * A) * x1) + 8 * A) * x1) - 4 * A);
  const c1 = f(f(f(f(f((A + 2) * x) - (A + 3)) * x) * x) + 1);
  const y = f(1 - x);
  const c2 = f(f(f(f(f((A + 2) * y) - (A + 3)) * y) * y) + 1);
  const c3 = f(f(f(1 - c0) - c1) - c2);
  return [c0, c1, c2, c3];
}

/**
 * cv2.remap(src RGBA, mapx, mapy, INTER_CUBIC, BORDER_CONSTANT 0) at one position (mx, my),
 * float32 map values; writes 4 channels to out[o..o+3]. The taps are pixels floor(m) - 1
 * .. floor(m) + 2, weighted by the float32 cubic of the exact fraction m - floor(m) (the
 * OpenCV this project runs, 5.x, no longer rounds the position to 1/32 pixel: checked
 * against cv2.remap sample by sample), summed, then rounded half to even and clipped to
 * 0..255 for 8-bit textures (`round8`), kept as floats for a float texture.
 */
export function remapCubic(src, tw, th, mx, my, out, o, round8) {
  const fl = Math.floor;
  const x = fl(mx) - 1; const y = fl(my) - 1;
  const cx = cubic1d(Math.fround(mx - fl(mx)));
  const cy = cubic1d(Math.fround(my - fl(my)));
  let r = 0; let g = 0; let b = 0; let a = 0;
  if (!(x >= tw || x + 4 <= 0 || y >= th || y + 4 <= 0)) {
    for (let k1 = 0; k1 < 4; k1++) {
      const yy = y + k1;
      if (yy < 0 || yy >= th) continue;
      for (let k2 = 0; k2 < 4; k2++) {
        const xx = x + k2;
        if (xx < 0 || xx >= tw) continue;
        const w = Math.fround(cy[k1] * cx[k2]);
        const s = (yy * tw + xx) * 4;
        r += src[s] * w; g += src[s + 1] * w; b += src[s + 2] * w; a += src[s + 3] * w;
      }
    }
  }
  if (round8) {
    const cast = (v) => { const q = roundEven(v); return q < 0 ? 0 : q > 255 ? 255 : q; };
    out[o] = cast(r); out[o + 1] = cast(g); out[o + 2] = cast(b); out[o + 3] = cast(a);
  } else {
    out[o] = r; out[o + 1] = g; out[o + 2] = b; out[o + 3] = a;
  }
}

/** The canvas size a model renders at: the plate's, or the caller's. */
export function canvasSize(fm, width, height) {
  if (fm.plate) return [fm.plate.width, fm.plate.height];
  if (!Number.isInteger(width) || !Number.isInteger(height) || width < 1 || height < 1 || width > 8192 || height > 8192) {
    throw new RangeError(`createRenderer: width and height must be integers 1..8192, got ${width} x ${height}`);
  }
  return [width, height];
}

/** The background of every frame: grey 128, or the plate. */
export function background(fm, width, height) {
  if (fm.plate) return Uint8ClampedArray.from(fm.plate.rgba);
  const out = new Uint8ClampedArray(width * height * 4).fill(128);
  for (let i = 3; i < out.length; i += 4) out[i] = 255;
  return out;
}

/** Draw `frame` into `rgba` (width x height, already holding the background). */
export function renderInto(fm, frame, rgba, width, height, state) {
  const geo = frameGeometry(fm, frame.pose, frame.c, width, height, state);
  if (!geo) return;
  state.tex = faceTexture(fm, frame.c, state.tex);
  const tex = state.tex; const tw = fm.refWidth; const th = fm.refHeight;
  const { index, table, w, h } = geo;
  const [x0, y0] = geo.box;
  const f = Math.fround;
  const px = new Uint8Array(4);
  const plate = fm.plate !== null;
  for (let j = 0; j < h; j++) {
    const ys = f(y0 + j);
    for (let i = 0; i < w; i++) {
      const t = index[j * w + i];
      if (t < 0) continue;
      const xs = f(x0 + i);
      const a = 12 * t;
      let mx = f(f(f(table[a] * xs) + f(table[a + 1] * ys)) + table[a + 2]);
      let my = f(f(f(table[a + 3] * xs) + f(table[a + 4] * ys)) + table[a + 5]);
      mx = Math.min(Math.max(mx, table[a + 6]), table[a + 7]);
      my = Math.min(Math.max(my, table[a + 8]), table[a + 9]);
      remapCubic(tex, tw, th, mx, my, px, 0, true);
      const o = ((y0 + j) * width + x0 + i) * 4;
      if (plate) {
        const A = px[3];
        for (let ch = 0; ch < 3; ch++) rgba[o + ch] = Math.floor((rgba[o + ch] * (255 - A) + px[ch] * A + 127) / 255);
      } else {
        rgba[o] = px[0]; rgba[o + 1] = px[1]; rgba[o + 2] = px[2];
      }
    }
  }
  renderSegmentsInto(fm, frame, geo.lm, rgba, width, height, state);
}

/** Blend every open segment of `frame` (weights given) over the whole-face frame in `rgba`. */
export function renderSegmentsInto(fm, frame, lm, rgba, width, height, state) {
  const segs = frame.segments || [];
  fm.segments.forEach((seg, k) => {
    const weights = segs[k];
    if (weights === null || weights === undefined) return;
    compositeSegment(seg, lm, weights, rgba, width, height, state, k);
  });
}

/** model/segments.py SegmentRenderer.composite, in place on `rgba`. */
function compositeSegment(seg, lm, weights, rgba, width, height, state, k) {
  if (weights.length > seg.k) throw new RangeError(`render: segment '${seg.name}' has ${weights.length} weights, it has ${seg.k} modes`);
  for (const v of weights) if (!Number.isFinite(v)) throw new RangeError(`render: segment '${seg.name}' weights hold NaN or infinity`);
  const pts = segmentPoints(seg, lm);
  const box = faceBox(pts, width, height);
  if (!box) return;
  const [x0, y0, x1, y1] = box;
  const w = x1 - x0; const h = y1 - y0;
  const index = rasterise(pts, seg.ref.triangles, w, h, x0, y0);
  const aff = triangleAffines(pts, seg.ref.points, seg.ref.triangles);
  state.segTex = state.segTex || [];
  state.segTex[k] = segmentTexture(seg, weights, state.segTex[k]);
  const tex = state.segTex[k];
  const f = Math.fround;
  const patch = new Float32Array(4);
  for (let j = 0; j < h; j++) {
    for (let i = 0; i < w; i++) {
      const t = index[j * w + i];
      if (t < 0) continue;
      const xs = x0 + i; const ys = y0 + j; const a = 6 * t;
      const mx = f(aff[a] * xs + aff[a + 1] * ys + aff[a + 2]);
      const my = f(aff[a + 3] * xs + aff[a + 4] * ys + aff[a + 5]);
      remapCubic(tex, seg.ref.width, seg.ref.height, mx, my, patch, 0, false);
      const alpha = Math.min(Math.max(patch[3], 0), 1);
      const o = ((y0 + j) * width + x0 + i) * 4;
      for (let ch = 0; ch < 3; ch++) {
        let region = rgba[o + ch];
        region = seg.predict ? f(region + f(alpha * patch[ch])) : f(region + f(alpha * f(patch[ch] - region)));
        const v = f(region + 0.5);
        rgba[o + ch] = v < 0 ? 0 : v > 255 ? 255 : Math.floor(v);
      }
    }
  }
}

/** The 2D-canvas renderer (see the top of this module). */
export function createRenderer2d(canvas, faceModel, { width, height } = {}) {
  const [W, H] = canvasSize(faceModel, width, height);
  canvas.width = W; canvas.height = H;
  const ctx = canvas.getContext('2d', { willReadFrequently: true });
  if (!ctx) throw new Error('createRenderer: this canvas gives no 2D context');
  const base = background(faceModel, W, H);
  const image = ctx.createImageData(W, H);
  const state = {};
  return {
    kind: '2d',
    width: W,
    height: H,
    render(frame) {
      image.data.set(base);
      renderInto(faceModel, frame, image.data, W, H, state);
      ctx.putImageData(image, 0, 0);
    },
    readPixels() {
      return new Uint8Array(image.data.buffer.slice(0));
    },
    finish() {},                       // putImageData has drawn it already
  };
}
