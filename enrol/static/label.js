// The labelling page: one frame at a time, its 68 points dragged into place.
// Points are image pixels with the centre of the top-left pixel at (0, 0); on the canvas a
// pixel centre p is drawn at (p + 0.5) * zoom + offset (CSS pixels).
"use strict";

const UNDO_LEVELS = 200;          // snapshots kept per frame
const HIT_RADIUS = 9;             // CSS pixels from a point that grab it
const POLL_MS = 400;              // while a prediction is pending
const SAVE_DELAY_MS = 250;        // a draft is saved this long after the last change
const COLOURS = {jaw: "#f0c040", brow: "#e07050", nose: "#60c0f0", eye: "#60e080", lips: "#f070c0"};

const canvas = document.getElementById("view");
const ctx = canvas.getContext("2d");
const S = {
  session: null, frame: null, points: null, image: null, groups: [],
  undo: [], redo: [], edited: false, zoom: 1, ox: 0, oy: 0,
  drag: null, hover: -1, selected: -1, saveTimer: null, pollTimer: null, saving: 0,
  loadId: 0,
};

function setBody(key, value) { document.body.dataset[key] = String(value); }

async function api(method, path, body) {
  const options = {method, cache: "no-store", headers: {}};
  if (body !== undefined) {
    options.body = JSON.stringify(body);
    options.headers["Content-Type"] = "application/json";
  }
  const reply = await fetch(path, options);
  const data = await reply.json();
  if (!reply.ok) throw new Error(data.error || reply.statusText);
  return data;
}

function colourOf(i) {
  for (const g of S.groups) if (i >= g.first && i <= g.last) return COLOURS[g.kind] || "#fff";
  return "#fff";
}

function groupOf(i) {
  for (const g of S.groups) if (i >= g.first && i <= g.last) return g.name;
  return "";
}

// ------------------------------------------------------------------ view

function resize() {
  const r = canvas.getBoundingClientRect();
  const dpr = window.devicePixelRatio || 1;
  canvas.width = Math.max(1, Math.round(r.width * dpr));
  canvas.height = Math.max(1, Math.round(r.height * dpr));
  draw();
}

function fitView() {
  if (!S.frame) return;
  const r = canvas.getBoundingClientRect();
  S.zoom = Math.min(r.width / S.frame.width, r.height / S.frame.height);
  S.ox = (r.width - S.frame.width * S.zoom) / 2;
  S.oy = (r.height - S.frame.height * S.zoom) / 2;
  draw();
}

function zoomAbout(factor, cx, cy) {
  if (!S.frame) return;
  const r = canvas.getBoundingClientRect();
  const fit = Math.min(r.width / S.frame.width, r.height / S.frame.height);
  const zoom = Math.min(Math.max(S.zoom * factor, fit * 0.25), fit * 16);
  // keep the image point under (cx, cy) where it is
  S.ox = cx - (cx - S.ox) * zoom / S.zoom;
  S.oy = cy - (cy - S.oy) * zoom / S.zoom;
  S.zoom = zoom;
  draw();
}

function toScreen(p) { return [(p[0] + 0.5) * S.zoom + S.ox, (p[1] + 0.5) * S.zoom + S.oy]; }
function toImage(x, y) { return [(x - S.ox) / S.zoom - 0.5, (y - S.oy) / S.zoom - 0.5]; }

function draw() {
  const dpr = window.devicePixelRatio || 1;
  ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  ctx.clearRect(0, 0, canvas.width, canvas.height);
  if (!S.frame || !S.image) return;
  ctx.imageSmoothingEnabled = S.zoom < 4;
  ctx.drawImage(S.image, S.ox, S.oy, S.frame.width * S.zoom, S.frame.height * S.zoom);
  const pts = S.points.map(toScreen);
  ctx.lineWidth = 1;
  for (const g of S.groups) {
    ctx.strokeStyle = COLOURS[g.kind] || "#fff";
    ctx.globalAlpha = 0.7;
    ctx.beginPath();
    ctx.moveTo(pts[g.first][0], pts[g.first][1]);
    for (let i = g.first + 1; i <= g.last; i++) ctx.lineTo(pts[i][0], pts[i][1]);
    if (g.closed) ctx.closePath();
    ctx.stroke();
  }
  ctx.globalAlpha = 1;
  pts.forEach(([x, y], i) => {
    const big = i === S.hover || i === S.selected;
    ctx.beginPath();
    ctx.arc(x, y, big ? 4.5 : 3, 0, 2 * Math.PI);
    ctx.fillStyle = colourOf(i);
    ctx.fill();
    if (big) { ctx.strokeStyle = "#fff"; ctx.lineWidth = 1.5; ctx.stroke(); }
  });
}

