// The page's link to the edge: one WebSocket carrying the protocol's binary envelopes.
//
//   1. open ws(s)://EDGE/ws; the first frame (text, JSON) is {"op": "hello", "token"} for a paired page
//      or {"op": "pair", "code", "name"} to pair; the edge answers {"op": "welcome", ...} or closes the
//      socket with a reason (4401 not paired, 4403 wrong or expired code, 4429 too many attempts).
//   2. then binary frames only, both ways: HeadsetPacket (page -> edge); TimeSyncRequest (edge -> page,
//      answered at once with TimeSyncReply, t2/t3 on the page clock); Guidance, RecorderEvent and
//      TaskList (edge -> page). With a session key every frame carries an HMAC-SHA256 tag.
//
// Never blocks the caller: enqueue() only appends to a bounded queue that an async pump drains while
// the socket's own buffer is below a high-water mark. Under congestion images go first (the oldest
// queued images are stripped from their packets, and a packet's image is dropped when the socket is
// backed up or the image is stale); poses go only when the queue overflows, oldest first. After a
// drop the page reconnects by itself with a growing, jittered back-off; a socket that hears nothing
// for `silenceMs` is taken as dead (Wi-Fi drops leave TCP sockets open for a long time).

import { decodeEnvelope, Encoder, headsetPacketBody, importKey, nowNs, PAGE_LIMITS, timeSyncReplyBody }
  from "./protocol.js";

const TOKEN_KEY = "egoguide.session";

export const LINK_DEFAULTS = {
  maxQueue: 48, // packets waiting (about 0.7 s at 72 Hz); beyond this the oldest pose goes
  maxQueueImageBytes: 1.5e6, // images waiting in the queue; beyond this the oldest image goes
  // The socket's own buffer is a queue too: poses wait behind everything in it. At 2.5 MB/s (a busy
  // Wi-Fi link) 128 KiB is 50 ms; an image goes only into a buffer below 64 KiB.
  poseHighWater: 128 * 1024, // socket buffer above which the pump waits
  imageHighWater: 64 * 1024, // socket buffer above which images are not sent (and not captured)
  maxImageAgeMs: 300, // an image older than this when its turn comes is not worth sending
  maxPoseAgeMs: 200, // nor a pose: the edge pairs frames within milliseconds; late ones only mislead
  silenceMs: 3000, // no frame from the edge for this long: the socket is dead
  backoffMinMs: 250,
  backoffMaxMs: 5000,
  offlineQueue: 4, // while not connected, keep only this many newest packets
};

export class EdgeLink {
  constructor({ url, onWelcome, onMessage, onState, options = {} }) {
    this.url = url;
    this.onWelcome = onWelcome || (() => {});
    this.onMessage = onMessage || (() => {});
    this.onState = onState || (() => {});
    this.opt = { ...LINK_DEFAULTS, ...options };
    this.ws = null;
    this.state = "idle";
    this.session = null; // the welcome: {sender, key, config, ...}
    this.encoder = null;
    this.key = null;
    this.queue = [];
    this.queueImageBytes = 0;
    this.urgent = [];
    this.pumping = false;
    this.retry = 0;
    this.retryTimer = null;
    this.lastRx = 0;
    this.pendingCode = null;
    this.limits = PAGE_LIMITS;
    this.stats = { sent: 0, sentBytes: 0, received: 0, packets: 0, images: 0, imagesDropped: 0,
      posesDropped: 0, posesStale: 0, syncReplies: 0, badFrames: 0, connects: 0, lastError: "", lastClose: "" };
    this.watchdog = setInterval(() => this.checkSilence(), 500);
  }

  get token() {
    try { return localStorage.getItem(TOKEN_KEY) || ""; } catch (e) { return this._token || ""; }
  }

  set token(v) {
    this._token = v;
    try {
      if (v) localStorage.setItem(TOKEN_KEY, v);
      else localStorage.removeItem(TOKEN_KEY);
    } catch (e) { /* private mode: keep it in memory */ }
  }

