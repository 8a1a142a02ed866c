// The render-ready face model, and the per-frame geometry both renderers share.
//
//   faceModelOf(parsed) -> Promise<FaceModel>      parsed: readModelFile's result, of a full
//     model (meta format "facecast-model") or a codec model ("facecast-codec-model").
//     Equation (2) folded once, as model/combined.py's Renderer folds it:
//       shapeBasis = P_s Q_s / shape_weight   (2p x t, row-major, rows x0, y0, x1, ...)
//       appBasis   = P_a Q_a (full model) or appearance_basis (codec model)  (3N x t)
//     FaceModel = {id, format, p, t, nPixels, shapeMean, shapeBasis, appMean, appBasis,
//       triangles Int32Array(3T), refPoints Float64Array(2p), refWidth, refHeight,
//       maskFlat Int32Array(N) (y * refWidth + x of each model pixel), ringDst, ringSrc
//       (texture pixels around the mask and the mask pixel each copies), refBoxes
//       Float32Array(4T) (each reference triangle's box grown by 1 px), segments [...],
//       plate: null | {width, height, rgba Uint8ClampedArray, alpha Uint8Array(N), meta}}.
//     Bad content throws ModelFileError naming the array or key.
//   posedLandmarks(fm, pose, c) -> Float64Array(2p): x' = [[a,-b],[b,a]] x + (tx, ty).
//   rasterise(points, triangles, w, h, x0, y0) -> Int32Array(w * h): triangle of each pixel
//     of the window at (x0, y0), -1 outside: cv2.fillConvexPoly's fill rule (1/16 px
//     vertices, edges drawn, smallest triangle first) as model/warp.py rasterise uses it.
//   triangleAffines(src, dst, triangles) -> Float64Array(6T): image -> reference maps.
//   faceTexture(fm, c, out) -> Uint8Array RGBA of the reference image (alpha: the plate's).
//   faceBox(lm, width, height) -> [x0, y0, x1, y1] | null: the window a face is drawn in.
//   frameGeometry(fm, pose, c, width, height, state) -> {lm, box, w, h, index, table} | null:
//     all of the above for one frame (checkFrame first: RangeError for a frame it cannot draw).
//   segmentPoints(seg, lm), segmentTexture(seg, weights): a segment's mesh and texture.
//
// The geometry is computed on the CPU in float64 as numpy does, so both renderers cover
// exactly the pixels the Python renderer covers (a missed hull pixel is a grey one).

import { ModelFileError } from './modelfile.js';

const FULL = 'facecast-model';
const CODEC = 'facecast-codec-model';
const RING = 4;                       // model/combined.py texture_fill's ring, pixels
// This reader's limits (spec/model.md "Limits"), checked before allocating by them.
const MAX_LANDMARKS = 1024;
const MAX_MODES = 8192;
const MAX_REFERENCE_SIDE = 4096;
const MAX_REFERENCE_AREA = 2 ** 22;
const MAX_MODEL_PIXELS = 2 ** 20;
const MAX_FOLD_WORK = 2 ** 32;               // multiply-adds to fold a full model's P_a Q_a
const MAX_PLATE_SIDE = 2048;               // spec/model.md P4, P5
const MAX_PLATE_PNG_BYTES = 2 * 1024 * 1024;  // P2

function bad(what) {
  throw new ModelFileError(`model: not a consistent facecast model: ${what}`);
}

function need(arrays, name, dtypes, ndim) {
  const a = arrays[name];
  if (!a) bad(`array '${name}' is missing`);
  if (!dtypes.includes(a.dtype)) bad(`array '${name}' has dtype ${a.dtype}, expected ${dtypes.join(' or ')}`);
  if (a.shape.length !== ndim) bad(`array '${name}' has ndim ${a.shape.length}, expected ${ndim}`);
  return a;
}

function finite(a, name) {
  const d = a.data;
  for (let i = 0; i < d.length; i++) if (!Number.isFinite(d[i])) bad(`${name} holds NaN or infinity`);
}

