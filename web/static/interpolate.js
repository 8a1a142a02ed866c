// The player's interpolation plugins (plugins/interpolation.py), same names, same maths.
//
//   interpolators = {hold, linear, cubic, 'catmull-rom'}: each (frames, t) -> frame
//     frames: decoded frames [{pts, pose: Float64Array(4), c: Float64Array, segments}], at
//             least one, distinct pts, any order (sorted here); every frame the same length;
//     t:      the stream time wanted, in frame periods (any number: outside the known pts
//             every one but hold continues the end line, as the Python ones do);
//     frame:  {pts: t, pose, c, segments}: pose and c interpolated as one vector (pose then
//             c, FrameParams.vector); segments are never interpolated: those of the newest
//             frame at or before t (player/timeline.py segments_at), [] if none.
//   interpolateVectors(name, times, values, query) -> Float64Array[]: the plugin itself,
//     Interpolator.interpolate(times (n,), values (n, d), query (m,)) of the Python side.
//
// Bad input (no frames, NaN, repeated pts, mixed lengths) throws RangeError naming it.
//
// References: M. Unser, "Splines: a perfect fit for signal and image processing", IEEE
// Signal Processing Magazine 16(6), 1999 (the cubic B-spline prefilter); E. Catmull and
// R. Rom, "A class of local interpolating splines", 1974.

const POLE = Math.sqrt(3) - 2;           // the cubic B-spline prefilter's pole
const EPS = 1e-6;                        // player/timeline.py _EPS
const MAX_FRAMES = 4096;                 // a timeline holds 2 x 32 frames; far more is a bug

function checkSamples(times, values, query) {
  const n = times.length;
  if (n === 0) throw new RangeError('interpolate: times is empty; at least one known sample is needed');
  if (values.length !== n) throw new RangeError(`interpolate: values must have ${n} rows, has ${values.length}`);
  const d = values[0].length;
  for (let i = 0; i < n; i++) {
    if (values[i].length !== d) throw new RangeError(`interpolate: values[${i}] has ${values[i].length} entries, values[0] ${d}`);
    if (!Number.isFinite(times[i]) || !Array.prototype.every.call(values[i], Number.isFinite)) {
      throw new RangeError('interpolate: times, values and query must be finite');
    }
    if (i > 0 && !(times[i] > times[i - 1])) throw new RangeError('interpolate: times must be strictly increasing');
  }
  if (!Array.prototype.every.call(query, Number.isFinite)) throw new RangeError('interpolate: times, values and query must be finite');
  return d;
}

// first index i with times[i] > q (numpy searchsorted side="right")
function searchRight(times, q) {
  let lo = 0; let hi = times.length;
  while (lo < hi) { const mid = (lo + hi) >> 1; if (times[mid] <= q) lo = mid + 1; else hi = mid; }
  return lo;
}

const clip = (v, lo, hi) => Math.min(Math.max(v, lo), hi);

function linearOutside(t, v, q, out) {
  const n = t.length;
  const d = v[0].length;
  if (n === 1) { for (let k = 0; k < q.length; k++) out[k] = Float64Array.from(v[0]); return out; }
  for (let k = 0; k < q.length; k++) {
    if (q[k] < t[0]) {
      const o = new Float64Array(d);
      for (let j = 0; j < d; j++) o[j] = v[0][j] + (q[k] - t[0]) * ((v[1][j] - v[0][j]) / (t[1] - t[0]));
      out[k] = o;
    } else if (q[k] > t[n - 1]) {
      const o = new Float64Array(d);
      for (let j = 0; j < d; j++) o[j] = v[n - 1][j] + (q[k] - t[n - 1]) * ((v[n - 1][j] - v[n - 2][j]) / (t[n - 1] - t[n - 2]));
      out[k] = o;
    }
  }
  return out;
}

function hold(t, v, q) {
  checkSamples(t, v, q);
  return Array.from(q, (x) => Float64Array.from(v[clip(searchRight(t, x + 1e-9) - 1, 0, t.length - 1)]));
}