  setState(state, detail = "") {
    this.state = state;
    this.onState(state, detail);
  }

  isOpen() {
    return this.state === "open" && this.ws && this.ws.readyState === WebSocket.OPEN;
  }

  /** Pair with the code the edge shows; resolves when the socket is opened (welcome comes later). */
  pair(code) {
    this.pendingCode = String(code).trim();
    this.token = "";
    this.connect();
  }

  start() {
    if (this.token) this.connect();
    else this.setState("unpaired", "enter the pairing code the edge shows");
  }

  connect() {
    clearTimeout(this.retryTimer);
    if (this.ws) {
      const old = this.ws;
      this.ws = null;
      old.onclose = null;
      try { old.close(1000, "reconnecting"); } catch (e) { /* already closed */ }
    }
    const ws = new WebSocket(this.url);
    ws.binaryType = "arraybuffer";
    this.ws = ws;
    this.setState("connecting", this.url);
    ws.onopen = () => {
      this.lastRx = performance.now();
      const hello = this.pendingCode !== null
        ? { op: "pair", code: this.pendingCode, name: navigator.userAgent.slice(0, 120) }
        : { op: "hello", token: this.token };
      this.pendingCode = null;
      ws.send(JSON.stringify(hello));
      this.setState("handshake");
    };
    ws.onmessage = (ev) => this.receive(ws, ev);
    ws.onclose = (ev) => this.closed(ws, ev);
    ws.onerror = () => { this.stats.lastError = "socket error"; };
  }

  async receive(ws, ev) {
    const t2 = nowNs(); // first thing: the arrival stamp of a TimeSyncRequest
    if (ws !== this.ws) return;
    this.lastRx = performance.now();
    if (typeof ev.data === "string") {
      let m;
      try { m = JSON.parse(ev.data); } catch (e) { this.stats.badFrames += 1; return; }
      if (m.op === "welcome") await this.welcome(m);
      return;
    }
    if (!this.encoder) { this.stats.badFrames += 1; return; }
    let env;
    try {
      env = await decodeEnvelope(new Uint8Array(ev.data), this.key, this.limits);
    } catch (e) {
      this.stats.badFrames += 1;
      this.stats.lastError = `${e.code || "error"}: ${e.message}`;
      return;
    }
    this.stats.received += 1;
    if (env.type === "TimeSyncRequest") {
      const req = env.body;
      this.urgent.push({ type: "TimeSyncReply", build: () => timeSyncReplyBody(req, t2, nowNs()) });
      this.stats.syncReplies += 1;
      this.pump();
      return;
    }
    this.onMessage(env.type, env.body, env);
  }

  async welcome(m) {
    try {
      this.key = await importKey(m.key);
    } catch (e) {
      this.setState("error", e.message);
      this.ws.close(4000, "cannot sign");
      return;
    }
    this.token = m.token;
    this.session = m;
    if (m.limits) {
      this.limits = { maxMessageBytes: m.limits.max_message_bytes, maxString: m.limits.max_string,
        maxList: m.limits.max_list };
    }
    // A new encoder per connection would restart sequence numbers under the same epoch; keep one per
    // page load and sender id instead, so the edge's replay window stays happy across reconnects.
    if (!this.encoder || this.encoder.sender !== m.sender) this.encoder = new Encoder(m.sender, this.key);
    else this.encoder.key = this.key;
    this.retry = 0;
    this.stats.connects += 1;
    this.setState("open", `paired as ${m.sender}`);
    this.onWelcome(m);
    this.pump();
  }

