// The page: joins the stream at /stream, fetches the model the stream names from
// /models/<id> once (progress shown, SHA-256 checked against the id by readModelFile,
// a mismatch refused and shown), decodes (receiver.js), and draws the face at each
// frame's time (the display clock, with the interpolator chosen in the select).
//
// For scripts: <output id="stats"> holds JSON (frames, fps, kbps, wire_kbps, model_id,
// lost_packets, concealed_frames, latency_ms_p50/p99, renderer, dropped_messages, ...),
// rewritten every STATS_MS; window.facecastPage.stats() returns the same object.
// Query parameters: interp=NAME, scale=N, jitter=FRAMES (the Python player's --jitter),
// timing=1 (frame_ms includes waiting for the GPU: for benchmarks), sound=1 (play the
// stream's sound from the start where the browser lets a page do so unasked; else the
// "sound" button).
//
// Hostile input never stops the page: a message that fails a check is dropped and
// counted (dropped_messages), a model that fails its checks is refused (model_error) and
// the page goes on reading the stream, waiting for a HEADER naming a model it can use.

import { StreamReceiver, Timeline, percentile } from './receiver.js';
import { readModelFile, decoderModel, MAX_MODEL_BYTES } from './modelfile.js';
import { faceModelOf, posedLandmarks } from './facemodel.js';
import { createRenderer } from './render_gl.js';
import { interpolators } from './interpolate.js';
import { Sound } from './sound.js';

const STATS_MS = 250;
const RATE_WINDOW_S = 5;            // bit rates over the last 5 s
const FPS_WINDOW_S = 2;
const LATENCIES_KEPT = 2000;
const RECONNECT_MIN_MS = 250;
const RECONNECT_MAX_MS = 10000;
const MODEL_RETRY_MAX_MS = 30000;
const MAX_CANVAS_SIDE = 4096;       // player/playback.py
const MAX_CANVAS_PIXELS = 2097152;
const SUPPORT = { hold: 1, linear: 1, cubic: 2, 'catmull-rom': 2 };

const $ = (id) => document.getElementById(id);
const params = new URLSearchParams(location.search);
const wallMs = () => performance.timeOrigin + performance.now();
const nowS = () => performance.now() / 1000;
const TIMING = params.get('timing') === '1';

const page = {
  state: 'connecting',
  ws: null,
  wsState: 'connecting',
  reconnects: 0,
  attempt: 0,
  models: new Map(),                // id -> {decoder, face}
  refused: new Map(),               // id -> why (never fetched again)
  fetching: null,                   // {id, loaded, total}
  modelError: '',
  modelFetches: 0,
  renderer: null,                   // {renderer, modelId, shift: [dx, dy]}
  rendererKind: 'none',
  renderError: '',
  frames: 0,
  concealed: 0,
  skipped: 0,
  absurd: 0,
  renderErrors: 0,
  pageErrors: 0,
  drawnAt: [],                      // times (s) of the frames drawn in the last FPS_WINDOW_S
  latencies: [],                    // publisher (frame ready) -> drawn, ms
  transit: [],                      // publisher (frame ready) -> its message here, ms
  frameMs: [],                      // render time of a frame
  decodeMs: [],                     // receiver.handle time of a message that gave frames
  rateSnapshots: [],                // [t, packet_bytes, wire_bytes, audio_bytes]
  avSync: [],                       // a frame drawn minus its sound's scheduled time, ms
  startedAt: nowS(),
  interp: 'linear',
  scale: 2,
  jitterFrames: 3,
};

const timeline = new Timeline(interpolators.linear, { support: 1 });
const sound = new Sound({
  timeAt: (s) => timeline.timeAt(s),
  rate: () => (rx.header ? rx.header.rateNum / rx.header.rateDen : null),
  now: nowS,
});
const rx = new StreamReceiver({ wantModel: (id) => getModel(id), wallMs,
  onAudio: (session, audio) => sound.push(session, audio) });

// ---------------------------------------------------------------- the WebSocket

