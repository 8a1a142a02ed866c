// The stream's sound in the page (spec/wire.md "Audio"): AUDIO messages parsed with the
// checks A1..A5 (net/wire.py parse_audio), their Opus packets decoded by WebCodecs'
// AudioDecoder where the browser has it, and each packet scheduled on a WebAudio
// AudioContext at the instant the display clock shows the same stream time, so the
// sound keeps to the face as `facecast play` keeps it (player/playback.py).
//
// Time: an audio pts counts 48 kHz samples on the session's timeline, sample 0 at video
// pts 0, so audio pts A is stream time A * rate / 48000 (in video frames). The display
// clock (receiver.js Timeline.timeAt) says when the page shows a stream time; a packet is
// scheduled as soon as it is decoded; one whose time passed less than LATE_S ago starts at
// once, one later than that is dropped (counted: audio_late), not played out of time.
//
// Bounds (a stream is hostile): a message holds 1..16 packets of 1..1275 bytes (A1..A5);
// at most MAX_DECODE_QUEUE packets wait in the decoder and MAX_PENDING decoded ones for
// the display clock (the oldest dropped first); a new session forgets them all.

import { WireError, readLeb128 } from './wire.js';

export const AUDIO_RATE = 48000;
export const FRAME_CODES = [120, 240, 480, 960, 1920, 2880];     // d = 0..5: samples a packet
export const MAX_AUDIO_PACKETS = 16;
export const MAX_AUDIO_PACKET_BYTES = 1275;
export const MAX_AUDIO_PTS = 2 ** 40 - 1;
const MAX_PENDING = 256;            // decoded packets waiting for the clock: 5 s of 20 ms
const MAX_DECODE_QUEUE = 64;        // packets handed to the decoder and not yet out
const LATE_S = 0.04;                // a packet up to this late starts at once (the A/V target);
                                    // later than that it is dropped, not played out of time
const MAX_AHEAD_S = 10;             // further ahead than this: the clock is not the stream's yet
const SCHEDULED_KEPT = 512;         // the scheduled packets remembered for the sync measure

/** {counter, sendMs16, pts, frameSamples, packets} of an AUDIO message, or a WireError
 * naming the field (spec/wire.md "Audio", A1..A5, in that order). */
export function parseAudio(bytes) {
  if (bytes.length < 9) throw new WireError(`AUDIO: ${bytes.length} bytes, at least 9 with one packet`);   // A1
  const counter = bytes[2] | (bytes[3] << 8);
  const sendMs16 = bytes[4] | (bytes[5] << 8);
  let [pts, pos] = readLeb128(bytes, 6, 6, 'AUDIO pts');                                            // A2
  if (pts > MAX_AUDIO_PTS) throw new WireError(`AUDIO pts: ${pts} is outside 0..2**40-1`);
  if (pos >= bytes.length) throw new WireError('AUDIO format: the message ends before it');
  const format = bytes[pos];
  pos += 1;
  const code = format >> 4;
  if (code >= FRAME_CODES.length) throw new WireError(`AUDIO format: frame code ${code}, one of 0..5`);   // A3
  const count = (format & 0x0F) + 1;
  const lengths = [];
  for (let k = 0; k < count - 1; k++) {                                                             // A4
    let n;
    [n, pos] = readLeb128(bytes, pos, 2, 'AUDIO length');
    if (n < 1 || n > MAX_AUDIO_PACKET_BYTES) throw new WireError(`AUDIO length: ${n}, must be 1..${MAX_AUDIO_PACKET_BYTES}`);
    lengths.push(n);
  }
  const last = bytes.length - pos - lengths.reduce((a, b) => a + b, 0);
  if (last < 1 || last > MAX_AUDIO_PACKET_BYTES) {                                                  // A5
    throw new WireError(`AUDIO packet: the last packet is ${last} bytes, must be 1..${MAX_AUDIO_PACKET_BYTES}`);
  }
  const packets = [];
  for (const n of [...lengths, last]) {
    packets.push(bytes.subarray(pos, pos + n));
    pos += n;
  }
  return { counter, sendMs16, pts, frameSamples: FRAME_CODES[code], packets };
}

/** Whether this browser can play the sound (WebCodecs' AudioDecoder and WebAudio). */
export function soundSupported() {
  return typeof AudioDecoder === 'function' && typeof EncodedAudioChunk === 'function'
    && (typeof AudioContext === 'function');
}

export class Sound {
  /**
   * `timeAt(s)`: the page-clock time (s) the display shows stream time `s` (null before a
   * frame); `rate()`: the stream's frames a second (null before a HEADER); `now()`: the page
   * clock in seconds (performance.now() / 1000).
   */
  constructor({ timeAt, rate, now }) {
    this.timeAt = timeAt;
    this.rate = rate;
    this.now = now;
    this.ctx = null;
    this.decoder = null;
    this.state = soundSupported() ? 'off' : 'unsupported';
    this.pending = [];              // decoded: {pts, samples: Float32Array}
    this.ptsOf = new Map();         // decoder timestamp (us) -> audio pts
    this.scheduled = [];            // [startStream, endStream, startPageS]
    this.session = null;
    this.stats = { audio_decoded: 0, audio_played: 0, audio_started_late: 0, audio_late: 0,
      audio_overflow: 0, audio_decode_errors: 0, audio_packets_in: 0 };
  }

