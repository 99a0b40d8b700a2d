// The EgoGuide v1 envelope in the page: the same bytes the Python codec writes and reads.
//
//   {"v": [1, 0], "type": T, "src": sender, "epoch": E, "seq": N, "t": ns, "clk": clock, "body": {...},
//    "tag": <32 bytes HMAC-SHA256>}
//
// The tag, when a key is in use, is the last entry and covers every byte before its own 32 (the
// "tag" key and the bin8 header included). Keys go in exactly this order.
//
// The page's clock ("headset"): performance.timeOrigin + performance.now(), in integer nanoseconds
// (a bigint). It is the timeline of WebXR frame times, requestVideoFrameCallback metadata and event
// timestamps, so a pose, a camera frame and a clock-sync stamp share one clock; being anchored at
// the Unix epoch it carries on across page reloads, so the edge's estimate survives a reload.

import { decode, encodeParts, F64, MsgpackError } from "./msgpack.js";

export const PROTOCOL_MAJOR = 1;
export const PROTOCOL_MINOR = 0;
export const CLOCK_ID = "headset";
const TAG_PREFIX = [0xa3, 0x74, 0x61, 0x67, 0xc4, 0x20]; // fixstr "tag", bin8 of 32

const ORIGIN_NS = BigInt(Math.round(performance.timeOrigin * 1000)) * 1000n;

/** A DOMHighResTimeStamp (ms on the page's performance timeline) -> page clock, ns (bigint). */
export function msToNs(ms) {
  return ORIGIN_NS + BigInt(Math.round(ms * 1e6));
}

export function nowNs() {
  return msToNs(performance.now());
}

/** Page clock ns (bigint) -> ms on the performance timeline. */
export function nsToMs(ns) {
  return Number(ns - ORIGIN_NS) / 1e6;
}

export class ProtocolError extends Error {
  constructor(code, message) {
    super(message);
    this.code = code;
    this.name = "ProtocolError";
  }
}

function hexToBytes(hex) {
  if (!/^([0-9a-fA-F]{2})+$/.test(hex)) throw new Error("key must be hex");
  const out = new Uint8Array(hex.length / 2);
  for (let i = 0; i < out.length; i++) out[i] = parseInt(hex.substr(i * 2, 2), 16);
  return out;
}

/** An HMAC-SHA256 key for SubtleCrypto, or null when the session is unauthenticated. */
export async function importKey(hex) {
  if (!hex) return null;
  if (!globalThis.crypto || !crypto.subtle) {
    throw new Error("this page is not a secure context (https or localhost), so it cannot sign messages; "
      + "open it over https (see docs/headset-quest.md)");
  }
  return crypto.subtle.importKey("raw", hexToBytes(hex), { name: "HMAC", hash: "SHA-256" }, false,
    ["sign", "verify"]);
}

/** One-message-at-a-time envelope writer: sequence numbers, the sender id, the epoch and the key. */
export class Encoder {
  constructor(sender, key = null, epoch = null) {
    this.sender = sender;
    this.key = key;
    // The epoch tells the receiver that a restarted sender's sequence numbers start again; wall-clock
    // microseconds grow across reloads as the protocol asks.
    this.epoch = epoch ?? BigInt(Math.round((performance.timeOrigin + performance.now()) * 1000));
    this.seq = 0;
  }

  /** The envelope bytes before the tag, and whether a tag must follow. Synchronous: cheap. */
  frame(type, body, tNs = nowNs()) {
    this.seq += 1;
    const keyed = this.key !== null;
    const head = encodeParts((p) => {
      p.mapHeader(keyed ? 9 : 8);
      p.str("v"); p.value([PROTOCOL_MAJOR, PROTOCOL_MINOR]);
      p.str("type"); p.str(type);
      p.str("src"); p.str(this.sender);
      p.str("epoch"); p.value(this.epoch);
      p.str("seq"); p.value(this.seq);
      p.str("t"); p.value(tNs);
      p.str("clk"); p.str(CLOCK_ID);
      p.str("body"); p.value(body);
      if (keyed) p.raw(TAG_PREFIX);
    });
    return head;
  }