// ------------------------------------------------------------------ frames

function describeState() {
  const f = S.frame;
  const info = document.getElementById("frame-info");
  info.textContent = `frame ${f.position} of ${S.session.frames.length}: ${f.clip}, frame ${f.frame}` +
    (f.face_found ? "" : " (no face found: the points are a guess)");
  const st = document.getElementById("frame-state");
  const source = {saved: "saved points", predicted: `predicted by a model of ${f.model_frames} frames`,
                  template: "the template in the face box"}[f.source] || f.source;
  const state = S.edited && f.state === "todo" ? "draft" : f.state;
  st.textContent = `${state}; ${S.edited ? "moved by you" : source}` +
    (f.pending && !S.edited ? "; a prediction is coming…" : "");
  st.className = state;
  setBody("frame", f.id);
  setBody("state", state);
  setBody("source", S.edited ? "edited" : f.source);
  setBody("pending", f.pending && !S.edited ? 1 : 0);
  setBody("modelFrames", f.model_frames === null ? "" : f.model_frames);
}

function describeProgress(counts) {
  S.session.counts = counts;
  document.getElementById("progress").textContent =
    `${counts.done} done, ${counts.skip} skipped, ${counts.draft} begun, of ${counts.total} frames ` +
    `(aim: ${S.session.suggested}; predictions from ${S.session.k} done)`;
  setBody("done", counts.done);
}

async function refreshSession() {
  S.session = await api("GET", "/api/session");
  S.groups = S.session.groups;
  describeProgress(S.session.counts);
  const m = S.session.model;
  document.getElementById("model-status").textContent = m.error ? `model: ${m.error}` :
    m.model_frames ? `model of ${m.model_frames} frames` + (m.building ? " (rebuilding…)" : "") :
    m.building ? "building the first model…" : `the model starts after ${m.k} frames are done`;
}

function loadImage(src) {
  return new Promise((resolve, reject) => {
    const img = new Image();
    img.onload = () => resolve(img);
    img.onerror = () => reject(new Error(`cannot load ${src}`));
    img.src = src;
  });
}

async function show(id) {
  const loadId = ++S.loadId;
  await flushSave();
  clearTimeout(S.pollTimer);
  setBody("ready", 0);
  const [frame, image] = await Promise.all([api("GET", `/api/frames/${id}`),
                                            loadImage(`/api/frames/${id}/image`)]);
  if (loadId !== S.loadId) return;            // another frame was asked for meanwhile
  S.frame = frame; S.image = image; S.points = frame.points.map(p => p.slice());
  S.undo = []; S.redo = []; S.edited = false; S.selected = -1; S.hover = -1;
  fitView();
  describeState();
  api("POST", "/api/current", {id}).catch(report);
  setBody("ready", 1);
  if (frame.pending) S.pollTimer = setTimeout(poll, POLL_MS);
}

async function poll() {
  const id = S.frame.id;
  let frame;
  try { frame = await api("GET", `/api/frames/${id}`); } catch (e) { report(e); return; }
  if (!S.frame || S.frame.id !== id) return;
  const newer = frame.source === "predicted" &&
    (S.frame.source !== "predicted" || frame.model_frames !== S.frame.model_frames ||
     JSON.stringify(frame.points) !== JSON.stringify(S.frame.points));
  if (!S.edited && newer) {
    pushUndo();
    S.points = frame.points.map(p => p.slice());
    draw();
  }
  S.frame = frame;
  describeState();
  if (frame.pending && !S.edited) S.pollTimer = setTimeout(poll, POLL_MS);
  else refreshSession().catch(report);
}

function report(e) { document.getElementById("point-name").textContent = `error: ${e.message}`; }

