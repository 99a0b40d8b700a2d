// The guidance panel: the three novelty values (wrist view, egocentric view, wrist pose; 0-100,
// higher = this start adds more to the dataset), the recorder's state and the chosen task. One model,
// two renderers: DOM (the flat page, and what tests read) and a 2D canvas that xr.js shows as a quad
// in front of the demonstrator. Plus the audible cues.

export const GUIDANCE_STALE_MS = 2000;

export function newModel() {
  return {
    link: "not paired", // what the connection is doing, in words
    linkOk: false,
    camera: "off",
    values: { wrist: null, head: null, pose: null },
    guidanceAt: 0, // performance.now() of the last Guidance
    recorder: "idle", // the workstation's recorder state (Guidance.recorder_state)
    event: null, // last RecorderEvent: {event, episode, reasons, detail, at}
    recording: false, // the page's own toggle (what it sends)
    recordingSince: 0,
    partial: false,
    task: "",
    tasks: [],
    xr: false,
  };
}

function fmt(v) {
  return v === null || v === undefined ? "–" : String(Math.round(v));
}

// colour of a novelty value: low (already covered) grey-red, high (new) green
function colour(v) {
  if (v === null || v === undefined) return "#777";
  if (v >= 66) return "#2ecc71";
  if (v >= 33) return "#f1c40f";
  return "#e74c3c";
}

/** What the recorder line says: {text, tone} with tone one of rec, ok, bad, idle. */
export function recorderLine(m, now = performance.now()) {
  if (m.recording) {
    const s = Math.max(0, Math.floor((now - m.recordingSince) / 1000));
    const clock = `${Math.floor(s / 60)}:${String(s % 60).padStart(2, "0")}`;
    return { text: `● REC ${clock}${m.partial ? " · partial" : ""}`, tone: "rec" };
  }
  const e = m.event;
  if (e && now - e.at < 15000) {
    if (e.event === "accepted") return { text: `✓ accepted ${e.episode}`, tone: "ok" };
    if (e.event === "rejected") {
      return { text: `✗ rejected: ${(e.reasons && e.reasons.length ? e.reasons.join("; ") : e.detail) || "?"}`,
        tone: "bad" };
    }
    if (e.event === "interrupted") return { text: `✗ interrupted ${e.detail || ""}`.trim(), tone: "bad" };
    if (e.event === "stopped") return { text: "■ stopped · checking…", tone: "idle" };
  }
  return { text: m.partial ? "ready · next demo is partial" : "ready", tone: "idle" };
}

export class DomPanel {
  constructor(root) {
    this.root = root;
    this.el = (id) => root.querySelector(`#${id}`);
  }

  render(m, now = performance.now()) {
    const stale = now - m.guidanceAt > GUIDANCE_STALE_MS;
    for (const [k, id] of [["wrist", "wrist-value"], ["head", "head-value"], ["pose", "pose-value"]]) {
      const el = this.el(id);
      const v = stale ? null : m.values[k];
      el.textContent = fmt(v);
      el.style.color = colour(v);
      el.dataset.value = v === null || v === undefined ? "" : String(v);
    }
    this.el("guidance").classList.toggle("stale", stale);
    const line = recorderLine(m, now);
    const rs = this.el("recorder-state");
    rs.textContent = line.text;
    rs.dataset.tone = line.tone;
    this.el("recorder-remote").textContent = `recorder: ${m.recorder}`;
    this.el("task-name").textContent = m.task || "(no task)";
    const ls = this.el("link-state");
    ls.textContent = m.link;
    ls.dataset.ok = m.linkOk ? "1" : "0";
    this.el("camera-state").textContent = `camera: ${m.camera}`;
  }
}

/** The same panel drawn into a canvas (the XR quad's texture). Returns true if it changed. */
export class CanvasPanel {
  constructor(width = 1024, height = 512) {
    this.canvas = typeof OffscreenCanvas === "function" ? new OffscreenCanvas(width, height)
      : Object.assign(document.createElement("canvas"), { width, height });
    this.ctx = this.canvas.getContext("2d");
    this.last = "";
  }