  /** The finished message (a Uint8Array); with a key the HMAC is computed by SubtleCrypto. */
  async encode(type, body, tNs = nowNs()) {
    const head = this.frame(type, body, tNs);
    if (this.key === null) return head;
    const tag = new Uint8Array(await crypto.subtle.sign("HMAC", this.key, head));
    const out = new Uint8Array(head.length + tag.length);
    out.set(head);
    out.set(tag, head.length);
    return out;
  }
}

/** Decode (and with a key, verify first) one message from the edge. Throws ProtocolError. */
export async function decodeEnvelope(bytes, key, limits) {
  const b = bytes instanceof Uint8Array ? bytes : new Uint8Array(bytes);
  if (b.length === 0) throw new ProtocolError("truncated", "empty message");
  if (b.length > limits.maxMessageBytes) throw new ProtocolError("oversize", `message of ${b.length} bytes`);
  let authenticated = false;
  if (key !== null) {
    const n = b.length;
    const ok = n >= 38 && TAG_PREFIX.every((x, i) => b[n - 38 + i] === x);
    if (!ok) throw new ProtocolError("auth", "missing HMAC tag but a key is in use");
    const valid = await crypto.subtle.verify("HMAC", key, b.subarray(n - 32), b.subarray(0, n - 32));
    if (!valid) throw new ProtocolError("auth", "bad HMAC tag");
    authenticated = true;
  }
  let env;
  try {
    env = decode(b, limits);
  } catch (e) {
    if (e instanceof MsgpackError) {
      throw new ProtocolError(e.message.startsWith("truncated") ? "truncated" : "invalid", e.message);
    }
    throw e;
  }
  if (env === null || typeof env !== "object" || Array.isArray(env)) {
    throw new ProtocolError("invalid", "envelope is not a map");
  }
  const v = env.v;
  if (!Array.isArray(v) || v.length !== 2 || v[0] !== PROTOCOL_MAJOR) {
    throw new ProtocolError("version", `protocol version ${JSON.stringify(v)} is not supported (page speaks 1.x)`);
  }
  for (const k of ["type", "src", "epoch", "seq", "t", "clk", "body"]) {
    if (!(k in env)) throw new ProtocolError("field", `envelope: missing ${k}`);
  }
  if (key === null && "tag" in env && !(env.tag instanceof Uint8Array && env.tag.length === 32)) {
    throw new ProtocolError("auth", "malformed tag");
  }
  return { type: env.type, sender: env.src, epoch: env.epoch, seq: env.seq, t: env.t, clock: env.clk,
    body: env.body, authenticated, size: b.length };
}

// Message bodies the page writes. Every field is sent (null for an absent optional one), as the
// Python encoder does; floats go as float64 even when they hold an integral value.

function poseArray(p) {
  return Float64Array.of(p.position[0], p.position[1], p.position[2],
    p.orientation[0], p.orientation[1], p.orientation[2], p.orientation[3]);
}

export function headsetPacketBody(s) {
  return {
    t_ns: s.tNs,
    head: poseArray(s.head),
    wrist: poseArray(s.wrist),
    head_valid: s.headValid,
    wrist_valid: s.wristValid,
    buttons: s.buttons,
    trigger: new F64(s.trigger),
    recording: s.recording,
    partial: s.partial,
    task: s.task,
    head_image: s.image ? { fmt: "jpeg", w: s.image.width, h: s.image.height, data: s.image.data } : null,
    head_image_t_ns: s.image ? s.image.tNs : null,
  };
}

export function timeSyncReplyBody(req, t2, t3) {
  return { id: req.id, t1_ns: req.t1_ns, t2_ns: t2, t3_ns: t3 };
}

/** The limits the page applies to what it receives (the edge's are sent in the welcome). */
export const PAGE_LIMITS = { maxMessageBytes: 1 << 20, maxString: 256, maxList: 1024 };
