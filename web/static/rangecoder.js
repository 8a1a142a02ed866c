// The range decoder of the facecast bitstream (spec/bitstream.md, "The range decoder",
// "Codes", "Contexts"): binary decisions with adaptive 16-bit contexts, bypass and fixed
// decisions, Exp-Golomb codes, the 4-bit tree and the residual binarisation.
//
// Every quantity stays a Number below 2^53: range, code and bound are 32-bit unsigned
// values ((range >>> 16) * p < 2^32), and the longest Exp-Golomb value, 2^41 - 1 (prefix
// limit 40) shifted by k = 4 bits, is below 2^46. Each shift consumes a payload byte and
// a shift past the payload is an error (check P6), so the work on a packet is bounded by
// its length.

export class BitstreamError extends Error {
  constructor(message) {
    super(message);
    this.name = 'BitstreamError';
  }
}

export const N_CONTEXTS = 475;
export const CTX_PRED = 225;          // residual contexts of predicted and long-term mode
export const CTX_GAP = 450;
export const CTX_Q_CHANGE = 451;
export const CTX_FRAMES = 452;        // the 4-bit tree of n_frames - 1: 15 contexts
export const CTX_SEGMENT_OPEN = 467;  // + s, s = 0..7

const TOP = 0x1000000;                // 2^24: a shift below this range
const PROB_ONE = 65536;
const HALF = 32768;
const UNARY_BINS = 8;
const ESCAPE_LIMIT = 20;              // prefix limit of a residual's escape

// Powers of two 2^0 .. 2^60 by doubling (exact; no dependence on Math.pow's accuracy).
export const POW2 = (() => {
  const out = new Float64Array(61);
  out[0] = 1;
  for (let i = 1; i < out.length; i++) out[i] = out[i - 1] * 2;
  return out;
})();

const INIT_ZERO = [64512, 64512, 64512, 64512, 63878, 60668, 55112, 47675, 39399, 31323, 24148,
  18184, 13456, 9829, 7114, 5114, 3659, 2609, 1856, 1318, 1024, 1024, 1024, 1024, 1024];
const INIT_MORE = [64512, 64512, 64512, 64512, 64512, 64336, 61662, 56667, 49603, 41427, 33222,
  25786, 33222, 25786, 33222, 25786, 33222, 25786, 33222, 25786, 33222, 25786, 33222, 25786, 33222];

// The initial contexts: in both banks each class's zero flag then its eight unary bins;
// 450..474 at one half. A probability stays in 1..65535 under adaptation, so 16 bits hold it.
export const INITIAL_CONTEXTS = (() => {
  const ctx = new Uint16Array(N_CONTEXTS).fill(HALF);
  for (const bank of [0, CTX_PRED]) {
    for (let n = 0; n < 25; n++) {
      ctx[bank + 9 * n] = INIT_ZERO[n];
      for (let i = 1; i <= UNARY_BINS; i++) ctx[bank + 9 * n + i] = INIT_MORE[n];
    }
  }
  return ctx;
})();

export function initialContexts() {
  return INITIAL_CONTEXTS.slice();
}

/** Decisions from a packet's payload: bytes start .. end - 1 of `bytes`. */
export class RangeDecoder {
  constructor(bytes, start, end) {
    this.bytes = bytes;
    this.start = start;
    this.end = end;
    this.pos = start + 4;             // the next byte a shift reads (S = pos - start - 4)
    let code = 0;
    for (let i = 0; i < 4; i++) {
      code = code * 256 + (start + i < end ? bytes[start + i] : 0);
    }
    this.code = code;
    this.range = 0xFFFFFFFF;
    if (code === 0xFFFFFFFF) {        // P5: a real encoder's value lies inside its first interval
      throw new BitstreamError('packet: the payload does not start inside the coder\'s interval');
    }
  }

