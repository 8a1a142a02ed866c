// The facecast model-file reader for the browser (spec/model.md, container version 1).
//
//   readModelFile(arrayBuffer, {expectId, maxBytes, where}) -> Promise<{id, meta, arrays, kinds, where}>
//     id:     the model id, 32 lowercase hex digits (first 16 bytes of the SHA-256 trailer);
//     meta:   the header's meta map as plain JS values (spec/model.md "Header");
//     arrays: {name: {dtype, shape: number[], data}}, data a TypedArray over the file's
//             bytes (<f2 converted to a Float32Array copy; <i8 a BigInt64Array);
//     kinds:  {metaKey: msgpack family of its value ('int', 'float', 'str', ...)}, since a
//             decoded 2.0 and 2 are the same Number (facemodel.js checks shape_weight is a float).
//     Every check of spec/model.md "A reader must reject" (R2..R18; R1 is the caller's
//     fetch) and the limits L1..L3 is made, in the spec's order; the first that fails
//     throws ModelFileError whose message names `where` (default "model file") and holds
//     the spec's phrase. With `expectId`, a file whose id differs throws ModelFileError
//     naming both ids (a receiver asked the server for one model and got another).
//   decoderModel(parsed) -> {combinedVariances: Float64Array, segmentVariances: Float64Array[]}
//     what the bitstream decoder needs of a model (spec/bitstream.md var_c, var_s).
//
// The header is decoded by msgpack.js; this module walks the same bytes once more, without
// decoding them, to enforce the reader's limits before decoding (L3), to learn each value's
// msgpack family (a float 3.0 and an int 3 decode to the same Number, and the spec tells
// them apart) and to check the canonical form (R18).

import { decodeMsgpack } from './msgpack.js';

export class ModelFileError extends Error {
  constructor(message) {
    super(message);
    this.name = 'ModelFileError';
  }
}

const MAGIC = [0x46, 0x43, 0x4d, 0x4f, 0x44, 0x45, 0x4c, 0x00]; // "FCMODEL\0"
const PREFIX = 14;                  // magic, u16 version, u32 hlen
const TRAILER = 32;                 // SHA-256
const ALIGN = 64;
const MAX_NDIM = 32;
const MAX_META_DEPTH = 32;
// This reader's limits (spec/model.md "Limits"); a browser holds a model from the network.
export const MAX_MODEL_BYTES = 128 * 1024 * 1024;
export const MAX_HEADER_BYTES = 1024 * 1024;
export const MAX_HEADER_ITEMS = 100000;
export const MAX_HEADER_DEPTH = 64;

const ITEMSIZE = { '<f2': 2, '<f4': 4, '<f8': 8, '<i4': 4, '<i8': 8, '<u1': 1, '<u2': 2 };
const ENTRY_KEYS = ['dtype', 'name', 'nbytes', 'offset', 'shape'];

const align64 = (n) => Math.ceil(n / ALIGN) * ALIGN;

function fail(where, what) {
  throw new ModelFileError(`${where}: ${what}`);
}

// ------------------------------------------------------------------ the header's skeleton

// msgpack type byte -> bytes after it, for the fixed-size scalars.
const FIXED = { 0xc0: 0, 0xc2: 0, 0xc3: 0, 0xca: 4, 0xcb: 8, 0xcc: 1, 0xcd: 2, 0xce: 4, 0xcf: 8,
  0xd0: 1, 0xd1: 2, 0xd2: 4, 0xd3: 8, 0xd4: 2, 0xd5: 3, 0xd6: 5, 0xd7: 9, 0xd8: 17 };
const KEY_TEXT = new TextDecoder('utf-8');

/**
 * Walk the header bytes: enforce MAX_HEADER_ITEMS / MAX_HEADER_DEPTH (L3, thrown at once),
 * and return {skeleton, nonCanonical} where skeleton mirrors the value tree with each
 * value's family ({k: 'int'|'float'|'str'|'bin'|'nil'|'bool'|'ext'|'array'|'map', ...})
 * and nonCanonical names the first departure from the canonical form (or null). Malformed
 * bytes end the walk quietly (skeleton null): the msgpack decoder refuses them next.
 * The walk is recursive to a depth of at most MAX_HEADER_DEPTH and visits at most
 * MAX_HEADER_ITEMS values.
 */
