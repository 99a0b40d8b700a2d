// The EgoGuide headset page: pairs with the edge, streams poses, buttons, recording state and the
// passthrough camera, and shows the workstation's guidance. See docs/headset-quest.md.
//
// window.egoguide exposes the parts (model, link, source, camera, cues) for the test harness and for
// poking at from the browser console.

import { CameraSampler } from "./camera.js";
import { EdgeLink } from "./link.js";
import { Cues, CanvasPanel, DomPanel, newModel } from "./panel.js";
import { msToNs } from "./protocol.js";
import { Buttons, chooseSource, WebXRPoseSource } from "./sources.js";
import { arAvailable, XRView } from "./xr.js";

const params = new URLSearchParams(location.search);
const IDENTITY = { position: [0, 0, 0], orientation: [0, 0, 0, 1] };
const IDLE_HZ = 10; // packets while no pose source runs: the edge learns the link, syncs the clock

const model = newModel();
const dom = new DomPanel(document);
const cues = new Cues();
let config = { hand: "right", record_button: "trigger", partial_button: "a", task_button: "b",
  camera: { rate: 30, width: 640, height: 480, quality: 0.7, label: "" } };
let source = null;
let sourceRunning = false;
let prevButtons = 0;
let prevAxis = 0;
let pendingImage = null;
let camera = null;
let xr = null;
let lastSampleAt = 0;

const wsUrl = `${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/ws`;
const link = new EdgeLink({
  url: wsUrl,
  onState: (state, detail) => {
    model.linkOk = state === "open";
    model.link = {
      idle: "not connected", unpaired: "not paired", connecting: "connecting…", handshake: "pairing…",
      open: detail, reconnecting: `reconnecting (${detail})`, refused: `refused: ${detail}`, error: detail,
    }[state] || state;
    if (state === "unpaired" && detail) model.link = `not paired: ${detail}`;
    document.body.dataset.link = state;
    document.getElementById("pairing").hidden = state === "open" || state === "reconnecting"
      || state === "connecting" && !!link.token;
    render();
  },
  onWelcome: (m) => {
    config = { ...config, ...(m.config || {}) };
    startCamera();
    startSource();
  },
  onMessage: (type, body) => handleMessage(type, body),
});

function bit(name) {
  return Buttons[String(name || "").toUpperCase()] || 0;
}

function handleMessage(type, body) {
  const now = performance.now();
  if (type === "Guidance") {
    model.values = { wrist: body.wrist_novelty, head: body.head_novelty, pose: body.pose_novelty };
    model.guidanceAt = now;
    model.recorder = body.recorder_state;
  } else if (type === "RecorderEvent") {
    model.event = { event: body.event, episode: body.episode_id, reasons: body.reasons || [], detail: body.detail,
      at: now };
    if (body.event === "rejected" || body.event === "interrupted") cues.play("reject");
    if (body.event === "accepted") cues.play("accept");
  } else if (type === "TaskList") {
    setTasks(body.tasks || [], body.current || "");
  }
  render();
}

function setTasks(tasks, current) {
  const same = tasks.length === model.tasks.length && tasks.every((t, i) => t === model.tasks[i]);
  model.tasks = tasks.slice();
  if (!model.task || !tasks.includes(model.task)) model.task = current && tasks.includes(current) ? current : tasks[0] || "";
  if (!same) {
    const sel = document.getElementById("task-select");
    sel.replaceChildren(...tasks.map((t) => Object.assign(document.createElement("option"), { value: t, textContent: t })));
  }
  document.getElementById("task-select").value = model.task;
}

function chooseTask(task) {
  if (model.recording) return; // a task belongs to the whole episode
  if (model.tasks.includes(task)) model.task = task;
  document.getElementById("task-select").value = model.task;
  render();
}

function stepTask(dir) {
  if (!model.tasks.length) return;
  const i = Math.max(0, model.tasks.indexOf(model.task));
  chooseTask(model.tasks[(i + dir + model.tasks.length) % model.tasks.length]);
}

function toggleRecording() {
  model.recording = !model.recording;
  if (model.recording) {
    model.recordingSince = performance.now();
    cues.play("start");
  } else {
    cues.play("stop");
    model.partial = false; // "partial" marks one episode's start; the next one is a full demo again
  }
  render();
}

