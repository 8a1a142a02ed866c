// The page's receiver: WebSocket messages in, decoded frames out, then the jitter buffer and
// display clock over them. The same steps as the Python receiver (net/receiver.py) and
// player (player/timeline.py), and the same counters, so the two can be compared:
//
//   const rx = new StreamReceiver({ wantModel: (id) => ..., wallMs });
//   rx.setModel(id, decoderModel(parsed));        // when the model a HEADER names is ready
//   const frames = rx.handle(bytes, arrivalS);    // [{session, pts, pose, c, segments, guessed, readyMs}]
//   const tl = new Timeline(interpolators.linear, 'linear');
//   for (const f of frames) tl.add(f.session, f, arrivalS);
//   if (tl.dueTime() <= nowS) { const sample = tl.pop(); ... }
//
// Per message (spec/wire.md "A receiver must drop", then steps 1-4): the size and form
// checks (wire.js; a message that fails is dropped and counted); a HEADER or END of
// another session starts a new one (a publisher restart: the decoder, info, counter and
// pts offset forgotten); a HEADER whose stream header is new is parsed and, once its
// model is held, gives a decoder (Decoder with conceal: a long-term packet whose reference
// was lost decodes from a guess, as the Python receiver does); a PACKET's counter against
// the one expected gives lost packets (mod 2^16); its packets decode in order, one the
// decoder rejects counted and the next one tried (late join: packets before the first
// intra packet are rejected, so playing starts there).
//
// Nothing here throws on input: every failure is a counter. Times: `arrivalS` and the
// timeline's clock in seconds on one monotonic clock (performance.now() / 1000);
// `wallMs()` the wall clock against which the 16-bit send times are unwrapped.

import { parseMessage, WireError } from './wire.js';
import { parseAudio } from './sound.js';
import { Decoder, parseStreamHeader, BitstreamError } from './bitstream.js';

export const COUNTER_MOD = 65536;
export const SEQ_REPEAT_SLACK = 16;     // net/receiver.py: how far behind a repeated intra packet may be
export const LATE_RESET_SECONDS = 2.0;    // player/timeline.py
export const MAX_PTS_GAP = 250;           // player/timeline.py: a larger pts jump re-anchors
export const MAX_MODELS_WANTED = 1024;    // model ids remembered as refused
const EPS = 1e-6;

const sameBytes = (a, b) => a !== null && b !== null && a.length === b.length && a.every((v, i) => v === b[i]);

/** A decoded pts (a Number, or a BigInt past 2^53 from a hostile stream) as a Number. */
const ptsNumber = (pts) => (typeof pts === 'bigint' ? Number(pts) : pts);

export class StreamReceiver {
  constructor({ wantModel = () => {}, wallMs = () => performance.timeOrigin + performance.now(),
    onAudio = null } = {}) {
    this.onAudio = onAudio;           // (session, parsed AUDIO message): the page's sound
    this.wantModel = wantModel;
    this.wallMs = wallMs;
    this.models = new Map();          // id -> decoder model ({combinedVariances, ...})
    this.session = null;
    this.headerBytes = null;          // the stream header the decoder was made from
    this.header = null;
    this.pending = null;              // {bytes, header}: a HEADER whose model is not held yet
    this.decoder = null;
    this.info = {};
    this.ptsOffset = 0;
    this.nextCounter = null;
    this.nextSeq = null;              // the bitstream seq the next packet should have
    this.ended = false;
    this.everDecoded = false;
    this.lastError = '';
    this.stats = {
      messages: 0, wire_bytes: 0, dropped_messages: 0, malformed: 0, text_messages: 0,
      headers: 0, sessions: 0, packets: 0, packet_bytes: 0, lost_packets: 0, stale_packets: 0,
      undecodable_packets: 0, waiting_packets: 0, orphan_packets: 0, decoded_frames: 0,
      guessed_reference_packets: 0, seq_discontinuities: 0, unfit_headers: 0, model_pending: 0, audio_messages: 0, audio_bytes: 0,
      internal_errors: 0,
    };
  }

  get modelId() {
    return this.header ? this.header.modelId : (this.pending ? this.pending.header.modelId : null);
  }

  /** The model `id` is ready (its decoder half): a HEADER waiting for it gets its decoder. */
  setModel(id, model) {
    this.models.set(id, model);
    while (this.models.size > 2) this.models.delete(this.models.keys().next().value);   // MAX_MODELS_HELD
    if (this.pending && this.pending.header.modelId === id) this.takeHeader(this.pending.bytes, this.pending.header);
  }

  /** A text message (the stream has none): dropped, counted. */
  text(length) {
    this.stats.messages += 1;
    this.stats.wire_bytes += length;
    this.stats.text_messages += 1;
    this.stats.dropped_messages += 1;
    return [];
  }

