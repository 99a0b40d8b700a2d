// EgoGuide dashboard: renders the daemon's live snapshot (server-sent events from /api/events).
// Everything that came over the network is inserted with textContent, never as HTML.
"use strict";

(function () {
  const params = new URLSearchParams(location.search);
  const token = params.get("token");
  // The server sets a cookie after a valid ?token=, but keep the token on our own requests too, for
  // browsers that refuse cookies.
  function api(path) {
    return token ? path + (path.includes("?") ? "&" : "?") + "token=" + encodeURIComponent(token) : path;
  }

  const rigsEl = document.getElementById("rigs");
  const noRigs = document.getElementById("no-rigs");
  const tpl = document.getElementById("rig-template");
  const cards = new Map(); // rig -> {el, parts, lastIndex, imgBusy}
  let episodesVersion = -1, statsVersion = -1, lastMessage = 0, statsTimer = 0;

  function el(tag, text, attrs) {
    const e = document.createElement(tag);
    if (text !== undefined && text !== null) e.textContent = String(text);
    if (attrs) for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
    return e;
  }
  function fmt(x, digits, unit) {
    if (x === null || x === undefined) return "–";
    return Number(x).toFixed(digits) + (unit || "");
  }
  function ago(s) {
    if (s === null || s === undefined) return "";
    return s < 1.5 ? "live" : s < 90 ? Math.round(s) + " s ago" : Math.round(s / 60) + " min ago";
  }
  function hhmmss(t) {
    const d = new Date(t * 1000);
    return d.toLocaleTimeString([], { hour12: false });
  }

  // -- sparklines -------------------------------------------------------------------------------
  function spark(canvas, points, lo, hi, color, windowS) {
    const dpr = window.devicePixelRatio || 1;
    const w = canvas.clientWidth || canvas.width, h = canvas.clientHeight || canvas.height;
    if (canvas.width !== Math.round(w * dpr) || canvas.height !== Math.round(h * dpr)) {
      canvas.width = Math.round(w * dpr);
      canvas.height = Math.round(h * dpr);
    }
    const g = canvas.getContext("2d");
    g.setTransform(dpr, 0, 0, dpr, 0, 0);
    g.clearRect(0, 0, w, h);
    g.strokeStyle = "rgba(128,128,128,.25)";
    g.lineWidth = 1;
    g.beginPath(); g.moveTo(0, h - 0.5); g.lineTo(w, h - 0.5); g.stroke();
    const pts = points.filter(p => p[1] !== null && p[1] !== undefined);
    if (pts.length < 1) return;
    if (hi === null) {
      hi = Math.max(1e-6, ...pts.map(p => Math.abs(p[1])));
      lo = Math.min(0, ...pts.map(p => p[1]));
    }
    const x = t => w * (1 + t / windowS);
    const y = v => h - 2 - (h - 4) * (Math.min(hi, Math.max(lo, v)) - lo) / (hi - lo || 1);
    g.strokeStyle = color;
    g.lineWidth = 1.6;
    g.beginPath();
    pts.forEach((p, i) => (i ? g.lineTo(x(p[0]), y(p[1])) : g.moveTo(x(p[0]), y(p[1]))));
    g.stroke();
    const last = pts[pts.length - 1];
    g.fillStyle = color;
    g.beginPath(); g.arc(x(last[0]), y(last[1]), 2.2, 0, 2 * Math.PI); g.fill();
  }

  // -- rig cards --------------------------------------------------------------------------------
  function card(rig) {
    let c = cards.get(rig);
    if (c) return c;
    const node = tpl.content.firstElementChild.cloneNode(true);
    node.dataset.rig = rig;
    const q = s => node.querySelector(s);
    c = {
      el: node, lastIndex: -1, imgBusy: { wrist: false, head: false },
      name: q(".rig-name"), state: q(".rec-state"), episode: q(".rig-episode"),
      img: { wrist: q(".img-wrist"), head: q(".img-head") }, cap: { wrist: q(".cap-wrist"), head: q(".cap-head") },
      nov: {}, novStatus: q(".nov-status"), missing: q(".missing"), devices: q(".devices tbody"),
      f: { pair: q(".f-pair"), offset: q(".f-offset"), ws: q(".f-wsclock"), latency: q(".f-latency"),
           gripper: q(".f-gripper"), frames: q(".f-frames") },
      syncSpark: q(".sync-spark"), syncRange: q(".sync-range"),
    };
    for (const n of node.querySelectorAll(".nov")) {
      c.nov[n.dataset.k] = { value: n.querySelector(".nov-value"), canvas: n.querySelector("canvas") };
    }
    c.name.textContent = rig;
    rigsEl.appendChild(node);
    cards.set(rig, c);
    return c;
  }

  function loadImage(c, rig, view, index) {
    if (c.imgBusy[view]) return;
    c.imgBusy[view] = true;
    const img = c.img[view];
    const done = () => { c.imgBusy[view] = false; };
    img.onload = done;
    img.onerror = done;
    img.src = api("api/image/" + encodeURIComponent(rig) + "/" + view + "?i=" + index);
  }

  function level(v) { return v === null || v === undefined ? "" : v >= 66 ? "high" : v >= 33 ? "mid" : "low"; }

  function renderRig(r, windowS) {
    const c = card(r.rig);
    const st = r.recorder.state;
    c.state.textContent = st;
    c.state.dataset.state = st;
    const f = r.frame;
    let ep = r.recorder.episode || "";
    if (f && f.task) ep += (ep ? " · " : "") + f.task;
    if (f && f.partial) ep += " · partial";
    if (r.recorder.frames !== null && r.recorder.frames !== undefined && st === "recording") ep += " · " + r.recorder.frames + " frames";
    c.episode.textContent = ep;
    if (f) {
      if (f.index !== c.lastIndex) {
        c.lastIndex = f.index;
        if (f.wrist_image) loadImage(c, r.rig, "wrist", f.index);
        if (f.head_image) loadImage(c, r.rig, "head", f.index);
      }
      c.cap.wrist.textContent = f.wrist_image ? "#" + f.index + " · " + ago(f.age_s) : "missing";
      c.cap.head.textContent = f.head_image ? ago(f.age_s) : "missing";
      c.f.pair.textContent = fmt(f.pairing_error_ms, 1, " ms");
      if (f.pairing_error_ms !== null && Math.abs(f.pairing_error_ms) > 20) c.f.pair.dataset.bad = ""; else delete c.f.pair.dataset.bad;
      c.f.offset.textContent = fmt(f.clock_offset_ms, 1, " ms") + (f.clock_uncertainty_ms ? " ± " + fmt(f.clock_uncertainty_ms, 1) : "");
      c.f.gripper.textContent = fmt(f.gripper_mm, 1, " mm");
      c.missing.replaceChildren(...f.missing.map(m => el("span", m.replace(/_/g, " "))));
    }
    const w = r.workstation_clock;
    if (w) {
      c.f.ws.textContent = w.synced ? fmt(w.offset_ms, 1, " ms") + " ± " + fmt(w.uncertainty_ms, 1) : "not synced";
      c.f.latency.textContent = fmt(w.latency_ms, 1, " ms");
    }
    c.f.frames.textContent = r.frames_received + (r.last_seen_s !== null && r.last_seen_s > 2 ? " (silent " + ago(r.last_seen_s) + ")" : "");
    const n = r.novelty;
    const colors = { wrist: "#58a6ff", head: "#bc8cff", pose: "#3fb950" };
    ["wrist", "head", "pose"].forEach((k, i) => {
      const v = n[k];
      c.nov[k].value.textContent = v === null || v === undefined ? "–" : Math.round(v);
      c.nov[k].value.dataset.level = level(v);
      spark(c.nov[k].canvas, n.history.map(h => [h[0], h[i + 1]]), 0, 100, colors[k], windowS);
    });
    c.novStatus.textContent = n.age_s === null ? "no guidance yet" :
      (n.status ? n.status + " · " : "") + "updated " + ago(n.age_s) + (n.latency_ms !== null ? " · latency " + fmt(n.latency_ms, 0, " ms") : "");
    const pair = r.sync_history.map(h => [h[0], h[1] === null ? null : Math.abs(h[1])]);
    spark(c.syncSpark, pair, 0, null, "#d29922", windowS);
    const vals = pair.map(p => p[1]).filter(v => v !== null);
    c.syncRange.textContent = vals.length ? "(max " + fmt(Math.max(...vals), 1, " ms") + " over " + Math.round(windowS) + " s)" : "";
    const rows = [];
    if (r.devices) {
      for (const d of r.devices.devices) {
        const tr = el("tr");
        const td = el("td");
        td.appendChild(el("span", null, { class: "dot", "data-state": d.state }));
        td.appendChild(document.createTextNode(d.name));
        tr.append(td, el("td", d.state), el("td", fmt(d.rate_hz, 1), { class: "num" }),
                  el("td", d.drops, { class: "num" }), el("td", d.errors, { class: "num" }), el("td", d.last_error));
        rows.push(tr);
      }
    }
    if (!rows.length) {
      const tr = el("tr");
      tr.appendChild(el("td", "no device status from this edge yet", { colspan: "6" }));
      rows.push(tr);
    }
    c.devices.replaceChildren(...rows);
  }

  // -- episodes & stats --------------------------------------------------------------------------
  async function loadEpisodes() {
    const res = await fetch(api("api/episodes"), { cache: "no-store" });
    if (!res.ok) return;
    const data = await res.json();
    const tbody = document.querySelector("#episodes tbody");
    const rows = data.episodes.map(e => {
      const tr = el("tr");
      tr.dataset.episode = e.id;
      const id = el("td", e.id);
      if (e.partial) id.appendChild(el("span", "partial", { class: "tag" }));
      if (e.guided) id.appendChild(el("span", "guided", { class: "tag" }));
      const status = el("td");
      status.appendChild(el("span", e.status, { class: "status", "data-s": e.status }));
      if (e.interrupted) status.appendChild(el("span", e.end_reason || "interrupted", { class: "tag" }));
      const nov = e.novelty ? ["wrist", "head", "pose"].map(k => (e.novelty[k] === null ? "–" : Math.round(e.novelty[k]))).join(" / ") : "";
      const reasons = el("td", null, { class: "reasons" });
      for (const r of e.reasons) {
        const line = el("div");
        line.appendChild(el("b", r.code));
        if (r.detail) line.appendChild(document.createTextNode(": " + r.detail));
        reasons.appendChild(line);
      }
      tr.append(id, el("td", e.task), status, el("td", e.frames, { class: "num" }),
                el("td", fmt(e.duration_s, 1), { class: "num" }), el("td", nov), reasons);
      return tr;
    });
    tbody.replaceChildren(...rows);
    document.getElementById("ep-count").textContent = "(" + data.episodes.length + ")";
  }

  async function loadStats(version) {
    const res = await fetch(api("api/stats"), { cache: "no-store" });
    if (!res.ok) return;
    const s = await res.json();
    const thead = document.querySelector("#stats thead"), tbody = document.querySelector("#stats tbody");
    const cols = [...s.by.map(b => (b === "guided" ? "EgoGuide" : b)), "episodes", "frames", "frames/ep", "s/ep",
                  "rejected", "partial", "pending"];
    const htr = el("tr");
    cols.forEach((h, i) => htr.appendChild(el("th", h, i >= s.by.length ? { class: "num" } : undefined)));
    thead.replaceChildren(htr);
    tbody.replaceChildren(...s.groups.map(g => {
      const tr = el("tr");
      s.by.forEach(b => tr.appendChild(el("td", b === "guided" ? (g.key[b] ? "yes" : "no") : (g.key[b] || "–"))));
      [g.episodes, g.frames, fmt(g.frames_per_episode, 1), fmt(g.duration_per_episode_s, 1), g.rejected, g.partial,
       g.pending].forEach(v => tr.appendChild(el("td", v, { class: "num" })));
      return tr;
    }));
    const plot = document.getElementById("stats-plot");
    if (s.groups.some(g => g.episodes > 0)) {
      plot.hidden = false;
      plot.src = api("api/stats.png?v=" + version);
    }
  }

  function renderEvents(events) {
    const ul = document.getElementById("events");
    ul.replaceChildren(...events.map(e => {
      const li = el("li");
      li.appendChild(el("time", hhmmss(e.t)));
      let text = e.rig + " " + e.event + " " + e.episode;
      if (e.frames) text += " (" + e.frames + " frames)";
      if (e.reasons && e.reasons.length) text += ": " + e.reasons.join("; ");
      else if (e.detail && e.event !== "started") text += ": " + e.detail;
      li.appendChild(document.createTextNode(text));
      li.dataset.event = e.event;
      return li;
    }));
  }

  function render(s) {
    // The sparklines' time axis: the data's own span (so a fresh session is not a sliver at the
    // right edge), at least 10 s, at most the server's history.
    let span = 10;
    for (const r of s.rigs) {
      for (const h of [...r.novelty.history, ...r.sync_history]) span = Math.max(span, -h[0] * 1.05);
    }
    const windowS = Math.min(span, s.history_s || 60);
    document.getElementById("ws-status").textContent = s.workstation.status;
    noRigs.hidden = s.rigs.length > 0;
    for (const r of s.rigs) renderRig(r, windowS);
    renderEvents(s.events);
    const w = s.workstation;
    const counts = Object.entries(w.counts || {}).map(([k, v]) => k.replace(/_/g, " ") + " " + v).join(" · ");
    document.getElementById("footer").textContent =
      [w.name, w.session ? "session " + w.session : "", w.free_gb !== null ? fmt(w.free_gb, 1, " GB free") : "",
       w.disk_full ? "DISK FULL" : "", counts, ...w.consumers.map(c => c.status)].filter(Boolean).join(" · ");
    if (s.episodes_version !== episodesVersion) {
      episodesVersion = s.episodes_version;
      loadEpisodes().catch(() => { episodesVersion = -1; });
      // statistics (and the plot) at most every few seconds
      clearTimeout(statsTimer);
      statsTimer = setTimeout(() => {
        if (statsVersion !== episodesVersion) {
          statsVersion = episodesVersion;
          loadStats(statsVersion).catch(() => { statsVersion = -1; });
        }
      }, statsVersion < 0 ? 0 : 1500);
    }
  }

  // -- connection --------------------------------------------------------------------------------
  const conn = document.getElementById("conn");
  function setConn(state, text) { conn.dataset.state = state; conn.textContent = text; }
  function connect() {
    const es = new EventSource(api("api/events"));
    es.onmessage = ev => {
      lastMessage = Date.now();
      setConn("live", "live");
      try { render(JSON.parse(ev.data)); } catch (e) { console.error(e); }
    };
    es.onerror = () => setConn("stale", "reconnecting…");
  }
  setInterval(() => { if (lastMessage && Date.now() - lastMessage > 3000) setConn("stale", "no updates"); }, 1000);
  connect();
})();