function togglePartial() {
  if (model.recording) return; // the recorder reads it when an episode starts
  model.partial = !model.partial;
  render();
}

function onSample(s) {
  lastSampleAt = performance.now();
  const pressed = s.buttons & ~prevButtons;
  prevButtons = s.buttons;
  if (pressed & bit(config.record_button)) toggleRecording();
  if (pressed & bit(config.partial_button)) togglePartial();
  if (pressed & bit(config.task_button)) stepTask(1);
  const ax = s.axes ? s.axes[0] : 0;
  const flick = ax > 0.7 ? 1 : ax < -0.7 ? -1 : 0;
  if (flick && flick !== prevAxis) stepTask(flick);
  prevAxis = flick;
  const image = pendingImage;
  pendingImage = null;
  link.enqueue({
    t: s.t, tNs: msToNs(s.t),
    head: s.head || IDENTITY, headValid: !!s.head,
    wrist: s.wrist || IDENTITY, wristValid: !!s.wrist,
    buttons: s.buttons, trigger: s.trigger || 0,
    recording: model.recording, partial: model.partial, task: model.task,
    image,
  });
}

// While nothing tracks (the flat page before "Enter AR"), say so at a low rate: poses marked invalid.
setInterval(() => {
  if (link.isOpen() && performance.now() - lastSampleAt > 1000 / IDLE_HZ * 1.5) {
    onSample({ t: performance.now(), head: null, wrist: null, buttons: 0, trigger: 0, axes: [0, 0] });
    lastSampleAt = performance.now();
  }
}, 1000 / IDLE_HZ);

async function startSource() {
  if (sourceRunning) return;
  source = source || chooseSource(params, config);
  if (source instanceof WebXRPoseSource) return; // starts with the XR session
  sourceRunning = true;
  window.egoguide.source = source;
  await source.start(onSample);
}

function startCamera() {
  if (camera || params.get("camera") === "off") return;
  const c = config.camera || {};
  camera = new CameraSampler({ rate: c.rate, width: c.width, height: c.height, quality: c.quality, label: c.label },
    (img) => { pendingImage = img; },
    (state, error) => { model.camera = error ? `${state} (${error})` : state; render(); });
  camera.congested = () => link.congested();
  window.egoguide.camera = camera;
  camera.start();
}

async function enterAR() {
  cues.unlock();
  if (xr) { xr.end(); return; }
  const s = source instanceof WebXRPoseSource ? source : new WebXRPoseSource({ hand: config.hand });
  source = s;
  await s.start(onSample);
  const view = new XRView(new CanvasPanel(), s, () => {
    xr = null;
    s.stop();
    model.xr = false;
    document.getElementById("enter-ar").textContent = "Enter AR";
  });
  view.model = model;
  view.beforeFrame = () => { if (camera) camera.tick(); };
  try {
    await view.start();
  } catch (e) {
    model.link = `AR failed: ${e.message}`;
    render();
    return;
  }
  xr = view;
  model.xr = true;
  document.getElementById("enter-ar").textContent = "Exit AR";
}

let renderQueued = false;
function render() {
  if (renderQueued) return;
  renderQueued = true;
  requestAnimationFrame(() => { renderQueued = false; dom.render(model); });
}
setInterval(() => dom.render(model), 250); // recording clock, staleness; also where rAF is throttled

function wire() {
  const form = document.getElementById("pair-form");
  form.addEventListener("submit", (ev) => {
    ev.preventDefault();
    cues.unlock();
    link.pair(document.getElementById("pair-code").value);
  });
  document.getElementById("rec-button").addEventListener("click", () => { cues.unlock(); toggleRecording(); });
  document.getElementById("partial-button").addEventListener("click", () => togglePartial());
  document.getElementById("task-select").addEventListener("change", (ev) => chooseTask(ev.target.value));
  document.getElementById("unpair").addEventListener("click", () => link.forget());
  const ar = document.getElementById("enter-ar");
  ar.addEventListener("click", () => enterAR());
  arAvailable().then((ok) => {
    ar.disabled = !ok;
    ar.title = ok ? "" : "immersive AR is not available here (needs a Quest browser over https)";
  });
  if (!window.isSecureContext) {
    document.getElementById("insecure").hidden = false;
  }
}

window.egoguide = { model, link, cues, config: () => config, source: null, camera: null, toggleRecording,
  togglePartial, chooseTask };
wire();
render();
link.start();