// ------------------------------------------------------------------ changes and saving

function pushUndo() {
  S.undo.push(S.points.map(p => p.slice()));
  if (S.undo.length > UNDO_LEVELS) S.undo.shift();
  S.redo = [];
}

function changed() {
  S.edited = true;
  describeState();
  clearTimeout(S.saveTimer);
  S.saveTimer = setTimeout(() => { S.saveTimer = null; save(draftState()); }, SAVE_DELAY_MS);
  setBody("dirty", 1);
}

function draftState() { return S.frame.state === "done" ? "done" : "draft"; }

async function save(state) {
  const id = S.frame.id;
  const body = {state, points: S.points};
  S.saving++; setBody("saving", S.saving);
  try {
    const reply = await api("POST", `/api/frames/${id}`, body);
    if (S.frame && S.frame.id === id) {
      S.frame.state = reply.frame.state;
      S.frame.source = reply.frame.source;
      describeState();
    }
    describeProgress(reply.counts);
    return reply;
  } finally {
    S.saving--; setBody("saving", S.saving);
    if (!S.saveTimer) setBody("dirty", 0);
  }
}

async function flushSave() {
  if (S.saveTimer) {
    clearTimeout(S.saveTimer); S.saveTimer = null;
    await save(draftState());
  }
}

async function finish(state) {
  if (!S.frame) return;
  clearTimeout(S.saveTimer); S.saveTimer = null;
  const reply = await save(state);
  await refreshSession();
  if (reply.next === null) {
    document.getElementById("point-name").textContent = "every frame is done or skipped";
    return;
  }
  await show(reply.next);
}

function step(delta) {
  const order = S.session.frames.map(f => f.id);
  const k = order.indexOf(S.frame.id);
  const next = order[(k + delta + order.length) % order.length];
  return show(next);
}

function undo() {
  if (!S.undo.length) return;
  S.redo.push(S.points.map(p => p.slice()));
  S.points = S.undo.pop();
  draw(); changed();
}

function redo() {
  if (!S.redo.length) return;
  S.undo.push(S.points.map(p => p.slice()));
  S.points = S.redo.pop();
  draw(); changed();
}

function resetPoints() {
  pushUndo();
  const from = S.frame.source === "saved" ? S.frame.template : S.frame.points;
  S.points = from.map(p => p.slice());
  draw(); changed();
}

function clampPoint(p) {
  const w = S.frame.width, h = S.frame.height;
  return [Math.min(Math.max(p[0], -0.45 * w), 1.45 * w), Math.min(Math.max(p[1], -0.45 * h), 1.45 * h)];
}

// ------------------------------------------------------------------ pointer

function local(e) {
  const r = canvas.getBoundingClientRect();
  return [e.clientX - r.left, e.clientY - r.top];
}

function hit(x, y) {
  let best = -1, bestD = HIT_RADIUS * HIT_RADIUS;
  S.points.forEach((p, i) => {
    const [sx, sy] = toScreen(p);
    const d = (sx - x) ** 2 + (sy - y) ** 2;
    if (d < bestD) { best = i; bestD = d; }       // strict: the lowest index wins a tie
  });
  return best;
}

canvas.addEventListener("pointerdown", e => {
  if (!S.frame || e.button !== 0) return;
  const [x, y] = local(e);
  const i = hit(x, y);
  canvas.setPointerCapture(e.pointerId);
  if (i >= 0) {
    S.selected = i;
    S.drag = {kind: "point", i, x, y, from: S.points[i].slice(), before: S.points.map(p => p.slice()), moved: false};
  } else {
    S.drag = {kind: "pan", x, y, ox: S.ox, oy: S.oy};
  }
  draw();
});

canvas.addEventListener("pointermove", e => {
  const [x, y] = local(e);
  if (!S.drag) {
    const i = S.frame ? hit(x, y) : -1;
    if (i !== S.hover) {
      S.hover = i; draw();
      document.getElementById("point-name").textContent =
        i >= 0 ? `point ${i + 1} (${groupOf(i)})` : "";
    }
    return;
  }
  if (S.drag.kind === "point") {
    S.points[S.drag.i] = clampPoint([S.drag.from[0] + (x - S.drag.x) / S.zoom,
                                     S.drag.from[1] + (y - S.drag.y) / S.zoom]);
    S.drag.moved = true;
  } else {
    S.ox = S.drag.ox + x - S.drag.x; S.oy = S.drag.oy + y - S.drag.y;
  }
  draw();
});