/** Reference frame arrays, checked (spec/model.md C3, C9 and L4..L6). */
function referenceOf(points, tri, pixels, owner, where) {
  const p = points.shape[0];
  const T = tri.shape[0];
  const N = pixels.shape[0];
  if (tri.shape[1] !== 3 || T < 1) bad(`${where}triangles must be (T, 3)`);
  for (const v of tri.data) if (v < 0 || v >= p) bad(`${where}a triangle names a point that does not exist`);
  if (pixels.shape[1] !== 2 || N < 1) bad(`${where}pixels must be (N, 2)`);
  if (owner.shape[0] !== N) bad(`${where}pixel_triangles must be (N,)`);
  for (const v of owner.data) if (v < 0 || v >= T) bad(`${where}pixel_triangles must give each pixel a triangle`);
  finite(points, `${where}points`);
  let mx = -Infinity;
  let my = -Infinity;
  for (let i = 0; i < p; i++) { mx = Math.max(mx, points.data[2 * i]); my = Math.max(my, points.data[2 * i + 1]); }
  const w = Math.ceil(mx) + 2;
  const h = Math.ceil(my) + 2;
  if (p > MAX_LANDMARKS) bad(`${where}landmarks ${p} exceed this reader's limit (MAX_LANDMARKS = ${MAX_LANDMARKS})`);
  if (!(w <= MAX_REFERENCE_SIDE && h <= MAX_REFERENCE_SIDE && w * h <= MAX_REFERENCE_AREA && w > 0 && h > 0)) {
    bad(`${where}reference image ${w} x ${h} px exceeds this reader's limit (MAX_REFERENCE_SIDE, MAX_REFERENCE_AREA)`);
  }
  if (N > MAX_MODEL_PIXELS) bad(`${where}model pixels ${N} exceed this reader's limit (MAX_MODEL_PIXELS)`);
  const pts = Float64Array.from(points.data);
  const triangles = Int32Array.from(tri.data);
  for (let t = 0; t < T; t++) {
    if (signedArea(pts, triangles, t) <= 0) bad(`${where}reference frame: a triangle is folded or degenerate`);
  }
  const maskFlat = new Int32Array(N);
  for (let i = 0; i < N; i++) {
    const x = pixels.data[2 * i];
    const y = pixels.data[2 * i + 1];
    if (x < 0 || y < 0 || x >= w || y >= h) bad(`${where}pixels lie outside the reference shape`);
    maskFlat[i] = y * w + x;
  }
  const boxes = new Float32Array(4 * T);
  for (let t = 0; t < T; t++) {
    let x0 = Infinity; let x1 = -Infinity; let y0 = Infinity; let y1 = -Infinity;
    for (let k = 0; k < 3; k++) {
      const v = triangles[3 * t + k];
      x0 = Math.min(x0, pts[2 * v]); x1 = Math.max(x1, pts[2 * v]);
      y0 = Math.min(y0, pts[2 * v + 1]); y1 = Math.max(y1, pts[2 * v + 1]);
    }
    boxes.set([x0 - 1, x1 + 1, y0 - 1, y1 + 1], 4 * t);
  }
  const { ringDst, ringSrc } = textureFill(maskFlat, w, h);
  return { points: pts, triangles, width: w, height: h, maskFlat, ringDst, ringSrc, boxes };
}

function signedArea(pts, tri, t) {
  const a = tri[3 * t]; const b = tri[3 * t + 1]; const c = tri[3 * t + 2];
  return (pts[2 * b] - pts[2 * a]) * (pts[2 * c + 1] - pts[2 * a + 1])
    - (pts[2 * b + 1] - pts[2 * a + 1]) * (pts[2 * c] - pts[2 * a]);
}

/**
 * The ring of texture pixels around the mask, and the mask pixel each copies:
 * model/combined.py texture_fill, whose nearest pixel is cv2.distanceTransformWithLabels'
 * (DIST_L2, the 5x5 chamfer mask 1 / 1.4 / 2.1969 in 16.16 fixed point, two passes in
 * the same order, so ties go the same way).
 */
function textureFill(maskFlat, w, h) {
  const mask = new Uint8Array(w * h);
  for (const f of maskFlat) mask[f] = 1;
  const HV = Math.round(1.0 * 65536);
  const DIAG = Math.round(Math.fround(1.4) * 65536);
  const LONG = Math.round(Math.fround(2.1969) * 65536);
  const MAX = 0xffffffff - LONG;
  const B = 2;
  const sw = w + 2 * B;
  const dist = new Float64Array(sw * (h + 2 * B)).fill(MAX);
  const label = new Int32Array(w * h).fill(-1);   // the mask pixel (flat index) nearest
  const at = (y, x) => (y + B) * sw + x + B;
  const fwd = [[-2, -1, LONG], [-2, 1, LONG], [-1, -2, LONG], [-1, -1, DIAG], [-1, 0, HV], [-1, 1, DIAG],
    [-1, 2, LONG], [0, -1, HV]];
  const bwd = [[2, 1, LONG], [2, -1, LONG], [1, 2, LONG], [1, 1, DIAG], [1, 0, HV], [1, -1, DIAG],
    [1, -2, LONG], [0, 1, HV]];
  for (let y = 0; y < h; y++) {
    for (let x = 0; x < w; x++) {
      if (mask[y * w + x]) { dist[at(y, x)] = 0; label[y * w + x] = y * w + x; continue; }
      let t0 = MAX; let l0 = -1;
      for (const [dy, dx, d] of fwd) {
        const t = dist[at(y + dy, x + dx)] + d;
        if (t0 > t) { t0 = t; l0 = label[(y + dy) * w + x + dx]; }
      }
      dist[at(y, x)] = t0; label[y * w + x] = l0;
    }
  }
  for (let y = h - 1; y >= 0; y--) {
    for (let x = w - 1; x >= 0; x--) {
      let t0 = dist[at(y, x)]; let l0 = label[y * w + x];
      if (t0 > HV) {
        for (const [dy, dx, d] of bwd) {
          const t = dist[at(y + dy, x + dx)] + d;
          if (t0 > t) { t0 = t; l0 = label[(y + dy) * w + x + dx]; }
        }
        dist[at(y, x)] = t0; label[y * w + x] = l0;
      }
    }
  }
  // the ring: the mask dilated by a (2 RING + 1) square, less the mask
  const dst = [];
  const src = [];
  // (cv2.dilate by a square is separable: rows, then columns)
  const rows = new Uint8Array(w * h);
  for (let y = 0; y < h; y++) {
    for (let x = 0; x < w; x++) {
      for (let xx = Math.max(0, x - RING); xx <= Math.min(w - 1, x + RING); xx++) {
        if (mask[y * w + xx]) { rows[y * w + x] = 1; break; }
      }
    }
  }
  for (let y = 0; y < h; y++) {
    for (let x = 0; x < w; x++) {
      if (mask[y * w + x]) continue;
      let near = false;
      for (let yy = Math.max(0, y - RING); yy <= Math.min(h - 1, y + RING); yy++) {
        if (rows[yy * w + x]) { near = true; break; }
      }
      if (near && label[y * w + x] >= 0) { dst.push(y * w + x); src.push(label[y * w + x]); }
    }
  }
  return { ringDst: Int32Array.from(dst), ringSrc: Int32Array.from(src) };
}