  shift() {
    const pos = this.pos;
    if (pos - 4 >= this.end) {        // P6: S = L
      throw new BitstreamError('packet: truncated (the payload ran past the packet\'s end)');
    }
    const byte = pos < this.end ? this.bytes[pos] : 0;
    this.pos = pos + 1;
    this.code = ((this.code << 8) | byte) >>> 0;
    this.range = (this.range << 8) >>> 0;
  }

  /** A decision at probability p / 65536 of a 0, no context (fixed(p); bypass is p = 32768). */
  fixed(p) {
    const bound = (this.range >>> 16) * p;
    let d;
    if (this.code < bound) {
      this.range = bound;
      d = 0;
    } else {
      this.code -= bound;
      this.range -= bound;
      d = 1;
    }
    while (this.range < TOP) this.shift();
    return d;
  }

  bypass() {
    return this.fixed(HALF);
  }

  /** A context decision bit(x): uses, then adapts, ctx[x] (computed from the value before). */
  bit(ctx, x) {
    const p = ctx[x];
    const bound = (this.range >>> 16) * p;
    let d;
    if (this.code < bound) {
      this.range = bound;
      ctx[x] = p + ((PROB_ONE - p) >> 5);
      d = 0;
    } else {
      this.code -= bound;
      this.range -= bound;
      ctx[x] = p - (p >> 5);
      d = 1;
    }
    while (this.range < TOP) this.shift();
    return d;
  }

  /** n bypass decisions as an unsigned integer, the first most significant (n <= 45). */
  bits(n) {
    let v = 0;
    for (let i = 0; i < n; i++) v = v * 2 + this.fixed(HALF);
    return v;
  }

  eg0(limit, name) {
    let z = 0;
    while (this.fixed(HALF) === 0) {
      z += 1;
      if (z > limit) {
        throw new BitstreamError(`${name}: Exp-Golomb prefix longer than ${limit} bits`);
      }
    }
    return POW2[z] - 1 + this.bits(z);
  }

  egk(k, limit, name) {
    return this.eg0(limit, name) * POW2[k] + this.bits(k);
  }

  signed(limit, name) {
    const u = this.eg0(limit, name);
    return u % 2 === 0 ? u / 2 : -(u + 1) / 2;
  }

  tree4(ctx, base) {
    let node = 1;
    for (let i = 0; i < 4; i++) node = 2 * node + this.bit(ctx, base + node - 1);
    return node - 16;
  }

  /** A residual index: `base` is its class's zero-flag context, `raw` its raw bits. */
  residual(ctx, base, raw, name) {
    if (this.bit(ctx, base) === 0) return 0;
    const negative = this.fixed(HALF);
    let high = 0;
    while (high < UNARY_BINS && this.bit(ctx, base + 1 + high) === 1) high += 1;
    if (high === UNARY_BINS) high += this.eg0(ESCAPE_LIMIT, name);
    // high < 2^21 + 8 and raw <= 7: m < 2^29, so the shift stays within 32 bits
    const m = raw > 0 ? high * (1 << raw) + this.bits(raw) : high;
    return negative === 1 ? -(m + 1) : m + 1;
  }

  /** Check P9: the payload ends exactly where the termination rule says. */
  finish() {
    const s = this.pos - 4;           // absolute index of payload byte S
    let w = 0;
    for (let i = 0; i < 4; i++) w = w * 256 + (s + i < this.end ? this.bytes[s + i] : 0);
    const low = (w - this.code + 0x100000000) % 0x100000000;
    let n = 0;
    let v = 0;
    for (; n <= 4; n++) {
      const unit = POW2[32 - 8 * n];
      v = Math.ceil(low / unit) * unit;
      if (v < low + this.range) break;
    }
    const consumed = s - this.start;
    if (this.end - this.start !== consumed + n || v % 0x100000000 !== w) {
      throw new BitstreamError(`packet: length ${this.end - this.start} bytes, but its contents `
        + `end after ${consumed + n} (truncated, padded or corrupt)`);
    }
  }
}