function endDrag(e) {
  if (!S.drag) return;
  const d = S.drag;
  S.drag = null;
  if (d.kind === "point" && d.moved) {
    const [x, y] = local(e);
    S.points[d.i] = clampPoint([d.from[0] + (x - d.x) / S.zoom, d.from[1] + (y - d.y) / S.zoom]);
    S.undo.push(d.before);
    if (S.undo.length > UNDO_LEVELS) S.undo.shift();
    S.redo = [];
    changed();
  }
  draw();
}
canvas.addEventListener("pointerup", endDrag);
canvas.addEventListener("pointercancel", endDrag);

canvas.addEventListener("wheel", e => {
  e.preventDefault();
  const [x, y] = local(e);
  zoomAbout(Math.exp(-e.deltaY * 0.0015), x, y);
}, {passive: false});

function zoomCentre(factor) {
  const r = canvas.getBoundingClientRect();
  zoomAbout(factor, r.width / 2, r.height / 2);
}

function nudge(dx, dy) {
  if (S.selected < 0) return;
  pushUndo();
  const p = S.points[S.selected];
  S.points[S.selected] = clampPoint([p[0] + dx, p[1] + dy]);
  draw(); changed();
}

// ------------------------------------------------------------------ keys and buttons

const run = f => () => Promise.resolve(f()).catch(report);

document.addEventListener("keydown", e => {
  if (!S.frame || e.target.tagName === "INPUT") return;
  const k = e.key, ctrl = e.ctrlKey || e.metaKey;
  const fine = e.shiftKey ? 2 : 0.25;
  let handled = true;
  if (ctrl && (k === "z" || k === "Z")) e.shiftKey ? redo() : undo();
  else if (ctrl && (k === "y" || k === "Y")) redo();
  else if (ctrl) handled = false;
  else if (k === "d") run(() => finish("done"))();
  else if (k === "s") run(() => finish("skip"))();
  else if (k === "n") run(() => step(1))();
  else if (k === "p") run(() => step(-1))();
  else if (k === "+" || k === "=") zoomCentre(1.25);
  else if (k === "-" || k === "_") zoomCentre(0.8);
  else if (k === "0") fitView();
  else if (k === "r") resetPoints();
  else if (k === "]") { S.selected = (S.selected + 1) % 68; draw(); }
  else if (k === "[") { S.selected = (S.selected + 67) % 68; draw(); }
  else if (k === "ArrowLeft") nudge(-fine, 0);
  else if (k === "ArrowRight") nudge(fine, 0);
  else if (k === "ArrowUp") nudge(0, -fine);
  else if (k === "ArrowDown") nudge(0, fine);
  else handled = false;
  if (handled) e.preventDefault();
});

document.getElementById("done").onclick = run(() => finish("done"));
document.getElementById("skip").onclick = run(() => finish("skip"));
document.getElementById("next").onclick = run(() => step(1));
document.getElementById("prev").onclick = run(() => step(-1));
document.getElementById("undo").onclick = undo;
document.getElementById("reset").onclick = resetPoints;
document.getElementById("zoom-in").onclick = () => zoomCentre(1.25);
document.getElementById("zoom-out").onclick = () => zoomCentre(0.8);
document.getElementById("zoom-fit").onclick = fitView;
window.addEventListener("resize", resize);
window.addEventListener("beforeunload", () => { if (S.saveTimer) save(draftState()); });

// For scripted use (the browser test): where a point is on the page, and the points.
window.facecastLabel = {
  screenOf(i) {
    const r = canvas.getBoundingClientRect();
    const [x, y] = toScreen(S.points[i]);
    return {x: r.left + x, y: r.top + y};
  },
  points() { return S.points.map(p => p.slice()); },
  frame() { return S.frame; },
  zoom() { return S.zoom; },
};

(async () => {
  try {
    resize();
    await refreshSession();
    await show(S.session.current);
  } catch (e) { report(e); }
})();