  /** Start (a user's click, or ?sound=1 where the browser lets a page play unasked). */
  enable() {
    if (this.state === 'unsupported') return;
    try {
      if (!this.ctx) this.ctx = new AudioContext({ latencyHint: 'interactive' });
      if (this.ctx.state === 'suspended') this.ctx.resume();
      this.state = 'on';
    } catch (err) {
      this.state = 'unsupported';
    }
  }

  disable() {
    if (this.state === 'on') this.state = 'off';
    this.pending = [];
    if (this.ctx) this.ctx.suspend();
  }

  _decoder() {
    if (this.decoder && this.decoder.state !== 'closed') return this.decoder;
    this.decoder = new AudioDecoder({
      output: (data) => this._decoded(data),
      error: () => { this.stats.audio_decode_errors += 1; this.decoder = null; },
    });
    this.decoder.configure({ codec: 'opus', sampleRate: AUDIO_RATE, numberOfChannels: 1 });
    return this.decoder;
  }

  /** An AUDIO message of session `session` (parsed by parseAudio). */
  push(session, audio) {
    if (session !== this.session) {             // a new session: nothing of the old one plays
      this.session = session;
      this.pending = [];
      this.ptsOf.clear();
      this.scheduled = [];
    }
    this.stats.audio_packets_in += audio.packets.length;
    if (this.state !== 'on') return;
    const decoder = this._decoder();
    audio.packets.forEach((data, i) => {
      if (decoder.decodeQueueSize >= MAX_DECODE_QUEUE) {
        this.stats.audio_overflow += 1;
        return;
      }
      const pts = audio.pts + i * audio.frameSamples;
      const timestamp = Math.round((pts * 1e6) / AUDIO_RATE);
      this.ptsOf.set(timestamp, pts);
      if (this.ptsOf.size > 4 * MAX_DECODE_QUEUE) this.ptsOf.delete(this.ptsOf.keys().next().value);
      decoder.decode(new EncodedAudioChunk({ type: 'key', timestamp, data }));
    });
  }

  _decoded(data) {
    try {
      const pts = this.ptsOf.get(data.timestamp);
      this.ptsOf.delete(data.timestamp);
      if (pts === undefined || this.state !== 'on') return;
      const samples = new Float32Array(data.numberOfFrames);
      data.copyTo(samples, { planeIndex: 0, format: 'f32-planar' });
      this.stats.audio_decoded += 1;
      this.pending.push({ pts, samples, sampleRate: data.sampleRate });
      if (this.pending.length > MAX_PENDING) {
        this.pending.shift();
        this.stats.audio_overflow += 1;
      }
    } finally {
      data.close();
    }
    this.pump();                     // at once: a loaded page's next tick may be too late
  }

  /** Schedule every decoded packet whose time the display clock knows (called each tick). */
  pump() {
    const rate = this.rate();
    if (this.state !== 'on' || !this.ctx || !rate) return;
    const keep = [];
    for (const p of this.pending) {
      const start = (p.pts * rate) / AUDIO_RATE;           // stream time, in frames
      const at = this.timeAt(start);
      if (at === null) { keep.push(p); continue; }
      const ahead = at - this.now();
      if (ahead < -LATE_S) { this.stats.audio_late += 1; continue; }
      if (ahead < 0) this.stats.audio_started_late += 1;
      if (ahead > MAX_AHEAD_S) { keep.push(p); continue; }
      const buffer = this.ctx.createBuffer(1, p.samples.length, p.sampleRate);
      buffer.copyToChannel(p.samples, 0);
      const source = this.ctx.createBufferSource();
      source.buffer = buffer;
      source.connect(this.ctx.destination);
      source.start(this.ctx.currentTime + Math.max(ahead, 0));
      this.stats.audio_played += 1;
      const end = start + (p.samples.length / p.sampleRate) * rate;
      this.scheduled.push([start, end, at + Math.max(-ahead, 0)]);
      if (this.scheduled.length > SCHEDULED_KEPT) this.scheduled.shift();
    }
    this.pending = keep.slice(-MAX_PENDING);
  }

  /** When the sound of stream time `s` was scheduled to play (page clock, s), or null. */
  scheduledAt(s) {
    const rate = this.rate();
    for (let k = this.scheduled.length - 1; k >= 0; k--) {
      const [start, end, at] = this.scheduled[k];
      if (s >= start && s < end) return at + (s - start) / rate;
    }
    return null;
  }
}