function connect() {
  const url = `${location.protocol === 'https:' ? 'wss' : 'ws'}://${location.host}/stream`;
  let ws;
  try {
    ws = new WebSocket(url);
  } catch (err) {
    scheduleReconnect();
    return;
  }
  ws.binaryType = 'arraybuffer';
  page.ws = ws;
  page.wsState = 'connecting';
  ws.onopen = () => { page.wsState = 'open'; };
  ws.onmessage = (event) => {
    page.attempt = 0;
    const arrival = nowS();
    if (typeof event.data === 'string') {       // the stream has no text messages
      rx.text(event.data.length);
      return;
    }
    const t0 = performance.now();
    const frames = rx.handle(new Uint8Array(event.data), arrival);
    if (frames.length) keep(page.decodeMs, performance.now() - t0);
    const wall = wallMs();
    for (const f of frames) {
      timeline.add(f.session, f, arrival);
      keep(page.transit, wall - f.readyMs);      // publisher (frame ready) -> here
    }
  };
  ws.onclose = () => {
    page.wsState = 'closed';
    if (page.ws === ws) scheduleReconnect();
  };
  ws.onerror = () => {};                        // onclose follows
}

/** Append to a ring of the newest LATENCIES_KEPT values. */
function keep(ring, value) {
  ring.push(value);
  if (ring.length > LATENCIES_KEPT) ring.splice(0, ring.length - LATENCIES_KEPT);
}

function scheduleReconnect() {
  // Exponential backoff with jitter, so a restarted server is not met by every page at once.
  const base = Math.min(RECONNECT_MAX_MS, RECONNECT_MIN_MS * 2 ** page.attempt);
  page.attempt = Math.min(page.attempt + 1, 16);
  page.reconnects += 1;
  setTimeout(connect, base * (0.5 + Math.random() / 2));
}

// ---------------------------------------------------------------- the model

function getModel(id) {
  const held = page.models.get(id);
  if (held) {
    rx.setModel(id, held.decoder);
    return;
  }
  if (page.refused.has(id) || (page.fetching && page.fetching.id === id)) return;
  if (page.fetching) return;                    // one fetch at a time; a later HEADER asks again
  fetchModel(id, 0);
}

async function fetchModel(id, attempt) {
  page.fetching = { id, loaded: 0, total: null };
  page.modelFetches += 1;
  let retry = null;
  try {
    const response = await fetch(`/models/${id}`);
    if (response.status === 404 || response.status === 503) {
      retry = `the server has no model ${id} yet (HTTP ${response.status})`;
      throw new Error(retry);
    }
    if (!response.ok) throw new Error(`HTTP ${response.status}`);
    const declared = Number(response.headers.get('Content-Length'));
    if (declared > MAX_MODEL_BYTES) refuse(id, `model ${id}: ${declared} bytes, more than this page takes (${MAX_MODEL_BYTES})`);
    page.fetching.total = Number.isFinite(declared) && declared > 0 ? declared : null;
    const buffer = await readBody(response, page.fetching);
    const parsed = await readModelFile(buffer, { expectId: id, where: `/models/${id}` });
    const decoder = decoderModel(parsed);
    const face = await faceModelOf(parsed);
    page.models.set(id, { decoder, face });
    while (page.models.size > 2) page.models.delete(page.models.keys().next().value);
    page.modelError = '';
    page.fetching = null;
    rx.setModel(id, decoder);
  } catch (err) {
    page.fetching = null;
    if (err && err.refused) {
      // refused already
    } else if (err && (err.name === 'ModelFileError' || err.name === 'RangeError')) {
      refuse(id, err.message, false);           // a file that fails its checks: never again
    } else {
      page.modelError = `model ${id}: ${err && err.message}; trying again`;
      const wait = Math.min(MODEL_RETRY_MAX_MS, 1000 * 2 ** attempt);
      setTimeout(() => {
        if (rx.modelId === id && !page.models.has(id) && !page.fetching) fetchModel(id, attempt + 1);
      }, wait);
      return;
    }
  }
  // A HEADER that came meanwhile may name another model (a publisher restarted with it).
  const wanted = rx.pending ? rx.pending.header.modelId : null;
  if (wanted && wanted !== id) getModel(wanted);
}

