// The facecast bitstream, versions 1 and 2, decoder side (spec/bitstream.md): the stream
// header, the per-stream tables, packets (intra, predicted, long-term), the stream file,
// and concealment of a lost long-term reference as codec/bitstream.py's
// Decoder(conceal=True) does it. Written from the spec; each check carries its number.
//
//   const header = parseStreamHeader(bytes);            // or splitStream(fileBytes).header
//   const decoder = new Decoder(header, model);         // model: {combinedVariances, ...}
//   for (const packet of packets) for (const frame of decoder.decode(packet)) ...
//
// Arithmetic: binary64 in the spec's order (JS has no fused multiply-add, so results are
// bit for bit the reference's). A pts is a Number while it is below 2^53, a BigInt beyond
// (the spec's integers are unbounded; a hostile stream can push pts past 2^53).

import {
  BitstreamError, RangeDecoder, INITIAL_CONTEXTS, POW2,
  CTX_PRED, CTX_GAP, CTX_Q_CHANGE, CTX_FRAMES, CTX_SEGMENT_OPEN,
} from './rangecoder.js';

export { BitstreamError };

export const MAX_PACKET_BYTES = 65535;
export const MAX_SEGMENTS = 8;
export const HEADER_MIN_BYTES = 49;
export const HEADER_MAX_BYTES = 1222;
const FIXED_BYTES = 45;
const VALUE_LIMIT = POW2[40];
const PTS_LIMIT = 40;         // Exp-Golomb prefix limits (spec, "Payload syntax")
const Q_LIMIT = 9;
const P_LONG_TERM = 64512;    // fixed(64512): the kind, then "regular", of a version-2 packet
const P_REGULAR = 64512;

const INTRA = 0;
const PREDICTED = 1;
const LONG_TERM = 2;

const RHO = [0, 0.5, 0.75, 1];
const SHIFT = [0, 0, -1, -4];
// M[j] = 2^(j/8) as the spec's binary64 literals (0x1.172b83c7d517bp+0 ... as exact decimals)
const MANTISSA = [
  1.0, hexFloat('172b83c7d517b'), hexFloat('306fe0a31b715'), hexFloat('4bfdad5362a27'),
  hexFloat('6a09e667f3bcd'), hexFloat('8ace5422aa0db'), hexFloat('ae89f995ad3ad'),
  hexFloat('d5818dcfba487'),
];

/** 0x1.<13 hex digits>p+0 as a Number, exactly (52 fraction bits through a DataView). */
function hexFloat(fraction) {
  const view = new DataView(new ArrayBuffer(8));
  const bits = (0x3FFn << 52n) | BigInt('0x' + fraction);
  view.setBigUint64(0, bits);
  return view.getFloat64(0);
}

/** step(q) for q in 0..255: M[q mod 8] * 2^(floor(q / 8) - 16), an exact scaling. */
const STEP = (() => {
  const out = new Float64Array(256);
  for (let q = 0; q < 256; q++) out[q] = MANTISSA[q & 7] * POW2[q >> 3] / POW2[16];
  return out;
})();

export function stepOf(code) {
  return STEP[code];
}

// ---------------------------------------------------------------- CRC-32 (ISO-HDLC)

const CRC_TABLE = (() => {
  const t = new Uint32Array(256);
  for (let n = 0; n < 256; n++) {
    let c = n;
    for (let k = 0; k < 8; k++) c = c & 1 ? 0xEDB88320 ^ (c >>> 1) : c >>> 1;
    t[n] = c >>> 0;
  }
  return t;
})();

export function crc32(bytes, start = 0, end = bytes.length) {
  let c = 0xFFFFFFFF;
  for (let i = start; i < end; i++) c = CRC_TABLE[(c ^ bytes[i]) & 0xFF] ^ (c >>> 8);
  return (c ^ 0xFFFFFFFF) >>> 0;
}

// ---------------------------------------------------------------- the stream header

const ceil4 = (n) => (n + 3) >> 2;

function rhoCodes(bytes, at, n, name) {
  const codes = new Array(n);
  for (let i = 0; i < n; i++) codes[i] = (bytes[at + (i >> 2)] >> (2 * (i & 3))) & 3;
  if (n % 4 !== 0 && (bytes[at + ceil4(n) - 1] >> (2 * (n % 4))) !== 0) {
    throw new BitstreamError(`${name}: unused bits of the last rho byte are not zero`);
  }
  return codes;
}