  /** The frames decoded from one binary message (often none); never throws. */
  handle(bytes, arrivalS) {
    this.stats.messages += 1;
    this.stats.wire_bytes += bytes.length;
    try {
      return this.handleMessage(bytes, arrivalS);
    } catch (err) {
      this.stats.internal_errors += 1;
      this.stats.dropped_messages += 1;
      this.lastError = `internal error: ${err && err.name}: ${err && err.message}`;
      return [];
    }
  }

  /** `parse(bytes)`, or null with the message counted as malformed and dropped. */
  parsed(parse, bytes) {
    try {
      return parse(bytes);
    } catch (err) {
      if (!(err instanceof WireError)) throw err;
      this.stats.malformed += 1;
      this.stats.dropped_messages += 1;
      this.lastError = err.message;
      return null;
    }
  }

  handleMessage(bytes, arrivalS) {
    const msg = this.parsed((b) => parseMessage(b, { nowMs: Math.round(this.wallMs()) }), bytes);
    if (msg === null) return [];
    if (msg.kind === 'audio') {                 // the stream's sound: sound.js plays it
      this.stats.audio_messages += 1;
      this.stats.audio_bytes += bytes.length;
      const audio = this.parsed(parseAudio, bytes);
      if (audio === null) return [];
      if (this.onAudio && this.session !== null) this.onAudio(this.session, audio);
      return [];
    }
    if ((msg.kind === 'header' || msg.kind === 'end') && msg.session !== this.session) this.newSession(msg.session);
    if (msg.kind === 'header') return this.onHeader(msg);
    if (msg.kind === 'end') {
      this.ended = true;
      return [];
    }
    return this.onPacket(msg, arrivalS);
  }

  newSession(session) {
    this.session = session;
    this.headerBytes = this.header = this.pending = this.decoder = null;
    this.info = {};
    this.ptsOffset = 0;
    this.nextCounter = this.nextSeq = null;
    this.ended = false;
    this.stats.sessions += 1;
  }

  onHeader(msg) {
    this.stats.headers += 1;
    if (msg.counter !== null) {
      // A broadcast HEADER numbers the next packet: losses up to it are counted, and a
      // receiver away for 2^15 packets or more finds its place again.
      if (this.nextCounter !== null) {
        const step = (((msg.counter - this.nextCounter) % COUNTER_MOD) + COUNTER_MOD) % COUNTER_MOD;
        if (step < COUNTER_MOD / 2) this.stats.lost_packets += step;
      }
      this.nextCounter = msg.counter;
      this.nextSeq = null;            // losses counted here: the next packet sets the seq
    }
    if (msg.info) Object.assign(this.info, msg.info);
    if (sameBytes(msg.streamHeader, this.headerBytes)) return [];
    if (this.pending && sameBytes(msg.streamHeader, this.pending.bytes)) return [];
    let header;
    try {
      header = parseStreamHeader(msg.streamHeader);
    } catch (err) {
      if (!(err instanceof BitstreamError)) throw err;
      this.stats.malformed += 1;
      this.stats.dropped_messages += 1;
      this.lastError = `HEADER: ${err.message}`;
      return [];
    }
    this.takeHeader(msg.streamHeader, header);
    return [];
  }

  /** A new stream header: a decoder now if its model is held, else when it comes. */
  takeHeader(bytes, header) {
    const model = this.models.get(header.modelId);
    if (model === undefined) {
      this.pending = { bytes, header };
      this.stats.model_pending += 1;
      this.wantModel(header.modelId);
      return;
    }
    let decoder;
    try {
      // M1..M4: the header against the model; H10's rate is checked by the parser.
      decoder = new Decoder(bytes, { ...model, modelId: header.modelId }, { conceal: true });
    } catch (err) {
      if (!(err instanceof BitstreamError)) throw err;
      this.stats.unfit_headers += 1;         // the decoder we had, if any, goes on
      this.lastError = `HEADER: does not fit model ${header.modelId}: ${err.message}`;
      if (this.pending && this.pending.bytes === bytes) this.pending = null;
      return;
    }
    this.decoder = decoder;
    this.header = header;
    this.headerBytes = bytes;
    this.pending = null;
  }

  // The seq rule (net/receiver.py _check_seq, spec/wire.md): where the packets' seq jumps
  // (a looped stream file starts it again at each pass), the decoder's reference is
  // forgotten rather than guessed across; a repeated intra packet (up to 16 behind) is not
  // a jump.
  checkSeq(packet, lost) {
    const seq = packet[0] & 0x7f;
    const intra = (packet[0] >> 7) === 1;
    if (this.nextSeq !== null && lost !== null) {
      const drift = (((seq - (this.nextSeq + lost)) % 128) + 128) % 128;
      if (drift >= 128 - SEQ_REPEAT_SLACK) {
        if (!intra) this.nextSeq = (seq + 1) % 128;
        return;
      }
      if (drift !== 0 && this.decoder !== null) {
        this.stats.seq_discontinuities += 1;
        this.decoder.reset();
      }
    }
    this.nextSeq = (seq + 1) % 128;
  }