function matmul(a, rows, inner, b, cols) {
  // (rows x inner) @ (inner x cols), row-major, float64
  const out = new Float64Array(rows * cols);
  for (let i = 0; i < rows; i++) {
    for (let k = 0; k < inner; k++) {
      const v = a[i * inner + k];
      if (v === 0) continue;
      const o = i * cols;
      const r = k * cols;
      for (let j = 0; j < cols; j++) out[o + j] += v * b[r + j];
    }
  }
  return out;
}

/** The render-ready form of a parsed model file (see the top of this module); errors
 *  name the file as readModelFile's `where` did. */
export async function faceModelOf(parsed) {
  try {
    return await faceModelOfChecked(parsed);
  } catch (e) {
    if (e instanceof ModelFileError && parsed && parsed.where) {
      throw new ModelFileError(`${parsed.where}: ${e.message.replace(/^model: /, '')}`);
    }
    throw e;
  }
}

async function faceModelOfChecked(parsed) {
  const { meta, arrays } = parsed;
  const format = meta && meta.format;
  if (format !== FULL && format !== CODEC) bad(`meta 'format' is ${JSON.stringify(format)}`);
  if (meta.content_version !== 1) bad(`content version ${JSON.stringify(meta.content_version)}, this reader reads 1`);
  const ws = meta.shape_weight;
  if (!(parsed.kinds && parsed.kinds.shape_weight === 'float') || !(ws > 0) || !Number.isFinite(ws)) {
    bad("meta 'shape_weight' must be a float > 0");
  }
  const codec = format === CODEC;
  const meanShape = need(arrays, 'mean_shape', ['<f8'], 2);
  const shapeModes = need(arrays, 'shape_modes', ['<f8'], 2);
  const refPoints = need(arrays, 'reference_points', ['<f8'], 2);
  const tri = need(arrays, 'triangles', ['<i4'], 2);
  const pixels = need(arrays, 'pixels', codec ? ['<u2'] : ['<i4'], 2);
  const owner = need(arrays, 'pixel_triangles', codec ? ['<u2'] : ['<i4'], 1);
  const appMean = need(arrays, 'appearance_mean', ['<f4'], 1);
  const p = meanShape.shape[0];
  if (meanShape.shape[1] !== 2 || p < 3) bad('mean_shape must be (p, 2)');
  if (shapeModes.shape[0] !== 2 * p) bad('shape_modes rows != 2 * landmarks');
  if (refPoints.shape[0] !== p || refPoints.shape[1] !== 2) bad('reference_points must be (p, 2)');
  const ts = shapeModes.shape[1];
  const ref = referenceOf(refPoints, tri, pixels, owner, '');
  const N = pixels.shape[0];
  if (appMean.shape[0] !== 3 * N) bad('appearance_mean length != 3 * pixels');
  if (ts > MAX_MODES) bad(`shape modes ${ts} exceed this reader's limit (MAX_MODES)`);
  let shapeCombined; let appBasis; let t;
  if (codec) {
    const basis = need(arrays, 'appearance_basis', ['<f2'], 2);
    const q = need(arrays, 'shape_combined', ['<f8'], 2);
    t = basis.shape[1];
    if (basis.shape[0] !== 3 * N || t < 1) bad('appearance_basis must be (3N, t)');
    if (q.shape[0] !== ts || q.shape[1] !== t) bad('shape_combined must be (t_s, t)');
    if (t > 2048) bad(`${t} combined modes exceed this reader's limit (MAX_CODEC_COMPONENTS = 2048)`);
    finite(basis, 'appearance_basis'); finite(q, 'shape_combined');
    shapeCombined = q.data;
    appBasis = basis.data;                 // float16 already widened to float32
  } else {
    const modes = need(arrays, 'appearance_modes', ['<f4'], 2);
    const q = need(arrays, 'combined_modes', ['<f8'], 2);
    const ta = modes.shape[1];
    t = q.shape[1];
    if (modes.shape[0] !== 3 * N) bad('appearance_modes rows != 3 * pixels');
    if (q.shape[0] !== ts + ta || t < 1) bad('combined_modes rows != shape + appearance modes');
    if (ta > MAX_MODES || t > MAX_MODES) bad("modes exceed this reader's limit (MAX_MODES)");
    finite(modes, 'appearance_modes'); finite(q, 'combined_modes');
    // P_a Q_a costs 3N t_a t multiply-adds, once: bounded, so a hostile file within the
    // size limits cannot ask for hours (GRID's full model: 0.5e9, about a second)
    if (3 * N * ta * t > MAX_FOLD_WORK) bad(`folding the appearance basis takes ${3 * N * ta * t} multiply-adds, beyond this reader's limit (MAX_FOLD_WORK = ${MAX_FOLD_WORK})`);
    shapeCombined = q.data.subarray(0, ts * t);
    // P_a Q_a in float64, stored float32 (as combined.py's Renderer does)
    appBasis = Float32Array.from(matmul(modes.data, 3 * N, ta, q.data.subarray(ts * t), t));
  }
  const cv = need(arrays, 'combined_variances', ['<f8'], 1);
  if (cv.shape[0] !== t) bad('combined_variances must be (t,)');
  for (const [a, name] of [[meanShape, 'mean_shape'], [shapeModes, 'shape_modes'], [appMean, 'appearance_mean']]) finite(a, name);
  const scaled = Float64Array.from(shapeCombined, (v) => v / ws);
  const fm = {
    id: parsed.id, format, p, t, nPixels: N,
    shapeMean: Float64Array.from(meanShape.data),
    shapeBasis: matmul(shapeModes.data, 2 * p, ts, scaled, t),
    appMean: Float32Array.from(appMean.data),
    appBasis,
    triangles: ref.triangles, refPoints: ref.points, refWidth: ref.width, refHeight: ref.height,
    maskFlat: ref.maskFlat, ringDst: ref.ringDst, ringSrc: ref.ringSrc, refBoxes: ref.boxes,
    segments: codec ? [] : segmentsOf(meta, arrays, p),
    plate: null,
  };
  fm.plate = codec ? await plateOf(meta, arrays, N) : null;
  return fm;
}