function toUint8Array(bytes, what) {
  if (bytes instanceof Uint8Array) return bytes;
  if (bytes instanceof ArrayBuffer) return new Uint8Array(bytes);
  throw new TypeError(`${what}: expected a Uint8Array`);
}

/** Checks H1..H15 on the start of `bytes`; the parsed header (its `size` says how long). */
function parseHeaderPrefix(bytes) {
  const n = bytes.length;
  if (n < FIXED_BYTES) throw new BitstreamError(`header: truncated (${n} bytes, at least ${HEADER_MIN_BYTES})`);   // H1
  if (bytes[0] !== 0x46 || bytes[1] !== 0x43 || bytes[2] !== 0x53 || bytes[3] !== 0x54) {
    throw new BitstreamError('magic: the first bytes are not "FCST": not a facecast stream');   // H2
  }
  const version = bytes[4];
  if (version !== 1 && version !== 2) {
    throw new BitstreamError(`version: ${version}, this decoder reads versions 1 and 2`);   // H3
  }
  const nC = bytes[25];
  const nSegments = bytes[26];
  if (nSegments > MAX_SEGMENTS) throw new BitstreamError(`n_segments: ${nSegments}, at most ${MAX_SEGMENTS}`);   // H4
  let pos = FIXED_BYTES + ceil4(nC);
  let longTermBytes = 5 + ceil4(nC);
  const segmentAt = [];
  for (let s = 0; s < nSegments; s++) {                                 // H5
    if (n <= pos) throw new BitstreamError(`header: truncated in segment ${s} (${n} bytes)`);
    segmentAt.push(pos);
    longTermBytes += ceil4(bytes[pos]);
    pos += 2 + ceil4(bytes[pos]);
  }
  const tableEnd = pos;
  const size = pos + (version === 2 ? longTermBytes : 0) + 4;
  if (n < size) throw new BitstreamError(`header: truncated (${n} bytes, this one needs ${size})`);   // H6
  const view = new DataView(bytes.buffer, bytes.byteOffset, size);
  if (view.getUint32(size - 4, true) !== crc32(bytes, 0, size - 4)) {   // H7
    throw new BitstreamError('crc: the header\'s CRC-32 does not match its bytes (corrupt)');
  }
  const rho = rhoCodes(bytes, FIXED_BYTES, nC, 'rho');                  // H8
  const segments = segmentAt.map((at, s) => ({                          // H9
    n: bytes[at], step: bytes[at + 1], rho: rhoCodes(bytes, at + 2, bytes[at], `segment[${s}].rho`),
  }));
  const rateNum = view.getUint16(21, true);
  const rateDen = view.getUint16(23, true);
  if (rateNum === 0 || rateDen === 0) {                                 // H10
    throw new BitstreamError(`rate: ${rateNum}/${rateDen} frames per second; both must be at least 1`);
  }
  const offsetCode = bytes[44];
  if (offsetCode > 32) throw new BitstreamError(`offset_code: ${offsetCode}, at most 32`);   // H11
  let longTerm = null;
  if (version === 2) {
    const refSpacing = bytes[tableEnd];
    if (refSpacing < 2 || refSpacing > 128) {                           // H12
      throw new BitstreamError(`ref_spacing: ${refSpacing}, must be 2..128`);
    }
    const poseClasses = [];
    for (let j = 0; j < 4; j++) {                                       // H13
      const z = bytes[tableEnd + 1 + j];
      if (z > 24) throw new BitstreamError(`pose_ltr_class[${j}]: ${z}, classes are 0..24`);
      poseClasses.push(z);
    }
    let at = tableEnd + 5;
    const ltrRho = rhoCodes(bytes, at, nC, 'ltr_rho');                  // H14
    at += ceil4(nC);
    const segmentRho = segments.map((seg, s) => {                       // H15
      const codes = rhoCodes(bytes, at, seg.n, `segment[${s}].ltr_rho`);
      at += ceil4(seg.n);
      return codes;
    });
    longTerm = { refSpacing, poseClasses, rho: ltrRho, segmentRho };
  }
  let modelId = '';
  for (let i = 5; i < 21; i++) modelId += bytes[i].toString(16).padStart(2, '0');
  const poseStep = [];
  const poseOrigin = [];
  const poseIntraClass = [];
  const posePredClass = [];
  for (let j = 0; j < 4; j++) {
    poseStep.push(bytes[28 + j]);
    poseOrigin.push(view.getInt16(32 + 2 * j, true));
    poseIntraClass.push(8 + (bytes[40 + j] >> 4));
    posePredClass.push(bytes[40 + j] & 15);
  }
  return {
    version, modelId, rateNum, rateDen, nC, nSegments, cStep: bytes[27], poseStep, poseOrigin,
    poseIntraClass, posePredClass, offsetCode, rho, segments, longTerm, size,
    bytes: bytes.slice(0, size),
  };
}