function linear(t, v, q) {
  const d = checkSamples(t, v, q);
  const n = t.length;
  if (n === 1) return Array.from(q, () => Float64Array.from(v[0]));
  const out = Array.from(q, (x) => {
    const i = clip(searchRight(t, x) - 1, 0, n - 2);
    const w = (x - t[i]) / (t[i + 1] - t[i]);
    const o = new Float64Array(d);
    for (let j = 0; j < d; j++) o[j] = (1 - w) * v[i][j] + w * v[i + 1][j];
    return o;
  });
  return linearOutside(t, v, q, out);
}

/** Cubic B-spline coefficients with mirror ends (Unser 1999, Box 2), one column per entry. */
export function bsplineCoefficients(samples) {
  const n = samples.length;
  const d = samples[0].length;
  if (n === 1) return [Float64Array.from(samples[0])];
  const z = POLE;
  const c = samples.map((row) => Float64Array.from(row, (x) => x * 6));
  const cp = Array.from({ length: n }, () => new Float64Array(d));
  const cm = Array.from({ length: n }, () => new Float64Array(d));
  const zn1 = z ** (n - 1);
  const z2n2 = z ** (2 * n - 2);
  for (let j = 0; j < d; j++) {
    let c0 = 0;
    for (let k = 0; k < n; k++) c0 += c[k][j] * (z ** k + z ** (2 * n - 2 - k));
    c0 -= c[n - 1][j] * zn1;
    cp[0][j] = (c0 - c[0][j] * z2n2) / (1 - z2n2);
  }
  for (let k = 1; k < n; k++) for (let j = 0; j < d; j++) cp[k][j] = c[k][j] + z * cp[k - 1][j];
  for (let j = 0; j < d; j++) cm[n - 1][j] = (z / (z * z - 1)) * (cp[n - 1][j] + z * cp[n - 2][j]);
  for (let k = n - 2; k >= 0; k--) for (let j = 0; j < d; j++) cm[k][j] = z * (cm[k + 1][j] - cp[k][j]);
  return cm;
}

function beta3(x) {
  const a = Math.abs(x);
  return a < 1 ? 2 / 3 - a * a + a ** 3 / 2 : a < 2 ? (2 - a) ** 3 / 6 : 0;
}

function mirror(k, n) {
  if (n === 1) return 0;
  const period = 2 * n - 2;
  const m = ((k % period) + period) % period;
  return m < n ? m : period - m;
}

/** The interpolating cubic spline with natural ends on knots t (scipy make_interp_spline
 *  k=3, bc_type="natural"): second derivatives M from the tridiagonal system. */
function naturalSpline(t, v, x, d) {
  const n = t.length;
  const h = Array.from({ length: n - 1 }, (_, i) => t[i + 1] - t[i]);
  const M = Array.from({ length: n }, () => new Float64Array(d));
  // Thomas algorithm on rows 1..n-2 (M0 = M_{n-1} = 0)
  const sub = new Float64Array(n); const diag = new Float64Array(n); const sup = new Float64Array(n);
  const rhs = Array.from({ length: n }, () => new Float64Array(d));
  for (let i = 1; i < n - 1; i++) {
    sub[i] = h[i - 1]; diag[i] = 2 * (h[i - 1] + h[i]); sup[i] = h[i];
    for (let j = 0; j < d; j++) rhs[i][j] = 6 * ((v[i + 1][j] - v[i][j]) / h[i] - (v[i][j] - v[i - 1][j]) / h[i - 1]);
  }
  for (let i = 2; i < n - 1; i++) {
    const m = sub[i] / diag[i - 1];
    diag[i] -= m * sup[i - 1];
    for (let j = 0; j < d; j++) rhs[i][j] -= m * rhs[i - 1][j];
  }
  for (let i = n - 2; i >= 1; i--) {
    for (let j = 0; j < d; j++) M[i][j] = (rhs[i][j] - (i < n - 2 ? sup[i] * M[i + 1][j] : 0)) / diag[i];
  }
  const i = clip(searchRight(t, x) - 1, 0, n - 2);
  const a = (t[i + 1] - x) / h[i]; const b = (x - t[i]) / h[i];
  const o = new Float64Array(d);
  for (let j = 0; j < d; j++) {
    o[j] = a * v[i][j] + b * v[i + 1][j]
      + ((a ** 3 - a) * M[i][j] + (b ** 3 - b) * M[i + 1][j]) * (h[i] * h[i]) / 6;
  }
  return o;
}

