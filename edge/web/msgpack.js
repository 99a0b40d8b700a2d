// A minimal msgpack encoder/decoder, just what the EgoGuide envelope needs (SPEC: msgpack, binary
// strings as bin, integers up to int64, floats as float64). Written by hand so the page loads nothing
// from anywhere but the edge.
//
// Encoding JavaScript values:
//   null / undefined -> nil          boolean -> true/false
//   number: a safe integer -> the smallest int form; anything else -> float64
//   F64 (new F64(x)) -> always float64 (a protocol float field that happens to hold 0 or 1)
//   Float64Array -> an array of float64 (poses)
//   bigint -> int (int64 / uint64 range)        string -> str (UTF-8)
//   Uint8Array / ArrayBuffer -> bin             Array -> array
//   Map or a plain object -> map (insertion order, which the envelope's tag position relies on)
//
// Decoding: maps -> plain objects (string keys only, like the protocol), bin -> Uint8Array (a copy),
// integers outside +-2^53 -> bigint, everything else the obvious JavaScript value. Bad input throws
// MsgpackError; every declared length is checked against the bytes that are actually there.

export class MsgpackError extends Error {
  constructor(message) {
    super(message);
    this.name = "MsgpackError";
  }
}

export class F64 {
  constructor(value) {
    this.value = value;
  }
}

const utf8 = new TextEncoder();
const utf8d = new TextDecoder("utf-8", { fatal: true });
const INT64_MIN = -(2n ** 63n);
const UINT64_MAX = 2n ** 64n - 1n;

class Writer {
  constructor(size = 512) {
    this.buf = new Uint8Array(size);
    this.view = new DataView(this.buf.buffer);
    this.n = 0;
  }

  need(k) {
    if (this.n + k <= this.buf.length) return;
    let size = this.buf.length * 2;
    while (size < this.n + k) size *= 2;
    const next = new Uint8Array(size);
    next.set(this.buf.subarray(0, this.n));
    this.buf = next;
    this.view = new DataView(next.buffer);
  }

  u8(x) { this.need(1); this.buf[this.n++] = x; }
  u16(x) { this.need(2); this.view.setUint16(this.n, x); this.n += 2; }
  u32(x) { this.need(4); this.view.setUint32(this.n, x); this.n += 4; }
  bytes(b) { this.need(b.length); this.buf.set(b, this.n); this.n += b.length; }
  f64(x) { this.need(9); this.buf[this.n] = 0xcb; this.view.setFloat64(this.n + 1, x); this.n += 9; }

  result() { return this.buf.slice(0, this.n); }
}

function writeInt(w, x) {
  // x: a safe-integer number or a bigint within int64/uint64
  if (typeof x === "number") {
    if (x >= 0) {
      if (x < 0x80) return w.u8(x);
      if (x < 0x100) { w.u8(0xcc); return w.u8(x); }
      if (x < 0x10000) { w.u8(0xcd); return w.u16(x); }
      if (x < 0x100000000) { w.u8(0xce); return w.u32(x); }
      return writeInt(w, BigInt(x));
    }
    if (x >= -32) return w.u8(x & 0xff);
    if (x >= -128) { w.u8(0xd0); return w.u8(x & 0xff); }
    if (x >= -32768) { w.u8(0xd1); return w.u16(x & 0xffff); }
    if (x >= -2147483648) { w.u8(0xd2); return w.u32(x >>> 0); }
    return writeInt(w, BigInt(x));
  }
  if (x < INT64_MIN || x > UINT64_MAX) throw new MsgpackError(`integer ${x} outside the 64-bit range`);
  if (x >= 0n && x < 0x100000000n) return writeInt(w, Number(x));
  if (x < 0n && x >= -2147483648n) return writeInt(w, Number(x));
  w.need(9);
  if (x > 0n) {
    w.buf[w.n] = 0xcf;
    w.view.setBigUint64(w.n + 1, x);
  } else {
    w.buf[w.n] = 0xd3;
    w.view.setBigInt64(w.n + 1, x);
  }
  w.n += 9;
}