/** Parse exactly one stream header (checks H1..H16). */
export function parseStreamHeader(bytes) {
  bytes = toUint8Array(bytes, 'parseStreamHeader');
  const header = parseHeaderPrefix(bytes);
  if (bytes.length > header.size) {                                     // H16
    throw new BitstreamError(`header: ${bytes.length - header.size} bytes after the header's CRC`);
  }
  return header;
}

// ---------------------------------------------------------------- the stream file

/** A stream file's header and packets (checks H1..H15, then F1..F4; errors start "stream: "). */
export function splitStream(bytes) {
  bytes = toUint8Array(bytes, 'splitStream');
  let header;
  try {
    header = parseHeaderPrefix(bytes);
  } catch (err) {
    if (err instanceof BitstreamError) throw new BitstreamError(`stream: ${err.message}`);
    throw err;
  }
  const packets = [];
  const n = bytes.length;
  let pos = header.size;
  while (pos < n) {
    const start = pos;
    let length = 0;
    let shift = 0;
    for (;;) {
      if (pos >= n) throw new BitstreamError(`stream: packet ${packets.length}: length truncated at byte ${start}`);   // F1
      const byte = bytes[pos++];
      length += (byte & 0x7F) * POW2[shift];
      shift += 7;
      if ((byte & 0x80) === 0) break;
      if (shift >= 21) throw new BitstreamError(`stream: packet ${packets.length}: length field longer than 3 bytes`);   // F2
    }
    if (length < 1 || length > MAX_PACKET_BYTES) {                     // F3
      throw new BitstreamError(`stream: packet ${packets.length}: length ${length}, must be 1..${MAX_PACKET_BYTES}`);
    }
    if (length > n - pos) {                                             // F4
      throw new BitstreamError(`stream: packet ${packets.length}: ${length} bytes promised, ${n - pos} left in the file (truncated)`);
    }
    packets.push(bytes.slice(pos, pos + length));
    pos += length;
  }
  return { header, packets };
}

// ---------------------------------------------------------------- per-stream tables

/** class_of(V, step): the largest n in 24..1 with (step * step) * 2^(n - 8) <= V, else 0. */
function classOf(variance, step) {
  const base = step * step;
  for (let n = 24; n >= 1; n--) {
    const scaled = n >= 8 ? base * POW2[n - 8] : base / POW2[8 - n];
    if (scaled <= variance) return n;
  }
  return 0;
}

const clampClass = (z) => Math.min(Math.max(z, 0), 24);
const rawBits = (z) => Math.max(0, ((z - 8) >> 1) - 1);

function componentNames(nC, segments) {
  const names = ['pose.a', 'pose.b', 'pose.tx', 'pose.ty'];
  for (let i = 0; i < nC; i++) names.push(`c[${i}]`);
  segments.forEach((seg, s) => { for (let i = 0; i < seg.n; i++) names.push(`segment[${s}][${i}]`); });
  return names;
}

function variancesOf(values, what) {
  if (values === undefined || values === null || typeof values.length !== 'number') {
    throw new TypeError(`model: ${what} must be an array of numbers`);
  }
  return Float64Array.from(values, Number);
}

