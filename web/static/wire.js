// The facecast wire, version 2, receiver side (spec/wire.md, "Broadcast messages" and
// "A receiver must drop"): one message (one WebSocket or ZeroMQ frame, a Uint8Array) in,
// its fields out, after every check V2..V14 in the spec's order. A message that fails a
// check raises WireError whose message starts with the check's error name; the caller
// drops it, counts it and goes on. Nothing here allocates by a length it has not checked
// against the bytes it holds.
//
//   parseMessage(bytes, {nowMs}) ->
//     {kind: 'header', session, counter|null, streamHeader, info|null}
//     {kind: 'packet', counter, sendMs16, sendMs?, ptsOffset|null, packets: [Uint8Array]}
//     {kind: 'end', session}
//     {kind: 'audio', bytes}      (kind byte 0x01, spec/wire.md "Audio": not parsed here)
//
// Version 1 (multipart, "FCNW") never reaches a browser: it is refused as such.

import { decodeMsgpack, MsgpackError, MsgpackExt } from './msgpack.js';

export class WireError extends Error {
  constructor(message) {
    super(message);
    this.name = 'WireError';
  }
}

export const MAGIC2 = 0xF2;
export const MAX_PACKETS_PER_MESSAGE = 16;
export const MAX_PACKET_BYTES = 65535;
export const MAX_BATCH_PAYLOAD = 65535;
export const MAX_MESSAGE_BYTES = 2 + 2 + 2 + 6 + 3 * (MAX_PACKETS_PER_MESSAGE - 1) + MAX_BATCH_PAYLOAD;   // 65592
export const STREAM_HEADER_MIN = 49;      // spec/bitstream.md HEADER_MIN_BYTES
export const STREAM_HEADER_MAX = 1222;    // ... HEADER_MAX_BYTES (version 2, 8 segments of 255)
export const MAX_INFO_BYTES = 1024;
export const MAX_PTS_OFFSET = 2 ** 40 - 1;
export const MAX_DELAY_MS = 1000;
export const AUDIO_KIND_BYTE = 0x01;

const KIND_HEADER = 1;
const KIND_PACKET = 2;
const KIND_END = 3;
const FLAG_OFFSET = 0x20;                 // PACKET: a pts offset follows
const FLAG_COUNTER = 0x20;                // HEADER: a counter follows the session
const FLAG_INFO = 0x10;                   // HEADER: an info map follows the stream header

// The info map's known keys, in the order of spec/wire.md's table (W13 checks them in it).
export const INFO_KEYS = [
  ['model_port', 'int'], ['max_delay_ms', 'int'], ['model_bytes', 'int'], ['kbps', 'float'],
  ['intra_frames', 'int'], ['source', 'str'],
];
// "Info map": no str or bin over 256 bytes, no array over 16 items, no map over 32 pairs.
// Depth is bounded by the 1024 bytes (a container takes a byte at least).
const INFO_LIMITS = {
  maxDepth: MAX_INFO_BYTES, maxItems: 16, maxPairs: 32, maxStrBytes: 256, maxBinBytes: 256,
  allowEmptyExt: true,        // W11 drops "an ext value with data"
  binKeys: 'ignore',          // W11 lets bin keys through; no known key is one
  bigInts: true,              // so an int is told from a float (a bool is never an int)
};

const MAX_SAFE = BigInt(Number.MAX_SAFE_INTEGER);
const toNumber = (big) => (big <= MAX_SAFE && big >= -MAX_SAFE ? Number(big) : big);

/** The HEADER's info map (checks W10..W16): the known keys of the right type; the rest ignored.
 *  Ints come back as Numbers (a BigInt beyond 2^53), `kbps` always as a Number. */