function cubic(t, v, q) {
  const d = checkSamples(t, v, q);
  const n = t.length;
  if (n < 3) return linear(t, v, q);
  const out = new Array(q.length);
  const s0 = t[1] - t[0];
  let uniform = true;
  for (let i = 1; i < n; i++) if (!(Math.abs(t[i] - t[i - 1] - s0) <= 1e-12 + 1e-9 * Math.abs(s0))) uniform = false;
  const coef = uniform ? bsplineCoefficients(v) : null;
  q.forEach((x, k) => {
    if (!(x >= t[0] && x <= t[n - 1])) return;
    if (!uniform) { out[k] = naturalSpline(t, v, x, d); return; }
    const u = (x - t[0]) / s0;
    const base = Math.floor(u);
    const acc = new Float64Array(d);
    for (let off = -1; off <= 2; off++) {
      const kk = base + off;
      const w = beta3(u - kk);
      const row = coef[mirror(kk, n)];
      for (let j = 0; j < d; j++) acc[j] += w * row[j];
    }
    out[k] = acc;
  });
  return linearOutside(t, v, q, out);
}

function catmullRom(t, v, q) {
  const d = checkSamples(t, v, q);
  const n = t.length;
  if (n < 3) return linear(t, v, q);
  const m = Array.from({ length: n }, () => new Float64Array(d));
  for (let j = 0; j < d; j++) {
    for (let i = 1; i < n - 1; i++) m[i][j] = (v[i + 1][j] - v[i - 1][j]) / (t[i + 1] - t[i - 1]);
    m[0][j] = (v[1][j] - v[0][j]) / (t[1] - t[0]);
    m[n - 1][j] = (v[n - 1][j] - v[n - 2][j]) / (t[n - 1] - t[n - 2]);
  }
  const out = Array.from(q, (x) => {
    const i = clip(searchRight(t, x) - 1, 0, n - 2);
    const h = t[i + 1] - t[i];
    const s = (x - t[i]) / h;
    const h00 = 2 * s ** 3 - 3 * s ** 2 + 1; const h10 = s ** 3 - 2 * s ** 2 + s;
    const h01 = -2 * s ** 3 + 3 * s ** 2; const h11 = s ** 3 - s ** 2;
    const o = new Float64Array(d);
    for (let j = 0; j < d; j++) o[j] = h00 * v[i][j] + h10 * h * m[i][j] + h01 * v[i + 1][j] + h11 * h * m[i + 1][j];
    return o;
  });
  return linearOutside(t, v, q, out);
}

const PLUGINS = { hold, linear, cubic, 'catmull-rom': catmullRom };

/** Interpolator.interpolate of the named plugin: vectors at `query` from `values` at `times`. */
export function interpolateVectors(name, times, values, query) {
  const plugin = PLUGINS[name];
  if (!plugin) throw new RangeError(`interpolate: unknown interpolator '${name}' (known: ${Object.keys(PLUGINS).join(', ')})`);
  return plugin(Array.from(times), values, Array.from(query));
}

function frameInterpolator(name) {
  return (frames, t) => {
    if (!Array.isArray(frames) || frames.length === 0) throw new RangeError('interpolate: frames is empty');
    if (frames.length > MAX_FRAMES) throw new RangeError(`interpolate: ${frames.length} frames, at most ${MAX_FRAMES}`);
    if (!Number.isFinite(t)) throw new RangeError(`interpolate: t must be a finite number, got ${t}`);
    const sorted = frames.slice().sort((a, b) => a.pts - b.pts);
    const nc = sorted[0].c.length;
    const values = sorted.map((f, i) => {
      if (f.pose.length !== 4 || f.c.length !== nc) throw new RangeError(`interpolate: frame ${i} has ${f.pose.length} pose and ${f.c.length} c entries, frame 0 4 and ${nc}`);
      const row = new Float64Array(4 + nc);
      row.set(f.pose); row.set(f.c, 4);
      return row;
    });
    const [vector] = PLUGINS[name](sorted.map((f) => f.pts), values, [t]);
    let segments = [];
    for (const f of sorted) if (f.pts <= t + EPS) segments = f.segments || [];
    return { pts: t, pose: vector.slice(0, 4), c: vector.slice(4), segments };
  };
}

export const interpolators = Object.freeze(Object.fromEntries(Object.keys(PLUGINS).map((n) => [n, frameInterpolator(n)])));
