// Pose sources: where the head pose (T^H), the gripper controller's pose (T^W) and its buttons come
// from. The page talks to one small interface, so a test harness can stand in for the headset:
//
//   source = {
//     name: "webxr" | "scripted" | ...,
//     start(onSample): Promise<void>   // call onSample(sample) once per tracking frame
//     stop(): void
//   }
//   sample = {
//     t: DOMHighResTimeStamp (ms, performance timeline) the poses hold at,
//     head:  {position: [x, y, z], orientation: [qx, qy, qz, qw]} | null   (null: not tracked)
//     wrist: {position, orientation} | null,
//     buttons: Buttons bit mask (TRIGGER 1, GRIP 2, A 4, B 8, THUMBSTICK 16, MENU 32),
//     trigger: 0..1, axes: [x, y] of the thumbstick,
//   }
//
// Frame (SPEC terms): the headset world frame is the WebXR "local-floor" reference space: right-handed,
// +y up, -z the direction the wearer faced when the session started, origin on the floor below the
// starting head position, metres. Orientations are unit quaternions (x, y, z, w), Hamilton, rotating
// body axes into that frame: the head's body frame is WebXR's viewer space (-z forward, +y up, +x
// right), the wrist's the controller's grip space (-z along the controller's handle, pointing forward).
// That is the protocol's own convention (y up, metres, xyzw), so nothing is flipped; only the
// DOMPointReadOnly values are copied out and the quaternion renormalised in float64.
//
// Which source runs: window.EgoGuidePoseSource if a harness set one before the page loaded, else
// ?source=scripted, else WebXR.

import { msToNs } from "./protocol.js";

const MAX_LAG_MS = 50;

export const Buttons = { TRIGGER: 1, GRIP: 2, A: 4, B: 8, THUMBSTICK: 16, MENU: 32 };

// xr-standard gamepad mapping (WebXR Gamepads Module): index -> our bit
const XR_STANDARD = [Buttons.TRIGGER, Buttons.GRIP, 0, Buttons.THUMBSTICK, Buttons.A, Buttons.B];

function normalisedPose(transform) {
  const p = transform.position;
  const o = transform.orientation;
  const q = [o.x, o.y, o.z, o.w];
  const n = Math.hypot(q[0], q[1], q[2], q[3]);
  const v = [p.x, p.y, p.z, ...q];
  if (!(n > 0.5 && n < 1.5) || !v.every(Number.isFinite)) return null;
  const s = q[3] < 0 ? -1 / n : 1 / n; // canonical hemisphere, as the Python side keeps it
  return { position: [p.x, p.y, p.z], orientation: [q[0] * s, q[1] * s, q[2] * s, q[3] * s] };
}

/** WebXR: one sample per XR frame, at the frame's predicted display time when the browser says. */
export class WebXRPoseSource {
  constructor({ hand = "right" } = {}) {
    this.name = "webxr";
    this.hand = hand;
    this.onSample = null;
  }

  async start(onSample) {
    this.onSample = onSample;
  }

  stop() {
    this.onSample = null;
  }

  /** Called by the XR render loop (xr.js) for every frame. */
  frame(time, frame, refSpace) {
    if (!this.onSample) return;
    const viewer = frame.getViewerPose(refSpace);
    let wrist = null;
    let buttons = 0;
    let trigger = 0;
    let axes = [0, 0];
    for (const src of frame.session.inputSources) {
      if (src.handedness !== this.hand || !src.gripSpace) continue;
      const gp = frame.getPose(src.gripSpace, refSpace);
      if (gp && !gp.emulatedPosition) wrist = normalisedPose(gp.transform);
      const pad = src.gamepad;
      if (pad) {
        pad.buttons.forEach((b, i) => { if (b.pressed && XR_STANDARD[i]) buttons |= XR_STANDARD[i]; });
        trigger = pad.buttons[0] ? pad.buttons[0].value : 0;
        if (pad.axes.length >= 4) axes = [pad.axes[2], pad.axes[3]];
      }
    }
    const head = viewer && !viewer.emulatedPosition ? normalisedPose(viewer.transform) : null;
    // Poses are predicted for the display time; stamp them with it where the browser exposes it.
    const t = Number.isFinite(frame.predictedDisplayTime) ? frame.predictedDisplayTime : time;
    this.onSample({ t, head, wrist, buttons, trigger: Math.min(1, Math.max(0, trigger)), axes });
  }
}