function writeStr(w, s) {
  const b = utf8.encode(s);
  const n = b.length;
  if (n < 32) w.u8(0xa0 | n);
  else if (n < 0x100) { w.u8(0xd9); w.u8(n); } else if (n < 0x10000) { w.u8(0xda); w.u16(n); } else { w.u8(0xdb); w.u32(n); }
  w.bytes(b);
}

function writeBin(w, b) {
  const n = b.length;
  if (n < 0x100) { w.u8(0xc4); w.u8(n); } else if (n < 0x10000) { w.u8(0xc5); w.u16(n); } else { w.u8(0xc6); w.u32(n); }
  w.bytes(b);
}

function arrayHeader(w, n) {
  if (n < 16) w.u8(0x90 | n);
  else if (n < 0x10000) { w.u8(0xdc); w.u16(n); } else { w.u8(0xdd); w.u32(n); }
}

function mapHeader(w, n) {
  if (n < 16) w.u8(0x80 | n);
  else if (n < 0x10000) { w.u8(0xde); w.u16(n); } else { w.u8(0xdf); w.u32(n); }
}

function write(w, v, depth) {
  if (depth > 32) throw new MsgpackError("value nested too deeply");
  if (v === null || v === undefined) return w.u8(0xc0);
  switch (typeof v) {
    case "boolean": return w.u8(v ? 0xc3 : 0xc2);
    case "number":
      if (Number.isSafeInteger(v)) return writeInt(w, v);
      return w.f64(v);
    case "bigint": return writeInt(w, v);
    case "string": return writeStr(w, v);
    default: break;
  }
  if (v instanceof F64) return w.f64(v.value);
  if (v instanceof Float64Array) {
    arrayHeader(w, v.length);
    for (const x of v) w.f64(x);
    return undefined;
  }
  if (v instanceof Uint8Array) return writeBin(w, v);
  if (v instanceof ArrayBuffer) return writeBin(w, new Uint8Array(v));
  if (Array.isArray(v)) {
    arrayHeader(w, v.length);
    for (const x of v) write(w, x, depth + 1);
    return undefined;
  }
  if (v instanceof Map) {
    mapHeader(w, v.size);
    for (const [k, x] of v) {
      if (typeof k !== "string") throw new MsgpackError("map keys must be strings");
      writeStr(w, k);
      write(w, x, depth + 1);
    }
    return undefined;
  }
  if (typeof v === "object") {
    const keys = Object.keys(v);
    mapHeader(w, keys.length);
    for (const k of keys) {
      writeStr(w, k);
      write(w, v[k], depth + 1);
    }
    return undefined;
  }
  throw new MsgpackError(`cannot encode a ${typeof v}`);
}

export function encode(value) {
  const w = new Writer();
  write(w, value, 0);
  return w.result();
}

// The pieces the envelope writer needs to lay out a map by hand (the tag goes last, unencoded).
export function encodeParts(writeFn) {
  const w = new Writer();
  writeFn({
    mapHeader: (n) => mapHeader(w, n),
    str: (s) => writeStr(w, s),
    value: (v) => write(w, v, 0),
    raw: (b) => w.bytes(b),
  });
  return w.result();
}

class Reader {
  constructor(bytes, limits) {
    this.b = bytes;
    this.view = new DataView(bytes.buffer, bytes.byteOffset, bytes.byteLength);
    this.i = 0;
    this.limits = limits;
  }

  need(k) {
    if (this.i + k > this.b.length) throw new MsgpackError(`truncated message (${this.b.length} bytes)`);
  }

  u8() { this.need(1); return this.b[this.i++]; }
  u16() { this.need(2); const x = this.view.getUint16(this.i); this.i += 2; return x; }
  u32() { this.need(4); const x = this.view.getUint32(this.i); this.i += 4; return x; }