/** Checks M1..M4, then every component's step code, predictors, origin and classes. */
function streamTables(header, model) {
  if (model === null || typeof model !== 'object') throw new TypeError('model: expected an object');
  if (model.modelId !== undefined && String(model.modelId).toLowerCase() !== header.modelId) {   // M1
    throw new BitstreamError(`model_id: the stream is for model ${header.modelId}, this decoder holds model ${model.modelId}`);
  }
  const cVar = variancesOf(model.combinedVariances, 'combinedVariances');
  const segVar = (model.segmentVariances ?? []).map((v, s) => variancesOf(v, `segmentVariances[${s}]`));
  if (header.nC > cVar.length) {                                        // M2
    throw new BitstreamError(`n_c: the stream codes ${header.nC} components, the model has ${cVar.length}`);
  }
  if (header.nSegments > segVar.length) {                               // M3
    throw new BitstreamError(`n_segments: the stream codes ${header.nSegments} segments, the model has ${segVar.length}`);
  }
  header.segments.forEach((seg, s) => {                                 // M4
    if (seg.n > segVar[s].length) {
      throw new BitstreamError(`segment[${s}].n: the stream codes ${seg.n} weights, the model's segment has ${segVar[s].length}`);
    }
  });
  const lt = header.longTerm;
  const n = 4 + header.nC + header.segments.reduce((sum, seg) => sum + seg.n, 0);
  const t = {
    n, nCore: 4 + header.nC, offset: header.offsetCode / 64,
    stepCode: new Int32Array(n), rho: new Float64Array(n), ltrRho: new Float64Array(n),
    origin: new Float64Array(n),
    intraBase: new Int32Array(n), predBase: new Int32Array(n), ltrBase: new Int32Array(n),
    intraRaw: new Int32Array(n), predRaw: new Int32Array(n), ltrRaw: new Int32Array(n),
    segmentSlices: [], names: componentNames(header.nC, header.segments),
    stepsByQ: new Map(),
  };
  const zI = new Int32Array(n);
  const zP = new Int32Array(n);
  const zL = new Int32Array(n);
  for (let j = 0; j < 4; j++) {
    t.stepCode[j] = header.poseStep[j];
    t.rho[j] = 1;
    t.ltrRho[j] = 1;
    t.origin[j] = header.poseOrigin[j] * STEP[header.poseStep[j]];
    zI[j] = header.poseIntraClass[j];
    zP[j] = header.posePredClass[j];
    zL[j] = lt ? lt.poseClasses[j] : zP[j];
  }
  const cStep = STEP[header.cStep];
  for (let i = 0; i < header.nC; i++) {
    const j = 4 + i;
    t.stepCode[j] = header.cStep;
    t.rho[j] = RHO[header.rho[i]];
    zI[j] = classOf(cVar[i], cStep);
    zP[j] = clampClass(zI[j] + SHIFT[header.rho[i]]);
    t.ltrRho[j] = lt ? RHO[lt.rho[i]] : t.rho[j];
    zL[j] = lt ? clampClass(zI[j] + SHIFT[lt.rho[i]]) : zP[j];
  }
  let j = 4 + header.nC;
  header.segments.forEach((seg, s) => {
    t.segmentSlices.push([j, j + seg.n]);
    const step = STEP[seg.step];
    for (let i = 0; i < seg.n; i++, j++) {
      t.stepCode[j] = seg.step;
      t.rho[j] = RHO[seg.rho[i]];
      zI[j] = classOf(segVar[s][i], step);
      zP[j] = clampClass(zI[j] + SHIFT[seg.rho[i]]);
      t.ltrRho[j] = lt ? RHO[lt.segmentRho[s][i]] : t.rho[j];
      zL[j] = lt ? clampClass(zI[j] + SHIFT[lt.segmentRho[s][i]]) : zP[j];
    }
  });
  for (let k = 0; k < n; k++) {
    t.intraBase[k] = 9 * zI[k];
    t.predBase[k] = CTX_PRED + 9 * zP[k];
    t.ltrBase[k] = CTX_PRED + 9 * zL[k];       // long-term residuals share the predicted bank
    t.intraRaw[k] = rawBits(zI[k]);
    t.predRaw[k] = rawBits(zP[k]);
    t.ltrRaw[k] = rawBits(zL[k]);
  }
  t.minStepCode = n ? Math.min(...t.stepCode) : 0;
  t.maxStepCode = n ? Math.max(...t.stepCode) : 0;
  return t;
}

/** Every component's step at quantiser offset q (checked by P7), kept for the last few
 *  offsets seen: a stream changes q seldom. */
function stepsOf(t, q) {
  let steps = t.stepsByQ.get(q);
  if (steps === undefined) {
    if (t.stepsByQ.size >= 16) t.stepsByQ.clear();   // a hostile stream varies q: keep 16
    steps = new Float64Array(t.n);
    for (let j = 0; j < t.n; j++) steps[j] = STEP[t.stepCode[j] + q];
    t.stepsByQ.set(q, steps);
  }
  return steps;
}