const SEGMENT_FIELDS = { mesh: '<f8', points: '<f8', triangles: '<i4', pixels: '<i4', pixel_triangles: '<i4',
  alpha: '<f4', mean: '<f4', modes: '<f4', variances: '<f8' };

function segmentsOf(meta, arrays, p) {
  const entries = meta.segment_list;
  const stray = Object.keys(arrays).filter((n) => n.startsWith('segment'));
  if (entries === undefined || entries === null) {
    if (stray.length) bad("segment arrays without meta 'segment_list'");
    return [];
  }
  if (!Array.isArray(entries) || entries.length > 99) bad("meta 'segment_list' must be a list of at most 99 segments");
  const expected = new Set();
  entries.forEach((_, i) => Object.keys(SEGMENT_FIELDS).forEach((f) => expected.add(`segment${String(i).padStart(2, '0')}_${f}`)));
  if (stray.length !== expected.size || stray.some((n) => !expected.has(n))) bad("segment arrays do not match meta 'segment_list'");
  return entries.map((e, i) => {
    const key = `segment${String(i).padStart(2, '0')}_`;
    const where = `segment ${i}: `;
    const a = {};
    for (const [f, dtype] of Object.entries(SEGMENT_FIELDS)) a[f] = need(arrays, key + f, [dtype], f === 'mesh' || f === 'points' || f === 'triangles' || f === 'pixels' || f === 'modes' ? 2 : 1);
    if (!e || typeof e !== 'object' || typeof e.predict !== 'boolean') bad(`${where}entry needs predict (bool)`);
    const m = a.mesh.shape[0];
    if (a.mesh.shape[1] !== p || m < 3 || a.points.shape[0] !== m) bad(`${where}mesh must be (m, ${p}) and points (m, 2)`);
    finite(a.mesh, `${where}mesh`); finite(a.mean, `${where}mean`); finite(a.modes, `${where}modes`); finite(a.alpha, `${where}alpha`);
    const ref = referenceOf(a.points, a.triangles, a.pixels, a.pixel_triangles, where);
    const n = a.pixels.shape[0];
    if (a.alpha.shape[0] !== n || a.mean.shape[0] !== 3 * n || a.modes.shape[0] !== 3 * n
      || a.variances.shape[0] !== a.modes.shape[1]) bad(`${where}alpha, mean, modes and variances disagree`);
    for (const v of a.alpha.data) if (!(v >= 0 && v <= 1)) bad(`${where}alpha must be in [0, 1]`);
    return { name: String(e.name), predict: e.predict, m, k: a.modes.shape[1], mesh: Float64Array.from(a.mesh.data),
      ref, alpha: Float32Array.from(a.alpha.data), mean: Float32Array.from(a.mean.data),
      modes: Float32Array.from(a.modes.data) };
  });
}

/**
 * The background plate (spec/model.md "Background plate"): arrays plate_png, plate_alpha
 * and meta 'plate', checked P1..P7 in order, all before the PNG is decoded but P7. Only a
 * codec model has one (a reader ignores the names in a full model).
 */