  str(n) {
    this.need(n);
    if (n > this.limits.maxString * 4) throw new MsgpackError(`string of ${n} bytes exceeds the limit`);
    const s = utf8d.decode(this.b.subarray(this.i, this.i + n));
    this.i += n;
    return s;
  }

  bin(n) {
    this.need(n);
    const out = this.b.slice(this.i, this.i + n);
    this.i += n;
    return out;
  }

  count(n, what) {
    // each entry takes at least one byte: a declared length longer than the rest is a lie
    if (n > this.b.length - this.i) throw new MsgpackError(`truncated ${what} (declares ${n} entries)`);
    if (n > this.limits.maxList) throw new MsgpackError(`${what} of ${n} entries exceeds the limit`);
    return n;
  }

  int64(signed) {
    this.need(8);
    const x = signed ? this.view.getBigInt64(this.i) : this.view.getBigUint64(this.i);
    this.i += 8;
    if (x >= BigInt(Number.MIN_SAFE_INTEGER) && x <= BigInt(Number.MAX_SAFE_INTEGER)) return Number(x);
    return x;
  }

  array(n, depth) {
    this.count(n, "array");
    const out = new Array(n);
    for (let k = 0; k < n; k++) out[k] = this.value(depth + 1);
    return out;
  }

  map(n, depth) {
    this.count(n * 2, "map");
    const out = {};
    for (let k = 0; k < n; k++) {
      const key = this.value(depth + 1);
      if (typeof key !== "string") throw new MsgpackError("map keys must be strings");
      if (Object.prototype.hasOwnProperty.call(out, key)) throw new MsgpackError(`duplicate map key ${key}`);
      Object.defineProperty(out, key, { value: this.value(depth + 1), enumerable: true, writable: true });
    }
    return out;
  }

  value(depth = 0) {
    if (depth > 32) throw new MsgpackError("value nested too deeply");
    const t = this.u8();
    if (t < 0x80) return t;
    if (t < 0x90) return this.map(t & 0x0f, depth);
    if (t < 0xa0) return this.array(t & 0x0f, depth);
    if (t < 0xc0) return this.str(t & 0x1f);
    if (t >= 0xe0) return t - 0x100;
    switch (t) {
      case 0xc0: return null;
      case 0xc2: return false;
      case 0xc3: return true;
      case 0xc4: return this.bin(this.u8());
      case 0xc5: return this.bin(this.u16());
      case 0xc6: return this.bin(this.u32());
      case 0xca: { this.need(4); const x = this.view.getFloat32(this.i); this.i += 4; return x; }
      case 0xcb: { this.need(8); const x = this.view.getFloat64(this.i); this.i += 8; return x; }
      case 0xcc: return this.u8();
      case 0xcd: return this.u16();
      case 0xce: return this.u32();
      case 0xcf: return this.int64(false);
      case 0xd0: { const x = this.u8(); return x > 0x7f ? x - 0x100 : x; }
      case 0xd1: { const x = this.u16(); return x > 0x7fff ? x - 0x10000 : x; }
      case 0xd2: { this.need(4); const x = this.view.getInt32(this.i); this.i += 4; return x; }
      case 0xd3: return this.int64(true);
      case 0xd9: return this.str(this.u8());
      case 0xda: return this.str(this.u16());
      case 0xdb: return this.str(this.u32());
      case 0xdc: return this.array(this.u16(), depth);
      case 0xdd: return this.array(this.u32(), depth);
      case 0xde: return this.map(this.u16(), depth);
      case 0xdf: return this.map(this.u32(), depth);
      default: throw new MsgpackError(`msgpack type 0x${t.toString(16)} is not used by this protocol`);
    }
  }
}

export const DEFAULT_DECODE_LIMITS = { maxString: 256, maxList: 4096 };

export function decode(bytes, limits = DEFAULT_DECODE_LIMITS) {
  const b = bytes instanceof Uint8Array ? bytes : new Uint8Array(bytes);
  const r = new Reader(b, limits);
  const v = r.value();
  if (r.i !== b.length) throw new MsgpackError("trailing bytes after the message");
  return v;
}
