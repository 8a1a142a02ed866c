// A MessagePack decoder (msgpack.org), decode only, for bytes from the network.
//
// Every length and count the bytes declare is checked against a bound passed in by the
// caller and against the bytes that remain, before anything is allocated, so a hostile
// blob costs at most its own size. The results are plain JS values:
//
//   nil -> null, bool -> true/false, int -> Number (BigInt outside +-(2^53 - 1); every
//   int a BigInt with `bigInts: true`, so that an int is told from a float),
//   float 32/64 -> Number, str -> string (strict UTF-8), bin -> Uint8Array (a copy),
//   array -> Array, map -> plain Object (str keys; own properties, "__proto__" too).
//
// ext values are rejected (the facecast formats have none); `allowEmptyExt` takes an ext
// of no data (not a timestamp, type -1, whose data is 4, 8 or 12 bytes) as a MsgpackExt,
// which is what spec/wire.md's check W11 lets through. A map key that is not a str is
// rejected; with `binKeys: 'ignore'` a bin key's pair is dropped (W11 lets bin keys
// through; no known key is a bin).

/** An ext value of no data (only with `allowEmptyExt`): its type, -128..127. */
export class MsgpackExt {
  constructor(type) {
    this.type = type;
  }
}

export class MsgpackError extends Error {
  constructor(message) {
    super(message);
    this.name = 'MsgpackError';
  }
}

const UTF8 = new TextDecoder('utf-8', { fatal: true, ignoreBOM: true });
const MAX_SAFE = BigInt(Number.MAX_SAFE_INTEGER);

// The decoder recurses once a container level: past a few thousand levels the JS stack
// (about 1 MB in V8) overflows, so no caller may ask for more than this.
export const MAX_DEPTH = 1024;

function checkBound(name, value, most = Number.MAX_SAFE_INTEGER) {
  if (!Number.isInteger(value) || value < 0 || value > most) {
    throw new TypeError(`decodeMsgpack: option ${name} must be an integer in 0..${most}, got ${value}`);
  }
  return value;
}

/**
 * Decode one msgpack object that fills `bytes` exactly.
 * @param {Uint8Array} bytes
 * @param {{maxDepth:number, maxItems:number, maxStrBytes:number, maxPairs?:number,
 *          maxBinBytes?:number, allowEmptyExt?:boolean, binKeys?:'reject'|'ignore',
 *          bigInts?:boolean}} options
 *   maxDepth: containers nested at most this deep (an array in an array: depth 2), at
 *     most MAX_DEPTH (1024);
 *   maxItems: items of an array; maxPairs: pairs of a map (default maxItems);
 *   maxStrBytes: bytes of a str; maxBinBytes: bytes of a bin (default maxStrBytes).
 */
export function decodeMsgpack(bytes, options) {
  if (!(bytes instanceof Uint8Array)) {
    throw new TypeError('decodeMsgpack: bytes must be a Uint8Array');
  }
  if (options === undefined || options === null) {
    throw new TypeError('decodeMsgpack: options {maxDepth, maxItems, maxStrBytes} are required');
  }
  const maxItems = checkBound('maxItems', options.maxItems);
  const maxStrBytes = checkBound('maxStrBytes', options.maxStrBytes);
  const limits = {
    maxDepth: checkBound('maxDepth', options.maxDepth, MAX_DEPTH),
    maxItems,
    maxPairs: checkBound('maxPairs', options.maxPairs ?? maxItems),
    maxStrBytes,
    maxBinBytes: checkBound('maxBinBytes', options.maxBinBytes ?? maxStrBytes),
    allowEmptyExt: options.allowEmptyExt === true,
    ignoreBinKeys: options.binKeys === 'ignore',
    bigInts: options.bigInts === true,
  };
  const reader = new Reader(bytes, limits);
  if (bytes.length === 0) throw new MsgpackError('msgpack: no bytes');
  const value = reader.value(0);
  if (reader.pos !== bytes.length) {
    throw new MsgpackError(`msgpack: ${bytes.length - reader.pos} bytes after the object`);
  }
  return value;
}

class Reader {
  constructor(bytes, limits) {
    this.bytes = bytes;
    this.view = new DataView(bytes.buffer, bytes.byteOffset, bytes.byteLength);
    this.pos = 0;
    this.limits = limits;
  }

  need(n, what) {
    if (n > this.bytes.length - this.pos) {
      throw new MsgpackError(`msgpack: ${what} needs ${n} bytes, ${this.bytes.length - this.pos} remain`);
    }
  }

  u8() { this.need(1, 'a type byte'); return this.bytes[this.pos++]; }
  u16() { this.need(2, 'a 16-bit field'); const v = this.view.getUint16(this.pos); this.pos += 2; return v; }
  u32() { this.need(4, 'a 32-bit field'); const v = this.view.getUint32(this.pos); this.pos += 4; return v; }

  value(depth) {
    const t = this.bytes[this.pos];
    const v = this.item1(depth);
    // positive and negative fixint, uint 8..64, int 8..64
    const isInt = t <= 0x7f || t >= 0xe0 || (t >= 0xcc && t <= 0xd3);
    return this.limits.bigInts && isInt && typeof v === 'number' ? BigInt(v) : v;
  }