async function plateOf(meta, arrays, N) {
  const png = arrays.plate_png;
  const alpha = arrays.plate_alpha;
  const info = meta.plate;
  if (!png && !alpha && info === undefined) return null;
  const fail = (what) => bad(`plate: ${what}`);
  if (!png || !alpha || info === undefined) {
    fail("a plate needs arrays 'plate_png', 'plate_alpha' and meta 'plate' together");
  }
  if (png.dtype !== '<u1' || png.shape.length !== 1) fail("array 'plate_png' must be <u1 with 1 dimension");
  if (png.shape[0] > MAX_PLATE_PNG_BYTES) {
    fail(`array 'plate_png' is ${png.shape[0]} bytes, beyond this reader's limit (MAX_PLATE_PNG_BYTES = ${MAX_PLATE_PNG_BYTES})`);
  }
  if (alpha.dtype !== '<u1' || alpha.shape.length !== 1 || alpha.shape[0] !== N) {
    fail(`array 'plate_alpha' must be <u1 of shape (${N},)`);
  }
  const keys = info && typeof info === 'object' && !Array.isArray(info) ? Object.keys(info).sort() : [];
  const isInt = (v) => Number.isInteger(v);
  if (keys.join() !== 'clip,frame,height,width' || !isInt(info.width) || !isInt(info.height)
    || info.width < 1 || info.width > MAX_PLATE_SIDE || info.height < 1 || info.height > MAX_PLATE_SIDE
    || typeof info.clip !== 'string' || info.clip.length > 1024 || !isInt(info.frame) || info.frame < 0) {
    fail(`meta 'plate' must be {'width', 'height' (1..${MAX_PLATE_SIDE}), 'clip' (str), 'frame' (int >= 0)}`);
  }
  const { width, height } = info;
  const b = png.data;
  const SIGNATURE = [0x89, 0x50, 0x4e, 0x47, 0x0d, 0x0a, 0x1a, 0x0a];
  if (b.length < 8 + 25 || SIGNATURE.some((v, i) => b[i] !== v)) fail("array 'plate_png' is not a PNG (no PNG signature and IHDR)");
  const dv = new DataView(b.buffer, b.byteOffset, b.byteLength);
  const kind = String.fromCharCode(b[12], b[13], b[14], b[15]);
  if (dv.getUint32(8) !== 13 || kind !== 'IHDR') fail("array 'plate_png': the first chunk is not a 13-byte IHDR");
  const pw = dv.getUint32(16); const ph = dv.getUint32(20);
  if (b[24] !== 8 || b[25] !== 2 || b[28] !== 0) fail("array 'plate_png' must be 8-bit RGB, not interlaced");
  if (pw < 1 || pw > MAX_PLATE_SIDE || ph < 1 || ph > MAX_PLATE_SIDE) {
    fail(`array 'plate_png' is ${pw} x ${ph} pixels, beyond this reader's limit (MAX_PLATE_SIDE = ${MAX_PLATE_SIDE})`);
  }
  if (pw !== width || ph !== height) fail(`array 'plate_png' is ${pw} x ${ph}, meta 'plate' says ${width} x ${height}`);
  let bitmap;
  try {
    bitmap = await createImageBitmap(new Blob([b], { type: 'image/png' }),
      { colorSpaceConversion: 'none', premultiplyAlpha: 'none' });
  } catch (e) {
    fail(`array 'plate_png' does not decode as a ${width} x ${height} RGB PNG (${e.message})`);
  }
  if (bitmap.width !== width || bitmap.height !== height) fail(`array 'plate_png' does not decode as a ${width} x ${height} RGB PNG`);
  const canvas = typeof OffscreenCanvas !== 'undefined' ? new OffscreenCanvas(width, height)
    : Object.assign(document.createElement('canvas'), { width, height });
  const ctx = canvas.getContext('2d', { willReadFrequently: true });
  ctx.drawImage(bitmap, 0, 0);
  bitmap.close();
  const rgba = ctx.getImageData(0, 0, width, height).data;
  return { width, height, rgba, alpha: Uint8Array.from(alpha.data), meta: info };
}

// ------------------------------------------------------------------ per frame

/** Refuse a frame the model cannot draw: a pose of other than 4 numbers, more weights than
 *  the model has modes, NaN or infinity (model/combined.py check_c refuses the same). */
export function checkFrame(fm, pose, c) {
  if (!pose || pose.length !== 4) throw new RangeError(`render: frame.pose must hold 4 numbers (a, b, tx, ty), has ${pose ? pose.length : 'none'}`);
  if (!c || c.length > fm.t) throw new RangeError(`render: frame.c has ${c ? c.length : 'no'} weights, the model has ${fm.t}`);
  for (const v of pose) if (!Number.isFinite(v)) throw new RangeError('render: frame.pose holds NaN or infinity');
  for (const v of c) if (!Number.isFinite(v)) throw new RangeError('render: frame.c holds NaN or infinity');
}

/** Landmarks in the image of (pose, c) by equation (2); c shorter than t is zero-padded. */
export function posedLandmarks(fm, pose, c) {
  const p = fm.p; const t = fm.t;
  const n = Math.min(c.length, t);
  const out = new Float64Array(2 * p);
  const [a, b, tx, ty] = pose;
  for (let i = 0; i < p; i++) {
    let x = 0; let y = 0;
    const rx = 2 * i * t; const ry = rx + t;
    for (let j = 0; j < n; j++) { x += fm.shapeBasis[rx + j] * c[j]; y += fm.shapeBasis[ry + j] * c[j]; }
    x += fm.shapeMean[2 * i]; y += fm.shapeMean[2 * i + 1];
    out[2 * i] = a * x - b * y + tx;
    out[2 * i + 1] = b * x + a * y + ty;
  }
  return out;
}