/**
 * A deterministic stand-in for the headset (tests, benchmarks, a desk check without a Quest).
 * Motion, with s = seconds since start (page clock; t0Ns says when that was):
 *   head  position (0.2 sin(2π·0.25 s), 1.6, -0.1 + 0.1 cos(2π·0.25 s)), yaw 0.5 sin(2π·0.2 s) about +y
 *   wrist position (0.3 + 0.1 sin(2π·0.3 s), 0.9, -0.4),                 roll 0.4 sin(2π·0.3 s) about -z
 * Samples come at `rate` Hz on their own schedule (several per timer tick when the rate is above the
 * timer's resolution), so a benchmark can ask for more than the display rate.
 */
export class ScriptedPoseSource {
  constructor({ rate = 72 } = {}) {
    this.name = "scripted";
    this.rate = rate;
    this.timer = null;
    this.held = {}; // bit -> release time (ms)
    this.lost = { head: false, wrist: false };
    this.count = 0;
    this.skipped = 0; // samples not delivered because the page was stalled for longer than MAX_LAG_MS
  }

  static motion(s) {
    const w1 = 2 * Math.PI * 0.25 * s;
    const yaw = 0.5 * Math.sin(2 * Math.PI * 0.2 * s);
    const roll = 0.4 * Math.sin(2 * Math.PI * 0.3 * s);
    return {
      head: { position: [0.2 * Math.sin(w1), 1.6, -0.1 + 0.1 * Math.cos(w1)],
        orientation: [0, Math.sin(yaw / 2), 0, Math.cos(yaw / 2)] },
      wrist: { position: [0.3 + 0.1 * Math.sin(2 * Math.PI * 0.3 * s), 0.9, -0.4],
        orientation: [0, 0, -Math.sin(roll / 2), Math.cos(roll / 2)] },
    };
  }

  /** Hold a button (a name of Buttons) for `ms` milliseconds of samples. */
  press(name, ms = 120) {
    const bit = Buttons[name.toUpperCase()];
    if (!bit) throw new Error(`unknown button ${name}`);
    this.held[bit] = performance.now() + ms;
  }

  setTracking({ head = true, wrist = true } = {}) {
    this.lost = { head: !head, wrist: !wrist };
  }

  async start(onSample) {
    this.t0 = performance.now();
    this.t0Ns = msToNs(this.t0).toString();
    const period = 1000 / this.rate;
    let k = 0;
    const tick = () => {
      const now = performance.now();
      // Catch up on every sample due by now, each stamped with its own scheduled time; but like an
      // XR device, never deliver poses from a stall long past (a frame that was not rendered is gone).
      if (now - (this.t0 + k * period) > MAX_LAG_MS) {
        const skip = Math.floor((now - MAX_LAG_MS - this.t0) / period) - k;
        this.skipped += Math.max(0, skip);
        k += Math.max(0, skip);
      }
      let n = 0;
      while (this.t0 + k * period <= now && n < 1000) {
        const t = this.t0 + k * period;
        k += 1;
        n += 1;
        let buttons = 0;
        for (const [bit, until] of Object.entries(this.held)) {
          if (t <= until) buttons |= Number(bit);
          else delete this.held[bit];
        }
        const m = ScriptedPoseSource.motion((t - this.t0) / 1000);
        this.count += 1;
        onSample({ t, head: this.lost.head ? null : m.head, wrist: this.lost.wrist ? null : m.wrist, buttons,
          trigger: buttons & Buttons.TRIGGER ? 1 : 0, axes: [0, 0] });
      }
      this.timer = setTimeout(tick, Math.max(0, Math.min(period, this.t0 + k * period - performance.now())));
    };
    tick();
  }

  stop() {
    clearTimeout(this.timer);
    this.timer = null;
  }
}

export function chooseSource(params, config) {
  if (globalThis.EgoGuidePoseSource) return globalThis.EgoGuidePoseSource;
  if (params.get("source") === "scripted") {
    return new ScriptedPoseSource({ rate: Number(params.get("rate")) || 72 });
  }
  return new WebXRPoseSource({ hand: config.hand });
}