// ---------------------------------------------------------------- pts arithmetic

const MAX_SAFE = BigInt(Number.MAX_SAFE_INTEGER);

/** a + b exactly: a Number while safe, else a BigInt. */
function addPts(a, b) {
  if (typeof a === 'number' && typeof b === 'number') {
    const r = a + b;
    if (Number.isSafeInteger(r)) return r;
  }
  const r = BigInt(a) + BigInt(b);
  return r <= MAX_SAFE && r >= -MAX_SAFE ? Number(r) : r;
}

// ---------------------------------------------------------------- the decoder

/**
 * Packets in, frames out, for one stream of one model (the reference's Decoder).
 * `model`: {combinedVariances, segmentVariances?: [array per segment], modelId?: hex}
 * (modelId, when given, is checked against the header: M1).
 * `conceal`: decode a long-term packet whose reference was lost from a guess at it
 * (spec, "Concealment"); its frames, and those of the predicted packets after it, have
 * `guessed: true`.
 */
export class Decoder {
  constructor(header, model, { conceal = false } = {}) {
    if (!(header instanceof Uint8Array || header instanceof ArrayBuffer)) {
      if (header === null || typeof header !== 'object' || !(header.bytes instanceof Uint8Array)) {
        throw new TypeError('Decoder: header must be the header\'s bytes or a parsed header');
      }
      header = header.bytes;
    }
    this.header = parseStreamHeader(header);
    this.tables = streamTables(this.header, model);
    this.conceal = conceal === true;
    this.state = null;
    this.reference = null;
    this.lastExact = null;        // {values, open}: the last frame decoded from a held reference
    this.lastConcealed = false;
    this.concealedFrames = 0;
    // Buffers reused from packet to packet, so that decoding allocates little (typed
    // arrays of more than 64 bytes live outside V8's heap and are costly to collect):
    // `contexts` is the one context set a state has (a packet either adapts the state's
    // or, intra or long-term, starts them afresh: the old state is never needed again);
    // the scratch arrays hold nothing from one decode() to the next.
    this.contexts = new Uint16Array(INITIAL_CONTEXTS.length);
    const n = this.tables.n;
    this.scratch = { v: new Int32Array(n), modes: new Uint8Array(n), x: [new Float64Array(n), new Float64Array(n)] };
  }

  /** True once an intra packet has been decoded and no packet since was lost or bad. */
  get synchronised() {
    return this.state !== null;
  }

  /** Forget every packet decoded: the next packet must be intra. */
  reset() {
    this.state = null;
    this.reference = null;
    this.lastExact = null;
  }

  /** A decoder in this one's state that goes on independently (e.g. to try a packet). */
  clone() {
    const copy = Object.create(Decoder.prototype);
    Object.assign(copy, this);
    // Only the contexts change in place (a predicted packet adapts them); every other
    // array of the state and the reference is replaced, never written, once made. The
    // scratch arrays may be shared: no decode() keeps anything in them.
    copy.contexts = this.contexts.slice();
    if (this.state !== null) copy.state = { ...this.state, ctx: copy.contexts };
    return copy;
  }

  /** The frames of one packet; null (a flush) gives none. Throws BitstreamError. */
  decode(packet) {
    if (packet === null || packet === undefined) return [];
    const bytes = toUint8Array(packet, 'decode');
    const state = this.state;
    this.state = null;            // any error below leaves the decoder without state
    this.lastConcealed = false;
    const out = this.decodePacket(bytes, state);
    this.state = out.state;
    if (out.reference !== null) this.reference = out.reference;
    if (out.state.guessed) {
      this.lastConcealed = true;
      this.concealedFrames += out.frames.length;
    } else {
      this.lastExact = { values: out.state.previous, open: out.state.open };
    }
    return out.frames;
  }

  checkChain(state, seq) {        // P3, P4
    if (state === null) {
      throw new BitstreamError(`intra: packet ${seq} is predicted and the decoder has no state to predict from; waiting for an intra packet`);
    }
    if (seq !== state.nextSeq) {
      throw new BitstreamError(`seq: expected ${state.nextSeq}, got ${seq} (${(seq - state.nextSeq + 128) % 128} packets lost or out of order); waiting for an intra packet`);
    }
  }