/** The window [x0, y0, x1, y1) a face with these landmarks is drawn in, or null if off the canvas. */
export function faceBox(lm, width, height) {
  let mx = Infinity; let my = Infinity; let Mx = -Infinity; let My = -Infinity;
  for (let i = 0; i < lm.length; i += 2) {
    mx = Math.min(mx, lm[i]); Mx = Math.max(Mx, lm[i]);
    my = Math.min(my, lm[i + 1]); My = Math.max(My, lm[i + 1]);
  }
  if (!(Number.isFinite(mx) && Number.isFinite(my) && Number.isFinite(Mx) && Number.isFinite(My))) return null;
  const x0 = Math.max(Math.floor(mx), 0); const y0 = Math.max(Math.floor(my), 0);
  const x1 = Math.min(Math.ceil(Mx) + 1, width); const y1 = Math.min(Math.ceil(My) + 1, height);
  return x1 <= x0 || y1 <= y0 ? null : [x0, y0, x1, y1];
}

// numpy's np.round: half to even
function roundHalfEven(v) {
  const r = Math.round(v);
  return (r - v === 0.5 && r % 2 !== 0) ? r - 1 : r;
}

const XY_SHIFT = 16;
const XY_ONE = 65536;
const SHIFT = 4;                       // model/warp.py _SHIFT: vertices on 1/16 pixel
const sh = (v, k) => Math.floor(v / 2 ** k);          // int64 >> k (arithmetic)
const idiv = (a, b) => Math.trunc(a / b);             // C integer division (exact below 2^53)

/** cv2 clipLine on a size in 16.16 units; returns false when the line misses it. */
function clipLine(W, H, p) {
  const right = W - 1; const bottom = H - 1;
  let [x1, y1, x2, y2] = p;
  let c1 = (x1 < 0) + (x1 > right) * 2 + (y1 < 0) * 4 + (y1 > bottom) * 8;
  let c2 = (x2 < 0) + (x2 > right) * 2 + (y2 < 0) * 4 + (y2 > bottom) * 8;
  if ((c1 & c2) === 0 && (c1 | c2) !== 0) {
    let a;
    if (c1 & 12) { a = c1 < 8 ? 0 : bottom; x1 += idiv((a - y1) * (x2 - x1), y2 - y1); y1 = a; c1 = (x1 < 0) + (x1 > right) * 2; }
    if (c2 & 12) { a = c2 < 8 ? 0 : bottom; x2 += idiv((a - y2) * (x2 - x1), y2 - y1); y2 = a; c2 = (x2 < 0) + (x2 > right) * 2; }
    if ((c1 & c2) === 0 && (c1 | c2) !== 0) {
      if (c1) { a = c1 === 1 ? 0 : right; y1 += idiv((a - x1) * (y2 - y1), x2 - x1); x1 = a; c1 = 0; }
      if (c2) { a = c2 === 1 ? 0 : right; y2 += idiv((a - x2) * (y2 - y1), x2 - x1); x2 = a; c2 = 0; }
    }
  }
  p[0] = x1; p[1] = y1; p[2] = x2; p[3] = y2;
  return (c1 | c2) === 0;
}

/** cv2 Line2: the 8-connected outline of an edge in 16.16 fixed point. */
function line2(img, w, h, value, q) {
  const p = q.slice();
  if (!clipLine(w * XY_ONE, h * XY_ONE, p)) return;
  let [x1, y1, x2, y2] = p;
  let dx = x2 - x1; let dy = y2 - y1;
  const ax = Math.abs(dx); const ay = Math.abs(dy);
  let xStep; let yStep; let ecount;
  if (ax > ay) {
    if (dx < 0) { dy = -dy; [x1, x2] = [x2, x1]; [y1, y2] = [y2, y1]; }
    xStep = XY_ONE; yStep = idiv(dy * XY_ONE, ax % 2 === 0 ? ax + 1 : ax);
    ecount = sh(x2 - x1, XY_SHIFT);
  } else {
    if (dy < 0) { dx = -dx; [x1, x2] = [x2, x1]; [y1, y2] = [y2, y1]; }
    xStep = idiv(dx * XY_ONE, ay % 2 === 0 ? ay + 1 : ay); yStep = XY_ONE;
    ecount = sh(y2 - y1, XY_SHIFT);
  }
  x1 += XY_ONE >> 1; y1 += XY_ONE >> 1;
  const put = (x, y) => { if (x >= 0 && x < w && y >= 0 && y < h) img[y * w + x] = value; };
  put(sh(x2 + (XY_ONE >> 1), XY_SHIFT), sh(y2 + (XY_ONE >> 1), XY_SHIFT));
  if (ax > ay) {
    x1 = sh(x1, XY_SHIFT);
    for (; ecount >= 0; ecount--) { put(x1, sh(y1, XY_SHIFT)); x1++; y1 += yStep; }
  } else {
    y1 = sh(y1, XY_SHIFT);
    for (; ecount >= 0; ecount--) { put(sh(x1, XY_SHIFT), y1); x1 += xStep; y1++; }
  }
}