  onPacket(msg, arrivalS) {
    const n = msg.packets.length;
    if (this.session === null) {              // no HEADER or END yet: no session to put them in
      this.stats.orphan_packets += n;
      return [];
    }
    this.stats.packets += n;
    for (const p of msg.packets) this.stats.packet_bytes += p.length;
    let lost = null;
    if (this.nextCounter !== null) {
      const step = (((msg.counter - this.nextCounter) % COUNTER_MOD) + COUNTER_MOD) % COUNTER_MOD;
      if (step >= COUNTER_MOD / 2) {           // a duplicate, or one from the past
        this.stats.stale_packets += n;
        return [];
      }
      this.stats.lost_packets += step;
      lost = step;
    }
    this.nextCounter = (msg.counter + n) % COUNTER_MOD;
    if (msg.ptsOffset !== null) this.ptsOffset = msg.ptsOffset;
    const decoded = [];
    for (const [i, packet] of msg.packets.entries()) {
      if (packet.length) this.checkSeq(packet, i === 0 ? lost : 0);
      if (this.decoder === null) {
        this.stats.waiting_packets += 1;
        continue;
      }
      let frames;
      try {
        frames = this.decoder.decode(packet);
      } catch (err) {
        if (!(err instanceof BitstreamError)) throw err;
        this.stats.undecodable_packets += 1;
        this.lastError = err.message;
        continue;
      }
      const guessed = this.decoder.lastConcealed;
      if (guessed) this.stats.guessed_reference_packets += 1;
      for (const f of frames) decoded.push({ f, guessed });
    }
    if (decoded.length === 0) return [];
    this.everDecoded = true;
    this.stats.decoded_frames += decoded.length;
    const rate = this.header.rateNum / this.header.rateDen;
    let newest = -Infinity;
    for (const { f } of decoded) newest = Math.max(newest, ptsNumber(f.pts));
    const sendMs = msg.sendMs;
    // Each frame's own time at the publisher: the send time less its distance, in frame
    // periods, from the newest frame of the message (net/receiver.py ready_us).
    return decoded.map(({ f, guessed }) => ({
      session: this.session, pts: this.ptsOffset + ptsNumber(f.pts), pose: f.pose, c: f.c,
      segments: f.segments || [], guessed, readyMs: sendMs - ((newest - ptsNumber(f.pts)) * 1000) / rate,
      arrivalS, rate,
    }));
  }
}

/**
 * The jitter buffer and display clock (player/timeline.py, the same rules): the first
 * frame of a session (pts p0, arriving at a) anchors it; output frame k is due at
 * a + delay + (k - k0) / outFps and shows stream time p0 + (k - k0) * rate / outFps;
 * delay = jitterFrames / rate. A frame arriving earlier than the anchor predicts moves
 * the anchor earlier; a pts further than maxGap from the stream time due re-anchors (a
 * pts jump of 2^34 moves the display to it); a sample whose neighbours are not both
 * known is concealed from the nearest known frames (extrapolated at most maxExtrapolate
 * frames, then held).
 */
export class Timeline {
  constructor(interpolate, { rate = 25, outFps = null, jitterFrames = 3, support = 1, keep = 32,
    maxExtrapolate = 2, maxGap = MAX_PTS_GAP } = {}) {
    this.interpolate = interpolate;
    this.support = support;
    this.keep = keep;
    this.maxExtrapolate = maxExtrapolate;
    this.maxGap = Math.max(maxGap, keep);
    this.setRate(rate, outFps, jitterFrames);
    this.frames = new Map();       // pts -> frame
    this.session = null;
    this.anchor = null;            // {arrival, p0, k0}
    this.nextIndex = 0;
    this.lastFrame = null;
    this.reanchored = 0;
    this.reanchoredGaps = 0;
    this.reanchoredLate = 0;       // every frame late for LATE_RESET_SECONDS: re-anchored later
    this.lateSince = null;         // arrival of the first of the frames all late since
  }

  setRate(rate, outFps, jitterFrames) {
    this.rate = rate;
    this.outFps = outFps || rate;
    this.delay = jitterFrames / rate;
  }

  setInterpolator(interpolate, support) {
    this.interpolate = interpolate;
    this.support = support;
  }