  closed(ws, ev) {
    if (ws !== this.ws) return;
    this.ws = null;
    const why = ev.reason || `code ${ev.code}`;
    this.stats.lastClose = `${ev.code} ${ev.reason}`;
    if (ev.code === 4401) {
      this.token = "";
      this.setState("unpaired", why);
      return;
    }
    if (ev.code === 4403 || ev.code === 4429 || ev.code === 4409) {
      // 4409: this page was opened again elsewhere (another tab); fighting over the link would only
      // make both reconnect forever, so this one stands down until it is reloaded.
      this.setState("refused", why);
      return;
    }
    if (!this.token) {
      this.setState("unpaired", why);
      return;
    }
    this.retry += 1;
    const base = Math.min(this.opt.backoffMaxMs, this.opt.backoffMinMs * 2 ** Math.min(this.retry - 1, 8));
    const wait = base * (0.8 + 0.4 * Math.random());
    this.setState("reconnecting", `${why}; retry in ${(wait / 1000).toFixed(1)} s`);
    this.retryTimer = setTimeout(() => this.connect(), wait);
  }

  checkSilence() {
    if (this.isOpen() && performance.now() - this.lastRx > this.opt.silenceMs) {
      // A dead Wi-Fi link can leave the socket "open"; the edge's clock-sync requests stop coming.
      const ws = this.ws;
      this.closed(ws, { code: 4000, reason: "no traffic from the edge" });
      ws.onclose = null;
      try { ws.close(4000, "no traffic"); } catch (e) { /* gone */ }
    }
  }

  /** True when there is no point capturing a camera frame right now. */
  congested() {
    if (!this.isOpen()) return true;
    return this.ws.bufferedAmount > this.opt.imageHighWater || this.queueImageBytes > this.opt.maxQueueImageBytes / 2;
  }

  /** Queue one HeadsetPacket (see protocol.headsetPacketBody for the fields). Never blocks. */
  enqueue(sample) {
    this.queue.push(sample);
    if (sample.image) this.queueImageBytes += sample.image.data.length;
    const max = this.isOpen() ? this.opt.maxQueue : this.opt.offlineQueue;
    // images first: strip the oldest queued images while over the image budget
    for (let i = 0; i < this.queue.length && this.queueImageBytes > this.opt.maxQueueImageBytes; i++) {
      if (this.queue[i].image) this.dropImage(this.queue[i]);
    }
    while (this.queue.length > max) {
      const old = this.queue.shift();
      if (old.image) this.dropImage(old);
      this.stats.posesDropped += 1;
    }
    this.pump();
  }

  dropImage(s) {
    this.queueImageBytes -= s.image.data.length;
    s.image = null;
    this.stats.imagesDropped += 1;
  }

  async pump() {
    if (this.pumping) return;
    this.pumping = true;
    try {
      while (this.isOpen()) {
        const ws = this.ws;
        let item = this.urgent.shift();
        if (!item) {
          if (!this.queue.length) break;
          if (ws.bufferedAmount > this.opt.poseHighWater) {
            setTimeout(() => this.pump(), 4);
            break;
          }
          const s = this.queue.shift();
          if (performance.now() - s.t > this.opt.maxPoseAgeMs) {
            if (s.image) this.queueImageBytes -= s.image.data.length;
            this.stats.posesStale += 1;
            continue;
          }
          if (s.image) {
            this.queueImageBytes -= s.image.data.length;
            const stale = performance.now() - s.image.t > this.opt.maxImageAgeMs;
            if (stale || ws.bufferedAmount > this.opt.imageHighWater) {
              s.image = null;
              this.stats.imagesDropped += 1;
            }
          }
          item = { type: "HeadsetPacket", build: () => headsetPacketBody(s), image: !!s.image };
        }
        const bytes = await this.encoder.encode(item.type, item.build());
        if (ws !== this.ws || ws.readyState !== WebSocket.OPEN) break;
        ws.send(bytes);
        this.stats.sent += 1;
        this.stats.sentBytes += bytes.length;
        if (item.type === "HeadsetPacket") {
          this.stats.packets += 1;
          if (item.image) this.stats.images += 1;
        }
      }
    } catch (e) {
      this.stats.lastError = `send: ${e.message}`;
    } finally {
      this.pumping = false;
    }
  }

  forget() {
    this.token = "";
    // the edge revokes the session too, so the token is worthless wherever it may have been copied
    if (this.isOpen()) this.ws.send('{"op": "forget"}');
    else if (this.ws) this.ws.close(1000, "unpaired by the user");
  }
}