/** cv2.fillConvexPoly(img, v, value, LINE_8, shift = 4) on an Int32Array image. */
function fillConvexPoly(img, w, h, v, value) {
  const npts = v.length / 2;
  const delta = (1 << SHIFT) >> 1;
  const up = 2 ** (XY_SHIFT - SHIFT);
  let imin = 0;
  let xmin = v[0]; let xmax = v[0]; let ymin = v[1]; let ymax = v[1];
  let p0x = v[2 * (npts - 1)] * up; let p0y = v[2 * (npts - 1) + 1] * up;
  for (let i = 0; i < npts; i++) {
    const px = v[2 * i]; const py = v[2 * i + 1];
    if (py < ymin) { ymin = py; imin = i; }
    ymax = Math.max(ymax, py); xmax = Math.max(xmax, px); xmin = Math.min(xmin, px);
    line2(img, w, h, value, [p0x, p0y, px * up, py * up]);
    p0x = px * up; p0y = py * up;
  }
  xmin = sh(xmin + delta, SHIFT); xmax = sh(xmax + delta, SHIFT);
  ymin = sh(ymin + delta, SHIFT); ymax = sh(ymax + delta, SHIFT);
  if (npts < 3 || xmax < 0 || ymax < 0 || xmin >= w || ymin >= h) return;
  ymax = Math.min(ymax, h - 1);
  const edge = [{ idx: imin, di: 1, x: -XY_ONE, dx: 0, ye: ymin }, { idx: imin, di: npts - 1, x: -XY_ONE, dx: 0, ye: ymin }];
  let edges = npts;
  let y = ymin;
  const half = XY_ONE >> 1;
  do {
    for (let i = 0; i < 2; i++) {
      if (y >= edge[i].ye) {
        let idx0 = edge[i].idx; const di = edge[i].di;
        let idx = idx0 + di; if (idx >= npts) idx -= npts;
        for (; edges-- > 0;) {
          const ty = sh(v[2 * idx + 1] + delta, SHIFT);
          if (ty > y) {
            const xs = v[2 * idx0] * up; const xe = v[2 * idx] * up;
            edge[i].ye = ty;
            edge[i].dx = idiv((xe - xs) * 2 + (ty - y), 2 * (ty - y));
            edge[i].x = xs; edge[i].idx = idx;
            break;
          }
          idx0 = idx; idx += di; if (idx >= npts) idx -= npts;
        }
      }
    }
    if (edges < 0) break;
    if (y >= 0) {
      const [l, r] = edge[0].x > edge[1].x ? [1, 0] : [0, 1];
      let xx1 = sh(edge[l].x + half, XY_SHIFT); let xx2 = sh(edge[r].x + half, XY_SHIFT);
      if (xx2 >= 0 && xx1 < w) {
        if (xx1 < 0) xx1 = 0;
        if (xx2 >= w) xx2 = w - 1;
        img.fill(value, y * w + xx1, y * w + xx2 + 1);
      }
    }
    edge[0].x += edge[0].dx; edge[1].x += edge[1].dx;
  } while (++y <= ymax);
}

/**
 * Triangle index of every pixel of the w x h window whose (0, 0) is image pixel (x0, y0);
 * -1 outside. model/warp.py rasterise: degenerate triangles (|area| <= 1e-3) skipped, the
 * rest drawn smallest first (stable), so a shared edge goes to the larger triangle.
 */
export function rasterise(points, triangles, w, h, x0, y0, out = null) {
  const T = triangles.length / 3;
  const index = out && out.length === w * h ? out : new Int32Array(w * h);
  index.fill(-1);
  const areas = new Float64Array(T);
  for (let t = 0; t < T; t++) areas[t] = Math.abs(signedArea(points, triangles, t));
  const order = Array.from({ length: T }, (_, t) => t).sort((a, b) => areas[a] - areas[b]); // stable
  const v = new Array(6);
  for (const t of order) {
    if (!(areas[t] > 1e-3)) continue;
    for (let k = 0; k < 3; k++) {
      const q = triangles[3 * t + k];
      v[2 * k] = roundHalfEven((points[2 * q] - x0) * 16);
      v[2 * k + 1] = roundHalfEven((points[2 * q + 1] - y0) * 16);
    }
    fillConvexPoly(index, w, h, v, t);
  }
  return index;
}

/** Per triangle the affine (a0..a5: x' = a0 x + a1 y + a2, y' = a3 x + a4 y + a5) taking
 *  `src` vertices to `dst` vertices; a singular source triangle gets zeros. */
export function triangleAffines(src, dst, triangles) {
  const T = triangles.length / 3;
  const out = new Float64Array(6 * T);
  for (let t = 0; t < T; t++) {
    const i = triangles[3 * t]; const j = triangles[3 * t + 1]; const k = triangles[3 * t + 2];
    const x0 = src[2 * i]; const y0 = src[2 * i + 1];
    const x1 = src[2 * j]; const y1 = src[2 * j + 1];
    const x2 = src[2 * k]; const y2 = src[2 * k + 1];
    const det = x0 * (y1 - y2) - y0 * (x1 - x2) + (x1 * y2 - x2 * y1);
    if (!(Math.abs(det) > 1e-9)) continue;
    for (let d = 0; d < 2; d++) {
      const u0 = dst[2 * i + d]; const u1 = dst[2 * j + d]; const u2 = dst[2 * k + d];
      // solve [x y 1] [a b c]^T = u for the three vertices (Cramer)
      const a = (u0 * (y1 - y2) - y0 * (u1 - u2) + (u1 * y2 - u2 * y1)) / det;
      const b = (x0 * (u1 - u2) - u0 * (x1 - x2) + (x1 * u2 - x2 * u1)) / det;
      const c = (x0 * (y1 * u2 - y2 * u1) - y0 * (x1 * u2 - x2 * u1) + u0 * (x1 * y2 - x2 * y1)) / det;
      out[6 * t + 3 * d] = a; out[6 * t + 3 * d + 1] = b; out[6 * t + 3 * d + 2] = c;
    }
  }
  return out;
}