function refuse(id, why, raise = true) {
  page.refused.set(id, why);
  while (page.refused.size > 1024) page.refused.delete(page.refused.keys().next().value);
  page.modelError = `refused: ${why}`;
  if (raise) {
    const err = new Error(why);
    err.refused = true;
    throw err;
  }
}

async function readBody(response, progress) {
  if (!response.body || !response.body.getReader) {
    const buffer = await response.arrayBuffer();
    progress.loaded = buffer.byteLength;
    return buffer;
  }
  const reader = response.body.getReader();
  const chunks = [];
  for (;;) {
    const { done, value } = await reader.read();
    if (done) break;
    progress.loaded += value.length;
    if (progress.loaded > MAX_MODEL_BYTES) {
      reader.cancel();
      refuse(progress.id, `model ${progress.id}: over ${MAX_MODEL_BYTES} bytes`);
    }
    chunks.push(value);
  }
  const out = new Uint8Array(progress.loaded);
  let at = 0;
  for (const c of chunks) { out.set(c, at); at += c.length; }
  return out.buffer;
}

// ---------------------------------------------------------------- drawing

/** The canvas for this model: the plate, else a crop around the first face (player/playback.py). */
function canvasFor(face, frame) {
  if (face.plate) return { width: face.plate.width, height: face.plate.height, shift: [0, 0] };
  const lm = posedLandmarks(face, frame.pose, frame.c);
  let lo = [Infinity, Infinity];
  let hi = [-Infinity, -Infinity];
  for (let i = 0; i < lm.length; i += 2) {
    lo = [Math.min(lo[0], lm[i]), Math.min(lo[1], lm[i + 1])];
    hi = [Math.max(hi[0], lm[i]), Math.max(hi[1], lm[i + 1])];
  }
  if (![...lo, ...hi].every(Number.isFinite)) return null;
  const pad = [0.5 * (hi[0] - lo[0]), 0.5 * (hi[1] - lo[1])];
  lo = [Math.floor(lo[0] - pad[0]), Math.floor(lo[1] - pad[1])];
  hi = [Math.ceil(hi[0] + pad[0]), Math.ceil(hi[1] + pad[1])];
  let size = [hi[0] - lo[0], hi[1] - lo[1]];
  if (size.some((v) => v < 16 || v > MAX_CANVAS_SIDE) || size[0] * size[1] > MAX_CANVAS_PIXELS) {
    const centre = [(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2];
    size = size.map((v) => Math.min(Math.max(v, 16), MAX_CANVAS_SIDE));
    if (size[0] * size[1] > MAX_CANVAS_PIXELS) {
      const k = Math.sqrt(MAX_CANVAS_PIXELS / (size[0] * size[1]));
      size = size.map((v) => Math.max(16, v * k));
    }
    size = size.map((v) => 2 * Math.floor(v / 2));
    lo = [Math.floor(centre[0] - size[0] / 2), Math.floor(centre[1] - size[1] / 2)];
  }
  const [w, h] = size.map((v) => v + (v % 2));
  return { width: w, height: h, shift: [-lo[0], -lo[1]] };
}

function rendererFor(modelId, frame) {
  if (page.renderer && page.renderer.modelId === modelId) return page.renderer;
  const held = page.models.get(modelId);
  if (!held) return null;
  const size = canvasFor(held.face, frame);
  if (!size) return null;
  const canvas = document.createElement('canvas');     // a fresh one: a context per renderer
  canvas.id = 'face';
  try {
    const renderer = createRenderer(canvas, held.face, { width: size.width, height: size.height });
    $('face').replaceWith(canvas);
    page.renderer = { renderer, modelId, shift: size.shift };
    page.rendererKind = renderer.kind;
    page.renderError = '';
    applyScale();
  } catch (err) {
    page.renderer = { renderer: null, modelId, shift: size.shift };
    page.rendererKind = 'none';
    page.renderError = `${err && err.name}: ${err && err.message}`;
  }
  return page.renderer;
}

function draw(sample) {
  const frame = sample.frame;
  const modelId = rx.header ? rx.header.modelId : null;
  if (!modelId || !frame) return;
  const finite = Array.prototype.every.call(frame.pose, Number.isFinite)
    && Array.prototype.every.call(frame.c, Number.isFinite);
  if (!finite) {
    page.absurd += 1;
    return;
  }
  const current = rendererFor(modelId, frame);
  if (!current || !current.renderer) return;
  const pose = Float64Array.from(frame.pose);
  pose[2] += current.shift[0];
  pose[3] += current.shift[1];
  const t0 = performance.now();
  try {
    current.renderer.render({ pts: frame.pts, pose, c: frame.c, segments: frame.segments || [] });
    // ?timing=1: wait for the GPU to finish each frame, so frame_ms is the whole cost
    // (a benchmark's frame budget), not only the time to hand it the work.
    if (TIMING && current.renderer.finish) current.renderer.finish();
  } catch (err) {
    page.renderErrors += 1;
    page.renderError = `${err && err.name}: ${err && err.message}`;
    return;
  }
  keep(page.frameMs, performance.now() - t0);
}

function applyScale() {
  const canvas = $('face');
  if (page.renderer && page.renderer.renderer) {
    canvas.style.width = `${page.renderer.renderer.width * page.scale}px`;
    canvas.style.height = `${page.renderer.renderer.height * page.scale}px`;
  }
}

// ---------------------------------------------------------------- the display clock

function syncTimeline() {
  const header = rx.header;
  if (!header) return;
  const rate = header.rateNum / header.rateDen;
  const held = Number(rx.info.max_delay_ms) || 0;
  // The jitter buffer grows by the publisher's aggregation delay (player/playback.py).
  const jitter = page.jitterFrames + Math.ceil((held * rate) / 1000 - 1e-9);
  if (timeline.rate !== rate || timeline.delay !== jitter / rate) timeline.setRate(rate, null, jitter);
}

function tick() {
  try {
    syncTimeline();
    sound.pump();
    const now = nowS();
    const due = timeline.dueTime();
    if (due === null || due > now) return;
    // Every output frame now due: the newest is drawn, the ones before it passed over
    // (the display fell behind, or came back from a hidden tab).
    const late = Math.floor((now - due) * timeline.outFps);
    if (late > 0) {
      timeline.skip(late);
      page.skipped += late;
    }
    const sample = timeline.pop();
    if (!sample) return;
    if (sample.concealed) page.concealed += 1;
    else if (sample.newestReadyMs !== null) {
      keep(page.latencies, wallMs() - sample.newestReadyMs);
    }
    draw(sample);
    const heard = sound.scheduledAt(sample.streamTime);
    if (heard !== null) keep(page.avSync, (nowS() - heard) * 1000);
    page.frames += 1;
    page.drawnAt.push(now);
  } catch (err) {
    page.pageErrors += 1;
    page.renderError = `${err && err.name}: ${err && err.message}`;
  }
}

// The clock runs on timers set for each frame's due time, not on animation frames: a
// headless or loaded browser gives far fewer of those than 25 a second (15 measured in
// headless Chromium on a loaded machine), and a frame drawn to a canvas between two is
// shown at the next. A hidden page's timers run once a second: the frames due meanwhile
// are passed over.
function clock() {
  tick();
  const due = timeline.dueTime();
  const wait = due === null ? 40 : (due - nowS()) * 1000;
  setTimeout(clock, Math.min(Math.max(wait, 1), 100));
}

// ---------------------------------------------------------------- stats

function rateKbps(index, now) {
  const snaps = page.rateSnapshots;
  if (snaps.length < 2) return 0;
  const first = snaps[0];
  const last = snaps[snaps.length - 1];
  const dt = last[0] - first[0];
  return dt > 0 ? Math.round(((8 * (last[index] - first[index])) / dt / 1000) * 1000) / 1000 : 0;
}

function playingState() {
  if (page.wsState !== 'open' && !rx.header) return page.wsState === 'closed' ? 'disconnected' : 'connecting';
  const pendingId = rx.pending ? rx.pending.header.modelId : null;
  if (pendingId && page.refused.has(pendingId)) return 'model refused';
  if (pendingId) return 'fetching model';
  if (rx.ended) return 'ended';
  if (!rx.header) return 'waiting for a HEADER';
  if (!rx.everDecoded) return 'waiting for an intra packet';
  return 'playing';
}

export function stats() {
  const now = nowS();
  while (page.drawnAt.length && page.drawnAt[0] < now - FPS_WINDOW_S) page.drawnAt.shift();
  const window = Math.min(FPS_WINDOW_S, now - page.startedAt);
  const s = rx.stats;
  const round = (v, k = 2) => (v === null ? null : Math.round(v * 10 ** k) / 10 ** k);
  const r = page.renderer && page.renderer.renderer;
  return {
    state: playingState(),
    frames: page.frames,
    fps: window > 0 ? round(page.drawnAt.length / window) : 0,
    kbps: rateKbps(1, now),
    wire_kbps: rateKbps(2, now),
    audio_kbps: rateKbps(3, now),
    model_id: rx.modelId,
    model_loaded: rx.header !== null && page.models.has(rx.header.modelId),
    model_bytes_loaded: page.fetching ? page.fetching.loaded : null,
    model_bytes_total: page.fetching ? page.fetching.total : null,
    model_error: page.modelError,
    model_fetches: page.modelFetches,
    lost_packets: s.lost_packets,
    concealed_frames: page.concealed,
    latency_ms_p50: round(percentile(page.latencies, 50)),
    latency_ms_p99: round(percentile(page.latencies, 99)),
    transit_ms_p50: round(percentile(page.transit, 50)),
    transit_ms_p99: round(percentile(page.transit, 99)),
    frame_ms_p50: round(percentile(page.frameMs, 50)),
    frame_ms_p99: round(percentile(page.frameMs, 99)),
    decode_ms_p50: round(percentile(page.decodeMs, 50), 3),
    decode_ms_p99: round(percentile(page.decodeMs, 99), 3),
    renderer: page.rendererKind,
    render_error: page.renderError,
    render_errors: page.renderErrors,
    width: r ? r.width : null,
    height: r ? r.height : null,
    scale: page.scale,
    interp: page.interp,
    jitter_frames: Math.round(timeline.delay * timeline.rate),
    dropped_messages: s.dropped_messages,
    audio_messages: s.audio_messages,
    audio_bytes: s.audio_bytes,
    sound: sound.state,
    ...sound.stats,
    av_sync_ms_p50: round(percentile(page.avSync.map(Math.abs), 50)),
    av_sync_ms_p99: round(percentile(page.avSync.map(Math.abs), 99)),
    av_sync_ms_max: page.avSync.length ? round(Math.max(...page.avSync.map(Math.abs))) : null,
    malformed: s.malformed,
    text_messages: s.text_messages,
    messages: s.messages,
    wire_bytes: s.wire_bytes,
    packet_bytes: s.packet_bytes,
    packets: s.packets,
    decoded_frames: s.decoded_frames,
    undecodable_packets: s.undecodable_packets,
    stale_packets: s.stale_packets,
    guessed_reference_packets: s.guessed_reference_packets,
    internal_errors: s.internal_errors,
    sessions: s.sessions,
    session: rx.session,
    reanchored_gaps: timeline.reanchoredGaps,
    skipped_frames: page.skipped,
    absurd_frames: page.absurd,
    page_errors: page.pageErrors,
    reconnects: page.reconnects,
    websocket: page.wsState,
    last_error: rx.lastError,
    elapsed_s: round(now - page.startedAt, 3),
  };
}

function showStats() {
  const now = nowS();
  page.rateSnapshots.push([now, rx.stats.packet_bytes, rx.stats.wire_bytes, rx.stats.audio_bytes]);
  while (page.rateSnapshots.length > 2 && page.rateSnapshots[0][0] < now - RATE_WINDOW_S) page.rateSnapshots.shift();
  const s = stats();
  $('stats').textContent = JSON.stringify(s);
  $('state').textContent = s.state;
  $('bitrate').textContent = `${s.kbps.toFixed(2)} kbit/s`;
  $('wirerate').textContent = `${s.wire_kbps.toFixed(2)} kbit/s`
    + (s.audio_kbps > 0 ? ` (sound ${s.audio_kbps.toFixed(1)})` : '');
  const button = $('sound');
  button.textContent = s.sound === 'unsupported' ? 'no sound here (WebCodecs)' : `sound ${s.sound}`;
  button.disabled = s.sound === 'unsupported';
  $('fps').textContent = s.fps.toFixed(1);
  $('latency').textContent = s.latency_ms_p50 === null ? '–' : `${s.latency_ms_p50.toFixed(0)} ms (p99 ${s.latency_ms_p99.toFixed(0)})`;
  $('lost').textContent = String(s.lost_packets);
  $('concealed').textContent = String(s.concealed_frames);
  $('dropped').textContent = String(s.dropped_messages);
  $('model').textContent = s.model_id || '–';
  $('renderer').textContent = s.width ? `${s.renderer}, ${s.width}×${s.height}` : s.renderer;
  const bar = $('progress');
  if (page.fetching) {
    bar.hidden = false;
    if (page.fetching.total) {
      bar.max = page.fetching.total;
      bar.value = page.fetching.loaded;
    } else {
      bar.removeAttribute('value');
    }
    $('progress-text').textContent = `${(page.fetching.loaded / 1e6).toFixed(2)}`
      + (page.fetching.total ? ` of ${(page.fetching.total / 1e6).toFixed(2)} MB` : ' MB');
  } else {
    bar.hidden = true;
    $('progress-text').textContent = s.model_loaded ? 'loaded' : '';
  }
  const error = [s.model_error, s.render_error].filter(Boolean).join(' · ');
  $('error').textContent = error;
  $('error').hidden = !error;
}

// ---------------------------------------------------------------- controls

function setInterp(name) {
  if (!interpolators[name]) return;
  page.interp = name;
  timeline.setInterpolator(interpolators[name], SUPPORT[name] || 2);
  $('interp').value = name;
}

function setScale(value) {
  const n = Number(value);
  if (!(n >= 1 && n <= 8)) return;
  page.scale = n;
  $('scale').value = String(n);
  applyScale();
}

function start() {
  const interp = $('interp');
  for (const name of Object.keys(interpolators)) {
    const option = document.createElement('option');
    option.value = option.textContent = name;
    interp.append(option);
  }
  interp.addEventListener('change', () => setInterp(interp.value));
  $('scale').addEventListener('change', () => setScale($('scale').value));
  // The sound starts on a click (browsers let a page play only after one), or at once with
  // ?sound=1 where the browser allows it.
  $('sound').addEventListener('click', () => (sound.state === 'on' ? sound.disable() : sound.enable()));
  if (params.get('sound') === '1') sound.enable();
  setInterp(params.get('interp') || 'linear');
  setScale(params.get('scale') || 2);
  const jitter = Number(params.get('jitter'));
  if (Number.isInteger(jitter) && jitter >= 1 && jitter <= 250) page.jitterFrames = jitter;
  window.addEventListener('error', () => { page.pageErrors += 1; });
  window.addEventListener('unhandledrejection', () => { page.pageErrors += 1; });
  // For scripts: the stats, and a fresh start of the percentiles (a benchmark's steady state).
  window.facecastPage = {
    stats,
    resetMeasurements() {
      for (const ring of [page.latencies, page.transit, page.frameMs, page.decodeMs, page.avSync]) ring.length = 0;
    },
  };
  connect();
  clock();
  setInterval(showStats, STATS_MS);
  showStats();
}

start();