function walkHeader(bytes, where) {
  const view = new DataView(bytes.buffer, bytes.byteOffset, bytes.byteLength);
  const n = bytes.length;
  let pos = 0;
  let items = 0;
  let nonCanonical = null;
  const note = (why) => { if (nonCanonical === null) nonCanonical = why; };
  const MALFORMED = {};

  const need = (k) => { if (pos + k > n) throw MALFORMED; };
  const uint = (width) => {
    need(width);
    let v = 0;
    for (let i = 0; i < width; i++) v = v * 256 + bytes[pos + i];
    pos += width;
    return v;
  };
  const lengthForm = (len, width, small, has8) => {
    // the shortest length form: fix (up to small), then 8 (str only), 16, 32 bits
    const best = len <= small ? 0 : has8 && len <= 0xff ? 1 : len <= 0xffff ? 2 : 4;
    return best === width;
  };

  function value(depth) {
    items += 1;
    if (items > MAX_HEADER_ITEMS) {
      fail(where, `header holds more than ${MAX_HEADER_ITEMS} msgpack objects: exceeds this ` +
        'reader\'s limit (MAX_HEADER_ITEMS)');
    }
    need(1);
    const t = bytes[pos++];
    if (t <= 0x7f) return { k: 'int' };
    if (t >= 0xe0) return { k: 'int' };
    if (t >= 0xa0 && t <= 0xbf) { pos += t & 0x1f; if (pos > n) throw MALFORMED; return { k: 'str' }; }
    if (t >= 0x80 && t <= 0x9f) return container(t <= 0x8f ? 'map' : 'array', t & 0x0f, 0, depth);
    switch (t) {
      case 0xc0: return { k: 'nil' };
      case 0xc2: case 0xc3: return { k: 'bool' };
      case 0xca: need(4); pos += 4; note('a float32 (floats must be float64)'); return { k: 'float' };
      case 0xcb: need(8); pos += 8; return { k: 'float' };
      case 0xcc: case 0xcd: case 0xce: case 0xcf: {
        const width = { 0xcc: 1, 0xcd: 2, 0xce: 4, 0xcf: 8 }[t];
        need(width);
        let big = 0n;
        for (let i = 0; i < width; i++) big = big * 256n + BigInt(bytes[pos + i]);
        pos += width;
        const best = big <= 0x7fn ? 0 : big <= 0xffn ? 1 : big <= 0xffffn ? 2 : big <= 0xffffffffn ? 4 : 8;
        if (best !== width) note('an int not in its shortest form');
        return { k: 'int' };
      }
      case 0xd0: case 0xd1: case 0xd2: case 0xd3: {
        const width = { 0xd0: 1, 0xd1: 2, 0xd2: 4, 0xd3: 8 }[t];
        need(width);
        const v = width === 1 ? BigInt(view.getInt8(pos)) : width === 2 ? BigInt(view.getInt16(pos))
          : width === 4 ? BigInt(view.getInt32(pos)) : view.getBigInt64(pos);
        pos += width;
        if (v >= 0n) note('a non-negative int in a signed form');
        const best = v >= -32n ? 0 : v >= -128n ? 1 : v >= -32768n ? 2 : v >= -2147483648n ? 4 : 8;
        if (best !== width) note('an int not in its shortest form');
        return { k: 'int' };
      }
      case 0xd9: case 0xda: case 0xdb: {
        const width = { 0xd9: 1, 0xda: 2, 0xdb: 4 }[t];
        const len = uint(width);
        if (!lengthForm(len, width, 31, true)) note('a str length not in its shortest form');
        pos += len;
        if (pos > n) throw MALFORMED;
        return { k: 'str' };
      }
      case 0xc4: case 0xc5: case 0xc6: {
        const len = uint({ 0xc4: 1, 0xc5: 2, 0xc6: 4 }[t]);
        pos += len;
        if (pos > n) throw MALFORMED;
        note('a bin (strings must be str)');
        return { k: 'bin' };
      }
      case 0xc7: case 0xc8: case 0xc9: {
        const len = uint({ 0xc7: 1, 0xc8: 2, 0xc9: 4 }[t]);
        pos += 1 + len;
        if (pos > n) throw MALFORMED;
        return { k: 'ext' };
      }
      case 0xd4: case 0xd5: case 0xd6: case 0xd7: case 0xd8:
        pos += FIXED[t];
        if (pos > n) throw MALFORMED;
        return { k: 'ext' };
      case 0xdc: case 0xdd: case 0xde: case 0xdf: {
        const width = t === 0xdc || t === 0xde ? 2 : 4;
        const count = uint(width);
        return container(t <= 0xdd ? 'array' : 'map', count, width, depth);
      }
      default: throw MALFORMED; // 0xc1
    }
  }

  function container(kind, count, width, depth) {
    if (depth + 1 > MAX_HEADER_DEPTH) {
      fail(where, `header is not valid msgpack for this reader: nested deeper than ${MAX_HEADER_DEPTH} ` +
        'levels, which exceeds this reader\'s limit (MAX_HEADER_DEPTH)');
    }
    if (!lengthForm(count, width, 15, false)) note(`a ${kind} length not in its shortest form`);
    const children = kind === 'map' ? 2 * count : count;
    if (children > n - pos) throw MALFORMED;  // more objects than bytes left
    if (children > MAX_HEADER_ITEMS) {
      fail(where, `header holds a container of ${children} objects: exceeds this reader's limit ` +
        `(MAX_HEADER_ITEMS = ${MAX_HEADER_ITEMS})`);
    }
    if (kind === 'array') {
      const out = { k: 'array', items: [] };
      for (let i = 0; i < count; i++) out.items.push(value(depth + 1));
      return out;
    }
    const out = { k: 'map', keys: [], vals: [] };
    let prev = null;
    for (let i = 0; i < count; i++) {
      const start = pos;
      const key = value(depth + 1);
      const keyBytes = bytes.subarray(start, pos);
      if (key.k === 'str') {
        // the key's UTF-8 bytes after its length prefix; UTF-8 byte order is code point order
        const t = keyBytes[0];
        const skip = t >= 0xa0 && t <= 0xbf ? 1 : t === 0xd9 ? 2 : t === 0xda ? 3 : 5;
        const text = keyBytes.subarray(skip);
        if (prev !== null && compareBytes(prev, text) >= 0) note('map keys not sorted and unique');
        prev = text;
        out.keys.push(KEY_TEXT.decode(text));
      } else {
        out.keys.push(null);
      }
      out.vals.push(value(depth + 1));
    }
    return out;
  }

  try {
    const skeleton = value(0);
    return { skeleton: pos === n ? skeleton : null, nonCanonical };
  } catch (e) {
    if (e === MALFORMED) return { skeleton: null, nonCanonical };
    throw e;
  }
}

