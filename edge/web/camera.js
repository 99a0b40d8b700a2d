// The passthrough camera (the Quest Browser's "headset cameras" permission; any camera elsewhere):
// getUserMedia, sampled at a configured rate, scaled and centre-cropped to the configured size,
// JPEG-encoded in the page (OffscreenCanvas.convertToBlob runs the encoder off the main thread in
// Chromium) and handed on with its capture time on the page clock.
//
// Refused or absent camera: the page keeps streaming poses without head_image; the edge marks the
// head image missing in its frames. Nothing here ever waits on the network: a sample is skipped when
// the previous one is still being encoded or when the link says it is congested.

import { msToNs } from "./protocol.js";

export class CameraSampler {
  constructor({ rate = 20, width = 640, height = 480, quality = 0.7, label = "" } = {}, onImage, onState) {
    this.rate = rate;
    this.width = width;
    this.height = height;
    this.quality = quality;
    this.label = label;
    this.onImage = onImage;
    this.onState = onState || (() => {});
    this.state = "off";
    this.error = "";
    this.busy = false;
    this.timer = null;
    this.congested = () => false;
    this.stats = { captured: 0, skippedBusy: 0, skippedCongested: 0, skippedStale: 0, bytes: 0, encodeMs: 0,
      ageMs: 0 };
    this.lastMeta = null; // metadata of the newest decoded video frame (requestVideoFrameCallback)
    this.lastMetaAt = 0;
    this.lastSentFrame = -1;
    this.credit = 1;
    this.lastCredit = 0;
    this.latencyMs = 0; // camera -> page, measured from frame metadata where available
  }

  setState(state, error = "") {
    this.state = state;
    this.error = error;
    this.onState(state, error);
  }

  async pickDevice() {
    if (!this.label) return undefined;
    const devices = await navigator.mediaDevices.enumerateDevices();
    const want = this.label.toLowerCase();
    const d = devices.find((x) => x.kind === "videoinput" && x.label.toLowerCase().includes(want));
    return d ? { exact: d.deviceId } : undefined;
  }

  async start() {
    if (this.rate <= 0) {
      this.setState("off", "camera disabled in the edge config");
      return;
    }
    if (!navigator.mediaDevices || !navigator.mediaDevices.getUserMedia) {
      this.setState("unavailable", "no camera API here (needs a secure context: https or localhost)");
      return;
    }
    this.setState("starting");
    try {
      const deviceId = await this.pickDevice();
      this.stream = await navigator.mediaDevices.getUserMedia({
        audio: false,
        video: { deviceId, width: { ideal: this.width }, height: { ideal: this.height },
          frameRate: { ideal: Math.max(this.rate, 15) } },
      });
    } catch (e) {
      const denied = e && (e.name === "NotAllowedError" || e.name === "SecurityError");
      this.setState(denied ? "denied" : "unavailable", `${e && e.name}: ${e && e.message}`);
      return;
    }
    const video = document.createElement("video");
    video.muted = true;
    video.playsInline = true;
    video.srcObject = this.stream;
    this.video = video;
    try {
      await video.play();
    } catch (e) {
      this.setState("unavailable", `video: ${e && e.message}`);
      return;
    }
    // Sample as soon as the camera delivers a frame (requestVideoFrameCallback), at most `rate` times
    // a second: that keeps the image's age at the edge as small as the pipeline allows. Where frame
    // callbacks do not come (some browsers pause them while an immersive session hides the page),
    // a timer samples instead.
    if ("requestVideoFrameCallback" in video) {
      const onFrame = (_now, meta) => {
        if (!this.video) return;
        this.lastMeta = meta;
        this.lastMetaAt = performance.now();
        if (Number.isFinite(meta.captureTime)) this.latencyMs = this.lastMetaAt - meta.captureTime;
        this.sample(meta);
        video.requestVideoFrameCallback(onFrame);
      };
      video.requestVideoFrameCallback(onFrame);
    }
    this.canvas = typeof OffscreenCanvas === "function" ? new OffscreenCanvas(this.width, this.height)
      : Object.assign(document.createElement("canvas"), { width: this.width, height: this.height });
    this.ctx = this.canvas.getContext("2d", { alpha: false });
    this.setState("on");
    this.timer = setInterval(() => this.tick(), 500 / this.rate);
    const [track] = this.stream.getVideoTracks();
    if (track) track.addEventListener("ended", () => { this.stop(); this.setState("off", "the camera stopped"); });
  }

  /** Sample without a frame callback, if none came lately. Called by the timer and by the XR frame loop
   *  (timers of a page hidden behind an immersive session may be throttled; XR frames are not). */
  tick() {
    if (performance.now() - (this.lastMetaAt || 0) > 2000 / this.rate) this.sample(null);
  }

  stop() {
    clearInterval(this.timer);
    this.timer = null;
    if (this.stream) this.stream.getTracks().forEach((t) => t.stop());
    this.stream = null;
    this.video = null;
    if (this.state === "on") this.setState("off");
  }

  async sample(meta) {
    const v = this.video;
    if (!v || v.readyState < 2 || !v.videoWidth) return;
    const now = performance.now();
    // The configured rate as a token bucket: frame callbacks come on the display's grid, so their
    // spacing jitters by a display period; a bucket still takes `rate` frames a second from them.
    this.credit = Math.min(1.5, this.credit + (now - this.lastCredit) * this.rate / 1000);
    this.lastCredit = now;
    if (this.credit < 1) return;
    if (this.busy) { this.stats.skippedBusy += 1; return; }
    if (this.congested()) { this.stats.skippedCongested += 1; return; }
    if (meta && meta.presentedFrames === this.lastSentFrame) { this.stats.skippedStale += 1; return; }
    this.busy = true;
    this.credit -= 1;
    try {
      // The capture time: the camera's own stamp where the browser gives one; else the compositor's,
      // else now less the latency last measured (an image is never younger than that).
      let t = now - (this.latencyMs || 0);
      if (meta) t = Number.isFinite(meta.captureTime) ? meta.captureTime : meta.presentationTime;
      this.lastSentFrame = meta ? meta.presentedFrames : -1;
      const t0 = performance.now();
      // centre crop to the target aspect ratio, then scale
      const sw = v.videoWidth;
      const sh = v.videoHeight;
      const scale = Math.max(this.width / sw, this.height / sh);
      const cw = this.width / scale;
      const ch = this.height / scale;
      this.ctx.drawImage(v, (sw - cw) / 2, (sh - ch) / 2, cw, ch, 0, 0, this.width, this.height);
      const blob = this.canvas.convertToBlob
        ? await this.canvas.convertToBlob({ type: "image/jpeg", quality: this.quality })
        : await new Promise((res) => this.canvas.toBlob(res, "image/jpeg", this.quality));
      const data = new Uint8Array(await blob.arrayBuffer());
      this.stats.encodeMs = performance.now() - t0;
      this.stats.captured += 1;
      this.stats.bytes = data.length;
      this.stats.ageMs = performance.now() - t; // how old the image is when it leaves the camera code
      this.onImage({ data, width: this.width, height: this.height, tNs: msToNs(t), t });
    } catch (e) {
      this.setState("error", `encode: ${e && e.message}`);
    } finally {
      this.busy = false;
    }
  }
}