export function parseInfo(bytes) {
  if (!(bytes instanceof Uint8Array)) throw new TypeError('parseInfo: expected a Uint8Array');
  if (bytes.length > MAX_INFO_BYTES) {                                  // W10
    throw new WireError(`info: ${bytes.length} bytes, at most ${MAX_INFO_BYTES}`);
  }
  let raw;
  try {
    raw = decodeMsgpack(bytes, INFO_LIMITS);                            // W11
  } catch (err) {
    if (err instanceof MsgpackError) throw new WireError(`info: not a msgpack map: ${err.message}`);
    throw err;
  }
  if (raw === null || typeof raw !== 'object' || Array.isArray(raw) || raw instanceof Uint8Array
      || raw instanceof MsgpackExt) {
    throw new WireError(`info: a msgpack ${describe(raw)}, expected a map`);   // W12
  }
  const info = {};
  for (const [key, type] of INFO_KEYS) {                                // W13
    if (!Object.prototype.hasOwnProperty.call(raw, key)) continue;
    let value = raw[key];
    if (value === null) continue;                                       // nil: as absent
    if (type === 'float' && typeof value === 'bigint') value = Number(value);
    const ok = type === 'int' ? typeof value === 'bigint'
      : type === 'float' ? typeof value === 'number' : typeof value === 'string';
    if (!ok) throw new WireError(`info ${key}: a ${describe(value)}, expected ${type}`);
    info[key] = typeof value === 'bigint' ? toNumber(value) : value;
  }
  if (info.model_port !== undefined && !(info.model_port >= 0 && info.model_port <= 65535)) {   // W14
    throw new WireError(`info model_port: ${info.model_port} is outside 0..65535`);
  }
  if (info.model_bytes !== undefined && info.model_bytes < 0) {         // W15
    throw new WireError('info model_bytes: negative');
  }
  if (info.max_delay_ms !== undefined && !(info.max_delay_ms >= 0 && info.max_delay_ms <= MAX_DELAY_MS)) {   // W16
    throw new WireError(`info max_delay_ms: ${info.max_delay_ms} is outside 0..${MAX_DELAY_MS}`);
  }
  return info;
}

function describe(value) {
  if (value === null) return 'nil';
  if (typeof value === 'bigint') return 'int';
  if (typeof value === 'number') return 'float';
  if (typeof value === 'string') return 'str';
  if (typeof value === 'boolean') return 'bool';
  if (value instanceof Uint8Array) return 'bin';
  if (Array.isArray(value)) return 'array';
  if (value instanceof MsgpackExt) return 'ext';
  return 'map';
}

/** (value, position after it) of the LEB128 number at `pos`, at most `maxBytes` long. */
export function readLeb128(bytes, pos, maxBytes, name) {
  let value = 0;
  let scale = 1;
  for (let k = 0; k < maxBytes; k++) {
    if (pos + k >= bytes.length) throw new WireError(`${name}: the message ends inside it`);
    const byte = bytes[pos + k];
    value += (byte & 0x7F) * scale;      // at most 6 bytes: 42 bits, exact in a Number
    scale *= 128;
    if ((byte & 0x80) === 0) return [value, pos + k + 1];
  }
  throw new WireError(`${name}: longer than ${maxBytes} bytes`);
}

/** The time, in ms since the epoch, that is `ms16` mod 2^16 and nearest `nowMs`. */
export function unwrapMs(ms16, nowMs) {
  const step = (((ms16 - nowMs) % 65536) + 65536) % 65536;
  return nowMs + (step >= 32768 ? step - 65536 : step);
}

const u16 = (b, at) => b[at] | (b[at + 1] << 8);
const u32 = (b, at) => (b[at] | (b[at + 1] << 8) | (b[at + 2] << 16) | (b[at + 3] << 24)) >>> 0;

function parsePacket(bytes, flags, nowMs) {
  if (flags & 0x10) throw new WireError('envelope flags: PACKET bit 4 must be zero');   // V5
  if (bytes.length < 6) throw new WireError(`PACKET: ${bytes.length} bytes, at least 7 with one packet`);   // V6
  const count = (flags & 0x0F) + 1;
  const counter = u16(bytes, 2);
  const sendMs16 = u16(bytes, 4);
  let pos = 6;
  let ptsOffset = null;
  if (flags & FLAG_OFFSET) {                                            // V7
    [ptsOffset, pos] = readLeb128(bytes, pos, 6, 'envelope pts_offset');
    if (ptsOffset > MAX_PTS_OFFSET) throw new WireError(`envelope pts_offset: ${ptsOffset} is outside 0..2**40-1`);
  }
  const lengths = [];
  let total = 0;
  for (let i = 0; i < count - 1; i++) {                                 // V8
    let n;
    [n, pos] = readLeb128(bytes, pos, 3, 'PACKET length');
    if (n < 1 || n > MAX_PACKET_BYTES) throw new WireError(`PACKET length: ${n}, must be 1..${MAX_PACKET_BYTES}`);
    lengths.push(n);
    total += n;
  }
  const last = bytes.length - pos - total;
  if (last < 1 || last > MAX_PACKET_BYTES) {                           // V9
    throw new WireError(`PACKET packet: the last packet is ${last} bytes, must be 1..${MAX_PACKET_BYTES}`);
  }
  if (total + last > MAX_BATCH_PAYLOAD) {                               // V10
    throw new WireError(`PACKET: ${total + last} bytes of packets, at most ${MAX_BATCH_PAYLOAD}`);
  }
  lengths.push(last);
  const packets = lengths.map((n) => {
    const p = bytes.slice(pos, pos + n);
    pos += n;
    return p;
  });
  const out = { kind: 'packet', counter, sendMs16, ptsOffset, count, packets };
  if (nowMs !== undefined) out.sendMs = unwrapMs(sendMs16, nowMs);
  return out;
}