function compareBytes(a, b) {
  const m = Math.min(a.length, b.length);
  for (let i = 0; i < m; i++) if (a[i] !== b[i]) return a[i] - b[i];
  return a.length - b.length;
}

function child(skel, key) {
  if (!skel) return null;
  if (skel.k === 'map') {
    const i = skel.keys.lastIndexOf(key); // the decoder keeps the last of duplicated keys
    return i < 0 ? null : skel.vals[i];
  }
  if (skel.k === 'array') return skel.items[key] ?? null;
  return null;
}

const isIntValue = (v, kind) => kind && kind.k === 'int' && (typeof v === 'number' || typeof v === 'bigint');

// ------------------------------------------------------------------ the container

function checkMeta(value, skel, depth, where) {
  // R12: depth first in stored order; the meta map itself is depth 1
  const kind = skel ? skel.k : null;
  if (kind === 'bin' || kind === 'ext' || value instanceof Uint8Array) {
    fail(where, `meta holds a ${kind || 'bin'} value, which meta may not hold`);
  }
  if (kind === 'map' || kind === 'array') {
    if (depth + 1 > MAX_META_DEPTH) fail(where, `meta is nested deeper than ${MAX_META_DEPTH}`);
  }
  if (kind === 'map') {
    if (skel.keys.some((k) => k === null)) fail(where, 'meta holds a map with a non-str key');
    skel.keys.forEach((k, i) => checkMeta(value[k], skel.vals[i], depth + 1, where));
  } else if (kind === 'array') {
    skel.items.forEach((s, i) => checkMeta(value[i], s, depth + 1, where));
  }
}