/**
 * The reference texture of c: RGBA bytes, refWidth x refHeight. RGB = clip(mean + basis c)
 * rounded (model/combined.py Renderer.texture), the edge ring copied from the nearest mask
 * pixel; A = the plate's face opacity (255 without a plate), ring included.
 */
export function faceTexture(fm, c, out = null) {
  const size = fm.refWidth * fm.refHeight * 4;
  let tex = out;
  if (!tex || tex.length !== size) {
    tex = new Uint8Array(size);
    const alpha = fm.plate ? fm.plate.alpha : null;
    for (let i = 0; i < fm.nPixels; i++) tex[4 * fm.maskFlat[i] + 3] = alpha ? alpha[i] : 255;
    for (let r = 0; r < fm.ringDst.length; r++) tex[4 * fm.ringDst[r] + 3] = tex[4 * fm.ringSrc[r] + 3];
  }
  const t = fm.t; const n = Math.min(c.length, t);
  const basis = fm.appBasis; const mean = fm.appMean;
  const cf = Float32Array.from(c.subarray ? c.subarray(0, n) : c.slice(0, n));
  for (let i = 0; i < fm.nPixels; i++) {
    const o = 4 * fm.maskFlat[i];
    for (let ch = 0; ch < 3; ch++) {
      const row = (3 * i + ch) * t;
      let g = 0;
      for (let j = 0; j < n; j++) g += basis[row + j] * cf[j];
      g = Math.fround(Math.fround(g) + mean[3 * i + ch]);
      g = g < 0 ? 0 : g > 255 ? 255 : g;
      tex[o + ch] = Math.floor(Math.fround(g + 0.5));
    }
  }
  for (let r = 0; r < fm.ringDst.length; r++) {
    const d = 4 * fm.ringDst[r]; const s = 4 * fm.ringSrc[r];
    tex[d] = tex[s]; tex[d + 1] = tex[s + 1]; tex[d + 2] = tex[s + 2];
  }
  return tex;
}

/** A segment's texture of weights w: Float32Array RGBA (RGB, or the RGB residual when
 *  predictive, and its alpha), model/segments.py SegmentRenderer.texture. */
export function segmentTexture(seg, w, out = null) {
  const ref = seg.ref;
  const size = ref.width * ref.height * 4;
  let tex = out;
  if (!tex || tex.length !== size) {
    tex = new Float32Array(size);
    for (let i = 0; i < ref.maskFlat.length; i++) tex[4 * ref.maskFlat[i] + 3] = seg.alpha[i];
  }
  const k = seg.k; const n = Math.min(w.length, k);
  for (let i = 0; i < ref.maskFlat.length; i++) {
    const o = 4 * ref.maskFlat[i];
    for (let ch = 0; ch < 3; ch++) {
      const row = (3 * i + ch) * k;
      let g = 0;
      for (let j = 0; j < n; j++) g += seg.modes[row + j] * Math.fround(w[j]);
      g = Math.fround(Math.fround(g) + seg.mean[3 * i + ch]);
      if (!seg.predict) g = g < 0 ? 0 : g > 255 ? 255 : g;
      tex[o + ch] = g;
    }
  }
  for (let r = 0; r < ref.ringDst.length; r++) {
    const d = 4 * ref.ringDst[r]; const s = 4 * ref.ringSrc[r];
    tex[d] = tex[s]; tex[d + 1] = tex[s + 1]; tex[d + 2] = tex[s + 2];
  }
  return tex;
}

/** A segment's mesh in the image: mesh (m x p) @ landmarks (p x 2). */
export function segmentPoints(seg, lm) {
  const m = seg.m; const p = lm.length / 2;
  const out = new Float64Array(2 * m);
  for (let i = 0; i < m; i++) {
    let x = 0; let y = 0;
    for (let j = 0; j < p; j++) { const v = seg.mesh[i * p + j]; x += v * lm[2 * j]; y += v * lm[2 * j + 1]; }
    out[2 * i] = x; out[2 * i + 1] = y;
  }
  return out;
}

/**
 * The per-frame geometry both renderers draw from: landmarks, the window, the triangle
 * index of each window pixel, and per triangle its image -> reference affine and the box
 * its reference triangle's samples are held to (model/combined.py Renderer.render),
 * float32 as there. Returns null when the face is off the canvas.
 */
export function frameGeometry(fm, pose, c, width, height, state = {}) {
  checkFrame(fm, pose, c);
  const lm = posedLandmarks(fm, pose, c);
  const box = faceBox(lm, width, height);
  if (!box) return null;
  const [x0, y0, x1, y1] = box;
  const w = x1 - x0; const h = y1 - y0;
  state.index = rasterise(lm, fm.triangles, w, h, x0, y0, state.index);
  const T = fm.triangles.length / 3;
  const aff = triangleAffines(lm, fm.refPoints, fm.triangles);
  if (!state.table || state.table.length !== 12 * T) state.table = new Float32Array(12 * T);
  const table = state.table;
  for (let t = 0; t < T; t++) {
    for (let k = 0; k < 6; k++) table[12 * t + k] = aff[6 * t + k];
    for (let k = 0; k < 4; k++) table[12 * t + 6 + k] = fm.refBoxes[4 * t + k];
  }
  return { lm, box, w, h, index: state.index, table };
}