  render(m, now = performance.now()) {
    const stale = now - m.guidanceAt > GUIDANCE_STALE_MS;
    const line = recorderLine(m, now);
    const vals = ["wrist", "head", "pose"].map((k) => (stale ? null : m.values[k]));
    const key = JSON.stringify([vals.map(fmt), line.text, m.task, m.link, m.linkOk]);
    if (key === this.last) return false;
    this.last = key;
    const c = this.ctx;
    const W = this.canvas.width;
    const H = this.canvas.height;
    c.clearRect(0, 0, W, H);
    c.fillStyle = "rgba(10, 12, 16, 0.78)";
    roundRect(c, 0, 0, W, H, 36);
    c.fill();
    const labels = ["WRIST", "EGO", "POSE"];
    c.textAlign = "center";
    for (let i = 0; i < 3; i++) {
      const x = W * (i + 0.5) / 3;
      c.fillStyle = "#bbb";
      c.font = "bold 44px system-ui, sans-serif";
      c.fillText(labels[i], x, 70);
      c.fillStyle = colour(vals[i]);
      c.font = "bold 170px system-ui, sans-serif";
      c.fillText(fmt(vals[i]), x, 240);
    }
    const tone = { rec: "#ff4d4d", ok: "#2ecc71", bad: "#ff7f50", idle: "#ddd" }[line.tone];
    c.fillStyle = tone;
    c.font = "bold 64px system-ui, sans-serif";
    c.fillText(fit(c, line.text, W - 60), W / 2, 350);
    c.fillStyle = "#aaa";
    c.font = "40px system-ui, sans-serif";
    c.fillText(fit(c, `task: ${m.task || "–"}`, W - 60), W / 2, 425);
    c.fillStyle = m.linkOk ? "#6c6" : "#f66";
    c.font = "32px system-ui, sans-serif";
    c.fillText(fit(c, m.link, W - 60), W / 2, 485);
    return true;
  }
}

function roundRect(c, x, y, w, h, r) {
  c.beginPath();
  c.moveTo(x + r, y);
  c.arcTo(x + w, y, x + w, y + h, r);
  c.arcTo(x + w, y + h, x, y + h, r);
  c.arcTo(x, y + h, x, y, r);
  c.arcTo(x, y, x + w, y, r);
  c.closePath();
}

function fit(c, text, width) {
  if (c.measureText(text).width <= width) return text;
  let t = text;
  while (t.length > 1 && c.measureText(`${t}…`).width > width) t = t.slice(0, -1);
  return `${t}…`;
}

/** Beeps through WebAudio: start (rising), stop (falling), reject (low buzz), accept (chime). */
export class Cues {
  constructor() {
    this.ctx = null;
    this.log = []; // what was played, for the harness
  }

  unlock() {
    // browsers start audio only from a user gesture: called from the pair / enter-AR / record buttons
    try {
      if (!this.ctx) this.ctx = new AudioContext();
      if (this.ctx.state === "suspended") this.ctx.resume();
    } catch (e) {
      this.ctx = null;
    }
  }

  tone(freq, start, dur, type = "sine", gain = 0.25) {
    const c = this.ctx;
    const o = c.createOscillator();
    const g = c.createGain();
    o.type = type;
    o.frequency.value = freq;
    g.gain.setValueAtTime(0, c.currentTime + start);
    g.gain.linearRampToValueAtTime(gain, c.currentTime + start + 0.01);
    g.gain.linearRampToValueAtTime(0, c.currentTime + start + dur);
    o.connect(g).connect(c.destination);
    o.start(c.currentTime + start);
    o.stop(c.currentTime + start + dur + 0.02);
  }

  play(kind) {
    this.log.push(kind);
    if (this.log.length > 50) this.log.shift();
    if (!this.ctx) return;
    if (kind === "start") { this.tone(660, 0, 0.12); this.tone(990, 0.14, 0.16); }
    if (kind === "stop") { this.tone(990, 0, 0.12); this.tone(660, 0.14, 0.16); }
    if (kind === "reject") { this.tone(180, 0, 0.45, "square", 0.2); }
    if (kind === "accept") { this.tone(880, 0, 0.1); this.tone(1320, 0.1, 0.2); }
  }
}