function checkEntries(raw, skel, available, where) {
  if (!Array.isArray(raw)) fail(where, "header 'arrays' must be a list");
  const out = [];
  let cursor = 0;
  let prev = null;
  raw.forEach((entry, i) => {
    let label = `header arrays[${i}]`;
    const es = child(skel, i);
    if (entry === null || typeof entry !== 'object' || Array.isArray(entry) || entry instanceof Uint8Array) {
      fail(where, `${label} must be a map`);
    }
    const keys = Object.keys(entry).concat(es && es.k === 'map' && es.keys.includes(null) ? ['(a bin key)'] : []);
    const missing = ENTRY_KEYS.filter((k) => !keys.includes(k));
    const extra = keys.filter((k) => !ENTRY_KEYS.includes(k));
    if (missing.length || extra.length) {
      fail(where, `${label} has missing keys [${missing.join(', ')}] / unexpected keys [${extra.join(', ')}]`);
    }
    const name = entry.name;
    if (typeof name !== 'string' || !name) fail(where, `${label} name must be a non-empty str`);
    label = `array '${name}'`;
    if (prev !== null && !codePointGreater(name, prev)) {
      fail(where, `${label} is duplicated or out of order (arrays are listed in name order)`);
    }
    prev = name;
    const dtype = entry.dtype;
    if (typeof dtype !== 'string' || !(dtype in ITEMSIZE)) fail(where, `${label} has unknown dtype ${String(dtype)}`);
    const shape = entry.shape;
    const ss = child(es, 'shape');
    if (!Array.isArray(shape)) fail(where, `${label} shape must be a list`);
    if (shape.length > MAX_NDIM) fail(where, `${label} has ${shape.length} dimensions (at most ${MAX_NDIM})`);
    let count = 1n;
    shape.forEach((d, j) => {
      if (!isIntValue(d, child(ss, j)) || d < 0) fail(where, `${label} shape must hold non-negative ints`);
      count *= BigInt(d);
    });
    for (const key of ['offset', 'nbytes']) {
      const v = entry[key];
      if (!isIntValue(v, child(es, key)) || v < 0) fail(where, `${label} ${key} must be a non-negative int`);
    }
    const offset = BigInt(entry.offset);
    const nbytes = BigInt(entry.nbytes);
    const want = count * BigInt(ITEMSIZE[dtype]);
    if (nbytes !== want) fail(where, `${label} nbytes ${nbytes} does not match shape [${shape}] of ${dtype} (${want} bytes)`);
    if (offset % 64n !== 0n) fail(where, `${label} offset ${offset} is not a multiple of 64`);
    if (offset < BigInt(cursor)) fail(where, `${label} at offset ${offset} overlaps the array before it`);
    if (offset + nbytes > BigInt(available)) {
      fail(where, `${label} (payload bytes ${offset}..${offset + nbytes}) runs beyond the end of the payload ` +
        `(${available} bytes): truncated?`);
    }
    if (offset !== BigInt(align64(cursor))) fail(where, `${label} offset ${offset} leaves a gap (expected ${align64(cursor)})`);
    // from here every value is below the file size: safe as a Number
    out.push({ name, dtype, shape: shape.map(Number), offset: Number(offset), nbytes: Number(nbytes) });
    cursor = Number(offset + nbytes);
  });
  if (cursor !== available) {
    fail(where, `trailing garbage: the file is ${available - cursor} bytes longer than its header describes`);
  }
  return out;
}

function codePointGreater(a, b) {
  const enc = new TextEncoder();
  return compareBytes(enc.encode(a), enc.encode(b)) > 0;
}