  /** The reference of long-term packet `seq` and its distance (check L1), or a guess. */
  referenceFor(seq) {
    const ref = this.reference;
    const spacing = this.header.longTerm.refSpacing;
    if (ref !== null) {
      const d = (seq - ref.seq + 128) % 128;
      if (d >= 1 && d < spacing) return { ref, distance: d };
    }
    const guess = this.conceal ? this.guessedReference(seq) : null;
    if (guess !== null) return { ref: guess, distance: (seq - guess.seq + 128) % 128 };
    if (ref === null) {
      throw new BitstreamError(`reference: long-term packet ${seq}, and no intra packet has been decoded to predict from; waiting for an intra packet`);
    }
    throw new BitstreamError(`reference: long-term packet ${seq} is ${(seq - ref.seq + 128) % 128} packets after the last intra packet decoded (${ref.seq}), so its own reference (fewer than ${spacing} before it) was lost; waiting for an intra packet`);
  }

  /** The stand-in for a lost reference: the last frame decoded exactly, placed where a
   *  regular cadence of intra packets every K packets puts the lost one. */
  guessedReference(seq) {
    const ref = this.reference;
    const spacing = this.header.longTerm.refSpacing;
    if (ref === null || this.lastExact === null) return null;
    const distance = (seq - ref.seq + 128) % 128;
    const behind = distance % spacing;
    if (behind === 0) return null;
    const jumped = distance - behind;
    return {
      values: this.lastExact.values, open: this.lastExact.open,
      lastPts: addPts(ref.lastPts, jumped * ref.nFrames), nFrames: ref.nFrames, q: ref.q,
      seq: (seq - behind + 128) % 128, guessed: true,
    };
  }