  item1(depth) {
    const t = this.u8();
    if (t <= 0x7f) return t;
    if (t >= 0xe0) return t - 0x100;
    if (t >= 0x80 && t <= 0x8f) return this.map(t & 0x0f, depth);
    if (t >= 0x90 && t <= 0x9f) return this.array(t & 0x0f, depth);
    if (t >= 0xa0 && t <= 0xbf) return this.str(t & 0x1f);
    switch (t) {
      case 0xc0: return null;
      case 0xc2: return false;
      case 0xc3: return true;
      case 0xc4: return this.bin(this.u8());
      case 0xc5: return this.bin(this.u16());
      case 0xc6: return this.bin(this.u32());
      case 0xc7: return this.ext(this.u8());
      case 0xc8: return this.ext(this.u16());
      case 0xc9: return this.ext(this.u32());
      case 0xca: { this.need(4, 'a float 32'); const v = this.view.getFloat32(this.pos); this.pos += 4; return v; }
      case 0xcb: { this.need(8, 'a float 64'); const v = this.view.getFloat64(this.pos); this.pos += 8; return v; }
      case 0xcc: return this.u8();
      case 0xcd: return this.u16();
      case 0xce: return this.u32();
      case 0xcf: { this.need(8, 'a uint 64'); const v = this.view.getBigUint64(this.pos); this.pos += 8; return v <= MAX_SAFE ? Number(v) : v; }
      case 0xd0: { this.need(1, 'an int 8'); const v = this.view.getInt8(this.pos); this.pos += 1; return v; }
      case 0xd1: { this.need(2, 'an int 16'); const v = this.view.getInt16(this.pos); this.pos += 2; return v; }
      case 0xd2: { this.need(4, 'an int 32'); const v = this.view.getInt32(this.pos); this.pos += 4; return v; }
      case 0xd3: { this.need(8, 'an int 64'); const v = this.view.getBigInt64(this.pos); this.pos += 8; return (v <= MAX_SAFE && v >= -MAX_SAFE) ? Number(v) : v; }
      case 0xd4: return this.ext(1);
      case 0xd5: return this.ext(2);
      case 0xd6: return this.ext(4);
      case 0xd7: return this.ext(8);
      case 0xd8: return this.ext(16);
      case 0xdc: return this.array(this.u16(), depth);
      case 0xdd: return this.array(this.u32(), depth);
      case 0xde: return this.map(this.u16(), depth);
      case 0xdf: return this.map(this.u32(), depth);
      case 0xd9: return this.str(this.u8());
      case 0xda: return this.str(this.u16());
      case 0xdb: return this.str(this.u32());
      default: throw new MsgpackError(`msgpack: 0x${t.toString(16)} is not a type byte`);
    }
  }

  str(n) {
    if (n > this.limits.maxStrBytes) throw new MsgpackError(`msgpack: a str of ${n} bytes, at most ${this.limits.maxStrBytes}`);
    this.need(n, 'a str');
    const view = this.bytes.subarray(this.pos, this.pos + n);
    this.pos += n;
    try {
      return UTF8.decode(view);
    } catch {
      throw new MsgpackError('msgpack: a str that is not valid UTF-8');
    }
  }

  bin(n) {
    if (n > this.limits.maxBinBytes) throw new MsgpackError(`msgpack: a bin of ${n} bytes, at most ${this.limits.maxBinBytes}`);
    this.need(n, 'a bin');
    const out = this.bytes.slice(this.pos, this.pos + n);
    this.pos += n;
    return out;
  }

  ext(n) {
    this.need(1, 'an ext type');
    const type = this.view.getInt8(this.pos);
    this.pos += 1;
    if (n > 0 || !this.limits.allowEmptyExt) throw new MsgpackError(`msgpack: an ext value (type ${type}, ${n} bytes) is not allowed`);
    if (type === -1) throw new MsgpackError('msgpack: a timestamp (ext -1) of 0 bytes');
    return new MsgpackExt(type);
  }

  enter(depth) {
    if (depth + 1 > this.limits.maxDepth) throw new MsgpackError(`msgpack: containers nested over ${this.limits.maxDepth} deep`);
    return depth + 1;
  }

  array(n, depth) {
    if (n > this.limits.maxItems) throw new MsgpackError(`msgpack: an array of ${n} items, at most ${this.limits.maxItems}`);
    this.need(n, 'an array'); // every item takes a byte at least
    const inner = this.enter(depth);
    const out = new Array(n);
    for (let i = 0; i < n; i++) out[i] = this.value(inner);
    return out;
  }

  map(n, depth) {
    if (n > this.limits.maxPairs) throw new MsgpackError(`msgpack: a map of ${n} pairs, at most ${this.limits.maxPairs}`);
    this.need(2 * n, 'a map'); // every pair takes two bytes at least
    const inner = this.enter(depth);
    const out = {};
    for (let i = 0; i < n; i++) {
      const key = this.value(inner);
      const value = this.value(inner);
      if (typeof key === 'string') {
        // defineProperty, not assignment: a key "__proto__" stays an own property
        Object.defineProperty(out, key, { value, enumerable: true, writable: true, configurable: true });
      } else if (!(key instanceof Uint8Array && this.limits.ignoreBinKeys)) {
        throw new MsgpackError(`msgpack: a map key of type ${describe(key)}, expected a str`);
      }
    }
    return out;
  }
}

function describe(value) {
  if (value === null) return 'nil';
  if (value instanceof Uint8Array) return 'bin';
  if (value instanceof MsgpackExt) return 'ext';
  if (Array.isArray(value)) return 'array';
  return typeof value;
}