const HALF_TABLE = (() => {
  // every binary16 bit pattern -> its float32 value, built once (256 KB)
  const out = new Float32Array(65536);
  for (let h = 0; h < 65536; h++) {
    const s = h & 0x8000 ? -1 : 1;
    const e = (h >> 10) & 0x1f;
    const f = h & 0x3ff;
    out[h] = e === 0 ? s * f * 2 ** -24 : e === 31 ? (f ? NaN : s * Infinity) : s * (1 + f / 1024) * 2 ** (e - 15);
  }
  return out;
})();

const LITTLE_ENDIAN = new Uint8Array(new Uint16Array([1]).buffer)[0] === 1;

function arrayOf(buffer, start, e) {
  const count = e.nbytes / ITEMSIZE[e.dtype];
  const at = start + e.offset;
  if (e.dtype === '<f2') {
    const raw = new DataView(buffer, at, e.nbytes);
    const out = new Float32Array(count);
    for (let i = 0; i < count; i++) out[i] = HALF_TABLE[raw.getUint16(2 * i, true)];
    return out;
  }
  const Kind = { '<f4': Float32Array, '<f8': Float64Array, '<i4': Int32Array, '<i8': BigInt64Array,
    '<u1': Uint8Array, '<u2': Uint16Array }[e.dtype];
  if (LITTLE_ENDIAN) return new Kind(buffer, at, count); // 64-byte aligned: a view, no copy
  const raw = new DataView(buffer, at, e.nbytes);
  const out = new Kind(count);
  const get = { '<f4': 'getFloat32', '<f8': 'getFloat64', '<i4': 'getInt32', '<i8': 'getBigInt64',
    '<u1': 'getUint8', '<u2': 'getUint16' }[e.dtype];
  for (let i = 0; i < count; i++) out[i] = raw[get](i * ITEMSIZE[e.dtype], true);
  return out;
}

function hex(bytes) {
  return Array.from(bytes, (b) => b.toString(16).padStart(2, '0')).join('');
}