  add(session, frame, arrival) {
    const pts = frame.pts;
    if (!Number.isFinite(pts)) return;
    if (session !== this.session) {            // a restart: a new timeline, same output
      this.session = session;
      this.frames.clear();
      this.anchor = null;
      this.lateSince = null;
    }
    const first = this.frames.values().next();
    if (!first.done && first.value.c.length !== frame.c.length) this.frames.clear();   // n_c changed
    if (this.anchor !== null && Math.abs(pts - this.streamTime(this.nextIndex)) > this.maxGap) {
      this.frames.clear();                     // not jitter: a jump of the stream's clock
      this.anchor = null;
      this.reanchoredGaps += 1;
    }
    if (this.anchor !== null) {                // player/timeline.py: late for 2 s, re-anchor
      const late = arrival > this.anchor.arrival + this.delay + (pts - this.anchor.p0) / this.rate;
      if (!late) this.lateSince = null;
      else if (this.lateSince === null) this.lateSince = arrival;
      else if (arrival - this.lateSince >= LATE_RESET_SECONDS) {
        this.anchor = this.lateSince = null;
        this.reanchoredLate += 1;
      }
    }
    if (this.anchor === null) {
      this.anchor = { arrival, p0: pts, k0: this.nextIndex };
      this.lateSince = null;
    } else {
      if (pts < this.streamTime(this.nextIndex) - this.keep) return;     // hopelessly late
      const { arrival: a, p0, k0 } = this.anchor;
      const expected = a + (pts - p0) / this.rate;
      if (arrival < expected - 0.5 / this.rate) {
        this.anchor = { arrival: a - (expected - arrival), p0, k0 };
        this.reanchored += 1;
      }
    }
    this.frames.set(pts, frame);
    if (this.frames.size > 2 * this.keep) {
      const horizon = this.streamTime(this.nextIndex) - this.keep;
      for (const p of [...this.frames.keys()]) if (p < horizon) this.frames.delete(p);
    }
  }

  /** The page-clock time (s) the display shows stream time `s`; null before any frame. */
  timeAt(s) {
    if (this.anchor === null) return null;
    const { arrival, p0 } = this.anchor;
    return arrival + this.delay + (s - p0) / this.rate;
  }

  streamTime(k) {
    const { p0, k0 } = this.anchor;
    return p0 + ((k - k0) * this.rate) / this.outFps;
  }

  /** When the next output frame is due (seconds), or null before any frame / between sessions. */
  dueTime() {
    if (this.anchor === null) return null;
    const { arrival, k0 } = this.anchor;
    return arrival + this.delay + (this.nextIndex - k0) / this.outFps;
  }

  /** Pass over `n` output frames without showing them (the display fell behind). */
  skip(n) {
    if (this.anchor !== null) this.nextIndex += Math.max(0, Math.floor(n));
  }

  /** The next output frame: {index, streamTime, frame, concealed, newestReadyMs}; null if none. */
  pop() {
    if (this.anchor === null) return null;
    const k = this.nextIndex;
    const s = this.streamTime(k);
    const { frame, concealed, newestReadyMs } = this.sample(s);
    this.nextIndex += 1;
    if (frame === null) return null;
    this.lastFrame = frame;
    return { index: k, streamTime: s, frame, concealed, newestReadyMs };
  }

  sample(s) {
    const lo = Math.floor(s + EPS);
    const hi = Math.ceil(s - EPS);
    const known = this.frames;
    let concealed = true;
    if (known.has(lo) && known.has(hi)) {
      if (lo === hi) return { frame: known.get(lo), concealed: false, newestReadyMs: known.get(lo).readyMs };
      concealed = false;
    }
    const keys = [...known.keys()].sort((a, b) => a - b);
    const before = keys.filter((p) => p >= s - this.keep && p <= s + EPS).slice(-(this.support + 1));
    const after = keys.filter((p) => p > s + EPS && p <= s + this.keep).slice(0, this.support + 1);
    const points = before.concat(after);
    if (points.length === 0) return { frame: this.lastFrame, concealed: true, newestReadyMs: null };
    let query = s;
    if (after.length === 0) query = Math.min(s, before[before.length - 1] + this.maxExtrapolate);
    else if (before.length === 0) query = Math.max(s, after[0] - this.maxExtrapolate);
    const frame = this.interpolate(points.map((p) => known.get(p)), query);
    return { frame, concealed, newestReadyMs: concealed ? null : known.get(hi).readyMs };
  }
}

/** p-th percentile (linear, as numpy's default) of an array of numbers; null if empty. */
export function percentile(values, p) {
  if (values.length === 0) return null;
  const v = Float64Array.from(values).sort();
  const x = ((v.length - 1) * p) / 100;
  const i = Math.floor(x);
  const w = x - i;
  return i + 1 < v.length ? v[i] * (1 - w) + v[i + 1] * w : v[i];
}
