// The equivalence test's page: plays the test strip beside the degraded reference and
// stores each "match" as it is pressed. The participant id lives in localStorage (and
// ?p=ID in the address), so a reload or a reopened tab resumes at the next trial.
"use strict";

const KEY = "facecast-perceptual-participant";
let participant = null;
let trial = null;          // the trial being shown
let strips = null;         // {test: Image, ladder: [Image]}
let started = 0, moves = 0, busy = false;

const $ = (id) => document.getElementById(id);

async function api(path, body) {
  const options = body === undefined ? {} :
    {method: "POST", headers: {"Content-Type": "application/json"}, body: JSON.stringify(body)};
  const reply = await fetch(path, options);
  const data = await reply.json();
  if (!reply.ok) throw new Error(data.error || reply.statusText);
  return data;
}

function loadImage(entry) {
  const img = new Image();
  img.src = "/media/" + entry.file;
  return img;
}

// The slider runs from "spoil more" (left, value 0) to "spoil less" (right, value max):
// level = 1 - value / max, as the paper's slider ("maximum (left)").
function levelIndex() {
  const max = Number($("slider").max);
  return max - Number($("slider").value);
}

function show(state) {
  $("intro").hidden = true;
  if (state.done) {
    $("test").hidden = true;
    $("done").hidden = false;
    document.body.dataset.state = "done";
    return;
  }
  trial = state.trial;
  $("test").hidden = false;
  $("trial-number").textContent = state.answered + 1;
  $("trial-total").textContent = state.total;
  const steps = trial.reference.length - 1;
  $("slider").max = steps;
  $("slider").value = steps - Math.round(trial.start_level * steps);
  strips = {test: loadImage(trial.test), ladder: trial.reference.map(loadImage)};
  // Mark the page once every strip of this trial has arrived (scripted checks wait on it).
  const position = trial.position;
  Promise.all([strips.test, ...strips.ladder].map((img) => img.decode()))
    .then(() => { if (trial && trial.position === position) document.body.dataset.loaded = position; })
    .catch(() => { document.body.dataset.loaded = "failed"; });
  for (const id of ["test-movie", "reference-movie"]) {
    $(id).width = trial.test.w;
    $(id).height = trial.test.h;
  }
  started = performance.now();
  moves = 0;
  document.body.dataset.state = "trial";
  document.body.dataset.position = trial.position;
  document.body.dataset.answered = state.answered;
}

function drawFrame(canvas, img, entry, k) {
  if (!img || !img.complete || img.naturalWidth === 0) return;
  const ctx = canvas.getContext("2d");
  const col = k % entry.cols, row = Math.floor(k / entry.cols);
  ctx.drawImage(img, col * entry.w, row * entry.h, entry.w, entry.h, 0, 0, entry.w, entry.h);
}

function tick(now) {
  if (trial && strips) {
    const n = Math.min(trial.test.n, trial.reference[0].n);
    const k = Math.floor(((now - started) / 1000) * trial.fps) % n;
    drawFrame($("test-movie"), strips.test, trial.test, k);
    const i = levelIndex();
    drawFrame($("reference-movie"), strips.ladder[i], trial.reference[i], k);
  }
  requestAnimationFrame(tick);
}

async function resume(id) {
  const state = await api(`/api/participants/${id}/next`);
  participant = id;
  localStorage.setItem(KEY, id);
  history.replaceState(null, "", "?p=" + id);
  show(state);
}

async function start() {
  if (busy) return;
  busy = true;
  try {
    const made = await api("/api/participants", {name: $("name").value});
    await resume(made.id);
  } catch (err) {
    alert("Could not start: " + err.message);
  } finally {
    busy = false;
  }
}

async function match() {
  if (busy || !trial) return;
  busy = true;
  $("match").disabled = true;
  const steps = Number($("slider").max);
  try {
    const state = await api(`/api/participants/${participant}/answers`, {
      position: trial.position, level: levelIndex() / steps,
      seconds: (performance.now() - started) / 1000, moves: moves});
    $("status").textContent = "";
    show(state);
  } catch (err) {
    $("status").textContent = "Not saved (" + err.message + "); press Match again.";
  } finally {
    busy = false;
    $("match").disabled = false;
  }
}

async function init() {
  $("start").addEventListener("click", start);
  $("match").addEventListener("click", match);
  $("slider").addEventListener("input", () => { moves += 1; });
  try {
    const study = await api("/api/study");
    $("intro-total").textContent = study.total;
  } catch (err) { /* the intro keeps its default text */ }
  const fromUrl = new URLSearchParams(location.search).get("p");
  const known = fromUrl || localStorage.getItem(KEY);
  if (known) {
    try {
      await resume(known);
    } catch (err) {
      localStorage.removeItem(KEY);       // a participant of another database
      document.body.dataset.state = "intro";
    }
  } else {
    document.body.dataset.state = "intro";
  }
  requestAnimationFrame(tick);
}

init();