/** Read and fully verify a model file held in an ArrayBuffer (see the top of this module). */
export async function readModelFile(arrayBuffer, { expectId = null, maxBytes = MAX_MODEL_BYTES,
  where = 'model file' } = {}) {
  if (!(arrayBuffer instanceof ArrayBuffer)) throw new TypeError('readModelFile: arrayBuffer must be an ArrayBuffer');
  const bytes = new Uint8Array(arrayBuffer);
  const size = bytes.length;
  // R2..R7
  for (let i = 0; i < Math.min(size, 8); i++) {
    if (bytes[i] !== MAGIC[i]) fail(where, 'not a facecast model file (bad magic)');
  }
  if (size < PREFIX) fail(where, `too short: ${size} bytes`);
  const dv = new DataView(arrayBuffer);
  const version = dv.getUint16(8, true);
  if (version !== 1) fail(where, `format version ${version} is not supported (this reader supports version 1)`);
  const hlen = dv.getUint32(10, true);
  if (hlen === 0) fail(where, 'header length is 0');
  if (PREFIX + hlen + TRAILER > size) {
    fail(where, `header length ${hlen} runs beyond the end of the file (${size} bytes): truncated?`);
  }
  const start = align64(PREFIX + hlen);
  if (start + TRAILER > size) fail(where, `truncated: ${size} bytes, but the payload starts at byte ${start}`);
  // L2, L1
  if (hlen > MAX_HEADER_BYTES) {
    fail(where, `header length ${hlen} bytes exceeds this reader's limit (MAX_HEADER_BYTES = ${MAX_HEADER_BYTES})`);
  }
  if (size > maxBytes) fail(where, `model file is ${size} bytes, which exceeds this reader's limit (MAX_MODEL_BYTES = ${maxBytes})`);
  // L3, then R8
  const headerBytes = bytes.subarray(PREFIX, PREFIX + hlen);
  const { skeleton, nonCanonical } = walkHeader(headerBytes, where);
  let header;
  try {
    const items = Math.min(hlen, MAX_HEADER_ITEMS);
    // bin keys are kept out of the decoded maps ('ignore') but not out of the skeleton,
    // whose null key makes R10, R12 or R14 refuse them as the spec orders
    header = decodeMsgpack(headerBytes, { maxDepth: MAX_HEADER_DEPTH, maxItems: items, maxStrBytes: hlen,
      maxBinBytes: hlen, binKeys: 'ignore' });
  } catch (e) {
    fail(where, `header is not valid msgpack (${e.message})`);
  }
  if (skeleton === null) fail(where, 'header is not valid msgpack');
  // R9..R13
  if (skeleton.k !== 'map') fail(where, 'header must be a map');
  const keys = skeleton.keys;
  const distinct = new Set(keys.map((k) => (k === null ? '(bin)' : k)));   // a repeated key: the last holds
  if (distinct.size !== 2 || !distinct.has('arrays') || !distinct.has('meta')) {
    fail(where, `header must have exactly the keys ['arrays', 'meta'], has [${[...distinct].join(', ')}]`);
  }
  const metaSkel = child(skeleton, 'meta');
  if (metaSkel.k !== 'map') fail(where, "header 'meta' must be a map");
  checkMeta(header.meta, metaSkel, 0, where);
  // R13..R15
  const entries = checkEntries(header.arrays, child(skeleton, 'arrays'), size - TRAILER - start, where);
  // R16
  const digest = new Uint8Array(await crypto.subtle.digest('SHA-256', bytes.subarray(0, size - TRAILER)));
  for (let i = 0; i < TRAILER; i++) {
    if (digest[i] !== bytes[size - TRAILER + i]) fail(where, 'corrupt: content hash mismatch');
  }
  const id = hex(digest.subarray(0, 16));
  if (expectId !== null && expectId !== undefined && id !== expectId) {
    fail(where, `is model ${id}, not the model ${expectId} that was asked for`);
  }
  // R17, R18: only a faulty writer gets here with a defect (the hash held)
  for (let i = PREFIX + hlen; i < start; i++) if (bytes[i]) fail(where, 'nonzero padding between header and payload');
  let cursor = 0;
  for (const e of entries) {
    for (let i = start + cursor; i < start + e.offset; i++) {
      if (bytes[i]) fail(where, `nonzero padding before array '${e.name}'`);
    }
    cursor = e.offset + e.nbytes;
  }
  if (nonCanonical !== null) {
    fail(where, `header is not in canonical form (${nonCanonical}; keys sorted, smallest int encodings, ` +
      'float64 floats, str not bin)');
  }
  const arrays = {};
  for (const e of entries) arrays[e.name] = { dtype: e.dtype, shape: e.shape, data: arrayOf(arrayBuffer, start, e) };
  return { id, meta: header.meta, arrays, kinds: metaKinds(metaSkel), where };
}

// The msgpack family of each top-level meta value ({key: 'int'|'float'|...}): the content
// checks need it (shape_weight must be a float; an int does not do).
function metaKinds(skel) {
  const out = {};
  skel.keys.forEach((k, i) => { out[k] = skel.vals[i].k; });
  return out;
}

/** What the bitstream decoder needs of a parsed model: the variances of c and of each segment. */
export function decoderModel(parsed) {
  const arrays = parsed && parsed.arrays;
  const cv = arrays && arrays.combined_variances;
  if (!cv || cv.dtype !== '<f8' || cv.shape.length !== 1) {
    throw new ModelFileError("model: array 'combined_variances' (<f8, 1-D) is missing");
  }
  // A codec model keeps no segment sub-models (its meta may still list the source's), so
  // its streams carry none; a full model's are segment<i>_variances in list order.
  const full = parsed.meta && parsed.meta.format === 'facecast-model';
  const segments = full && Array.isArray(parsed.meta.segment_list) ? parsed.meta.segment_list : [];
  const segmentVariances = segments.map((_, i) => {
    const name = `segment${String(i).padStart(2, '0')}_variances`;
    const v = arrays[name];
    if (!v || v.dtype !== '<f8' || v.shape.length !== 1) throw new ModelFileError(`model: array '${name}' is missing`);
    return Float64Array.from(v.data);
  });
  return { combinedVariances: Float64Array.from(cv.data), segmentVariances };
}