  decodePacket(bytes, state) {
    const len = bytes.length;
    if (len === 0) throw new BitstreamError('packet: empty');                  // P1
    if (len > MAX_PACKET_BYTES) throw new BitstreamError(`packet: ${len} bytes, at most ${MAX_PACKET_BYTES}`);   // P2
    const intra = (bytes[0] & 0x80) !== 0;
    const seq = bytes[0] & 0x7F;
    const version2 = this.header.version === 2;
    if (!intra && !version2) this.checkChain(state, seq);                      // P3, P4 (version 1)
    const t = this.tables;
    const dec = new RangeDecoder(bytes, 1, len);                               // P5
    let kind;
    if (intra) kind = INTRA;
    else if (version2 && dec.fixed(P_LONG_TERM) === 0) kind = LONG_TERM;
    else kind = PREDICTED;
    let ctx;
    let pts;
    let q;
    let nFrames;
    let previous;
    let wasOpen;
    let guessed = false;
    let guess = null;
    if (kind === INTRA) {
      ctx = this.contexts;
      ctx.set(INITIAL_CONTEXTS);
      pts = dec.egk(4, PTS_LIMIT, 'pts');
      q = dec.signed(Q_LIMIT, 'q');
      previous = t.origin;
      wasOpen = new Array(t.segmentSlices.length).fill(false);
      nFrames = 1 + dec.tree4(ctx, CTX_FRAMES);
    } else if (kind === PREDICTED) {
      if (version2) this.checkChain(state, seq);                               // P3, P4 (version 2)
      ctx = state.ctx;            // this.contexts: the state is consumed, not shared
      guessed = state.guessed;
      let gap = 0;
      if (dec.bit(ctx, CTX_GAP) === 1) gap = 1 + dec.eg0(PTS_LIMIT, 'gap');
      pts = addPts(addPts(state.lastPts, 1), gap);
      q = state.q;
      if (dec.bit(ctx, CTX_Q_CHANGE) === 1) q += dec.signed(Q_LIMIT, 'q');
      previous = state.previous;
      wasOpen = state.open;
      nFrames = 1 + dec.tree4(ctx, CTX_FRAMES);
    } else {
      const { ref, distance } = this.referenceFor(seq);                        // L1
      guessed = ref.guessed === true;
      if (ref !== this.reference) guess = ref;  // kept as the reference if the packet decodes
      ctx = this.contexts;
      ctx.set(INITIAL_CONTEXTS);
      previous = ref.values;
      wasOpen = ref.open;
      pts = addPts(ref.lastPts, 1 + (distance - 1) * ref.nFrames);
      if (dec.fixed(P_REGULAR) === 0) {
        q = ref.q;
        nFrames = ref.nFrames;
      } else {
        pts = addPts(pts, dec.signed(PTS_LIMIT, 'pts'));
        if (pts <= ref.lastPts) {                                              // L2
          throw new BitstreamError(`pts: long-term packet ${seq} starts at pts ${pts}, not after its reference's last frame (${ref.lastPts})`);
        }
        q = ref.q + dec.signed(Q_LIMIT, 'q');
        nFrames = 1 + dec.tree4(ctx, CTX_FRAMES);
      }
    }
    if (t.minStepCode + q < 0 || t.maxStepCode + q > 255) {                   // P7
      throw new BitstreamError(`q: offset ${q} takes a step code outside 0..255`);
    }
    const n = t.n;
    const steps = stepsOf(t, q);
    const nCore = t.nCore;
    const slices = t.segmentSlices;
    const delta = t.offset;
    const { v, modes } = this.scratch;
    // One allocation for the packet: each frame's own copy (its fields are views of it),
    // then the last frame again, private, for the state and the reference.
    const store = new Float64Array((nFrames + 1) * n);
    const frames = [];
    for (let f = 0; f < nFrames; f++) {
      const fmode = f > 0 ? PREDICTED : kind;
      const base = fmode === INTRA ? t.intraBase : fmode === PREDICTED ? t.predBase : t.ltrBase;
      const raw = fmode === INTRA ? t.intraRaw : fmode === PREDICTED ? t.predRaw : t.ltrRaw;
      for (let j = 0; j < nCore; j++) {
        modes[j] = fmode;
        v[j] = dec.residual(ctx, base[j], raw[j], t.names[j]);
      }
      const open = new Array(slices.length);
      for (let s = 0; s < slices.length; s++) {
        const lo = slices[s][0];
        const hi = slices[s][1];
        open[s] = hi > lo && dec.bit(ctx, CTX_SEGMENT_OPEN + s) === 1;   // no decision if n_s = 0
        const mode = fmode !== INTRA && wasOpen[s] ? fmode : INTRA;
        const sBase = mode === INTRA ? t.intraBase : mode === PREDICTED ? t.predBase : t.ltrBase;
        const sRaw = mode === INTRA ? t.intraRaw : mode === PREDICTED ? t.predRaw : t.ltrRaw;
        for (let j = lo; j < hi; j++) {
          modes[j] = mode;
          v[j] = open[s] ? dec.residual(ctx, sBase[j], sRaw[j], t.names[j]) : 0;
        }
      }
      const x = this.scratch.x[f & 1];    // never `previous`: that is the other one or kept
      for (let j = 0; j < n; j++) {
        const mode = modes[j];
        const p = mode === PREDICTED ? t.rho[j] * previous[j]
          : mode === LONG_TERM ? t.ltrRho[j] * previous[j] : t.origin[j];
        const vj = v[j];
        const sign = vj > 0 ? 1 : vj < 0 ? -1 : 0;
        const xj = p + ((vj - sign * delta) * steps[j]);
        if (!(Math.abs(xj) < VALUE_LIMIT)) {                                  // P8 (a closed
          // segment's weights reconstruct to 0: an intra prediction of 0 and no residual)
          throw new BitstreamError(`${t.names[j]}: frame ${addPts(pts, f)} decodes to ${xj}, outside +-2**40`);
        }
        x[j] = xj;
      }
      for (let s = 0; s < slices.length; s++) {
        if (!open[s]) x.fill(0, slices[s][0], slices[s][1]);
      }
      const out = store.subarray(f * n, (f + 1) * n);
      out.set(x);
      frames.push({
        pts: addPts(pts, f), pose: out.subarray(0, 4), c: out.subarray(4, nCore),
        segments: slices.map(([lo, hi], s) => (open[s] ? out.subarray(lo, hi) : null)),
        guessed,
      });
      previous = x;
      wasOpen = open;
    }
    dec.finish();                                                              // P9
    previous = store.subarray(nFrames * n);
    previous.set(this.scratch.x[(nFrames - 1) & 1]);
    const lastPts = addPts(pts, nFrames - 1);
    const newState = {
      ctx, previous, open: wasOpen, lastPts, q, nextSeq: (seq + 1) % 128, guessed,
    };
    const reference = intra
      ? { values: previous, open: wasOpen, lastPts, nFrames, q, seq, guessed: false }
      : guess;
    return { frames, state: newState, reference };
  }
}