function parseHeader(bytes, flags) {
  if (flags & 0x0F) throw new WireError('envelope flags: HEADER bits 3..0 must be zero');   // V5
  if (bytes.length < 6) throw new WireError(`HEADER: ${bytes.length} bytes, too short for its session`);   // V11
  const session = u32(bytes, 2);
  let pos = 6;
  let counter = null;
  if (flags & FLAG_COUNTER) {
    if (bytes.length < 8) throw new WireError(`HEADER: ${bytes.length} bytes, too short for its counter`);   // V11
    counter = u16(bytes, 6);
    pos = 8;
  }
  let size;                                                             // V12
  [size, pos] = readLeb128(bytes, pos, 3, 'HEADER stream header');
  if (size < STREAM_HEADER_MIN || size > STREAM_HEADER_MAX) {
    throw new WireError(`HEADER stream header: ${size} bytes, must be ${STREAM_HEADER_MIN}..${STREAM_HEADER_MAX}`);
  }
  if (size > bytes.length - pos) {
    throw new WireError(`HEADER stream header: ${size} bytes, the message holds ${bytes.length - pos}`);
  }
  const streamHeader = bytes.slice(pos, pos + size);
  const rest = bytes.subarray(pos + size);
  let info = null;
  if (flags & FLAG_INFO) {                                              // V13
    if (rest.length === 0) throw new WireError('info: flagged but empty');
    info = parseInfo(rest);
  } else if (rest.length > 0) {
    throw new WireError(`HEADER: ${rest.length} bytes after the stream header and no info flag`);
  }
  return { kind: 'header', session, counter, streamHeader, info };
}

/**
 * One version-2 broadcast message. `nowMs` (optional): the receiver's clock, in ms since
 * the epoch, against which a PACKET's 16-bit send time is unwrapped (`sendMs`).
 */
export function parseMessage(bytes, { nowMs } = {}) {
  if (!(bytes instanceof Uint8Array)) throw new TypeError('parseMessage: expected a Uint8Array');
  if (bytes.length >= 4 && bytes[0] === 0x46 && bytes[1] === 0x43 && bytes[2] === 0x4E && bytes[3] === 0x57) {
    throw new WireError('envelope version: a version 1 message ("FCNW", multipart); a browser receiver reads version 2 only');
  }
  if (bytes.length > MAX_MESSAGE_BYTES) {                               // V2
    throw new WireError(`message: ${bytes.length} bytes, at most ${MAX_MESSAGE_BYTES}`);
  }
  if (bytes.length < 2) throw new WireError(`envelope: ${bytes.length} bytes, a version-2 message has at least 2`);   // V3
  if (bytes[0] !== MAGIC2) {
    throw new WireError(`envelope magic: byte 0 is 0x${bytes[0].toString(16)}, not 0xf2 (version 2)`);
  }
  if (bytes[1] === AUDIO_KIND_BYTE) return { kind: 'audio', bytes };    // spec/wire.md "Audio"
  const kind = bytes[1] >> 6;
  const flags = bytes[1] & 0x3F;
  if (kind === KIND_PACKET) return parsePacket(bytes, flags, nowMs);
  if (kind === KIND_HEADER) return parseHeader(bytes, flags);
  if (kind === KIND_END) {
    if (flags) throw new WireError('envelope flags: END has none');     // V5
    if (bytes.length !== 6) throw new WireError(`END: ${bytes.length} bytes, must be 6`);   // V14
    return { kind: 'end', session: u32(bytes, 2) };
  }
  throw new WireError(`envelope kind: the kind byte 0x${bytes[1].toString(16)} is reserved (kind 00)`);   // V4
}
