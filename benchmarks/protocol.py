"""Protocol benchmarks (issue 2): codec vs bare msgpack, HMAC cost, one-way latency over UDP (and LCM
udpm inside the private namespace), clock-sync accuracy against a simulated peer.

    scripts/netns .venv/bin/python benchmarks/protocol.py      # all parts (LCM needs the namespace)
    .venv/bin/python benchmarks/protocol.py --quick            # shorter runs

Prints a table and writes benchmarks/results/protocol.json. No part sends anything off loopback.
"""

from __future__ import annotations

import argparse
import hashlib
import hmac
import json
import os
import platform
import sys
import time
from pathlib import Path

import cv2
import msgpack
import numpy as np

from egoguide.protocol import EdgeFrame, Image, Pose, decode_envelope, encode
from egoguide.protocol.clocksync import ClockSyncEstimator, TimeSyncClient
from egoguide.protocol.transport import open_transport

RESULTS = Path(__file__).resolve().parent / "results" / "protocol.json"
KEY = bytes(range(32))


# -- inputs --------------------------------------------------------------------------------------------
def camera_like_jpeg(seed: int, target: int = 40_000, w: int = 640, h: int = 480) -> bytes:
    """A real 640x480 JPEG, smooth structure plus sensor-like noise, at the quality nearest ``target`` B."""
    g = np.random.default_rng(seed)
    small = (g.random((h // 8, w // 8, 3)) * 255).astype(np.uint8)
    img = cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC).astype(np.float32)
    img = np.clip(img + g.normal(0, 8, img.shape), 0, 255).astype(np.uint8)
    best = b""
    lo, hi = 5, 100
    while lo <= hi:  # JPEG size grows with quality: bisect
        q = (lo + hi) // 2
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, q])
        assert ok
        data = buf.tobytes()
        if not best or abs(len(data) - target) < abs(len(best) - target):
            best = data
        if len(data) < target:
            lo = q + 1
        else:
            hi = q - 1
    return best


def edge_frame(wrist: bytes, head: bytes, index: int = 1) -> EdgeFrame:
    pose = Pose((0.3, 1.1, 0.25), (0.0, 0.0, 0.0, 1.0))
    return EdgeFrame(index=index, t_ns=time.monotonic_ns(), wrist_image=Image(wrist, 640, 480),
                     head_image=Image(head, 640, 480), head_image_t_ns=1, wrist_pose=pose, head_pose=pose,
                     pose_t_ns=2, pairing_error_ns=3, gripper_width_m=0.04, encoder_raw=1000,
                     clock_offset_ns=250_000_000, clock_uncertainty_ns=500_000, recording=True, task="pour")


def rates(fns: dict, seconds: float, rounds: int = 5) -> dict:
    """Calls per second of each function, best of ``rounds`` slices taken in turn, so a busy
    neighbour on a shared machine slows every side alike and the best slice of each is comparable."""
    best = dict.fromkeys(fns, 0.0)
    for _ in range(rounds):
        for name, fn in fns.items():
            n = 0
            t0 = time.perf_counter()
            end = t0 + seconds / (rounds * len(fns))
            while True:
                for _ in range(10):
                    fn()
                n += 10
                t = time.perf_counter()
                if t >= end:
                    break
            best[name] = max(best[name], n / (t - t0))
    return best


# -- (a) codec ---------------------------------------------------------------------------------------------
def bench_codec(seconds: float) -> dict:
    wrist, head = camera_like_jpeg(1), camera_like_jpeg(2)
    frame = edge_frame(wrist, head)
    data = encode(frame, sender="edge-01", seq=1, t_ns=1, clock="edge")
    signed = encode(frame, KEY, sender="edge-01", seq=1, t_ns=1, clock="edge")
    # The same payload as bare msgpack: the envelope dict the codec builds, body included.
    payload = msgpack.unpackb(data, raw=False)

    def ours():
        decode_envelope(encode(frame, sender="edge-01", seq=1, t_ns=1, clock="edge"))

    def ours_hmac():
        decode_envelope(encode(frame, KEY, sender="edge-01", seq=1, t_ns=1, clock="edge"), KEY)

    def bare():
        msgpack.unpackb(msgpack.packb(payload, use_bin_type=True), raw=False)

    def tag():
        hmac.new(KEY, signed, hashlib.sha256).digest()

    r = rates({"bare": bare, "ours": ours, "hmac": ours_hmac, "tag": tag}, seconds)
    r_bare, r_ours, r_hmac, r_tag = r["bare"], r["ours"], r["hmac"], r["tag"]
    hmac_us = 1e6 / r_tag
    # At 20 Hz the edge signs each frame once and the workstation verifies it once.
    share = 2 * 20 * hmac_us / 1e6 * 100
    return {
        "jpeg_bytes": [len(wrist), len(head)], "message_bytes": len(data),
        "roundtrips_per_s": round(r_ours, 1), "msgpack_roundtrips_per_s": round(r_bare, 1),
        "ratio_to_msgpack": round(r_bare / r_ours, 3),
        "roundtrips_per_s_with_hmac": round(r_hmac, 1),
        "hmac_us_per_message": round(hmac_us, 2),
        "hmac_us_per_roundtrip_measured": round(1e6 / r_hmac - 1e6 / r_ours, 2),
        "hmac_core_share_at_20hz_pct": round(share, 4),
    }


# -- (b) latency -----------------------------------------------------------------------------------------
_RECEIVER = r"""
import json, sys, time
from egoguide.protocol.transport import open_transport
url, n, timeout = sys.argv[1], int(sys.argv[2]), float(sys.argv[3])
rx = open_transport(url, sender="rx", clock="mono")
port = rx.local_addr[1] if hasattr(rx, "local_addr") else 0
rx.recv(timeout=0.05)  # LCM: make sure the subscription is live before saying ready
print(json.dumps({"ready": port}), flush=True)
lat, end = [], time.monotonic() + timeout
while len(lat) < n and time.monotonic() < end:
    r = rx.recv(timeout=0.2)
    if r is not None and r.msg.index >= 0:
        lat.append(time.monotonic_ns() - r.env.t_ns)
print(json.dumps({"lat": lat, "stats": rx.stats.as_dict()}), flush=True)
"""


def bench_latency(url_rx: str, url_tx_of, n: int, hz: float = 20.0, size: int = 100_000) -> dict:
    """Send ``n`` ~``size``-byte EdgeFrames at ``hz`` to a receiver in another process (as edge and
    workstation are). Latency = the receiver holding the decoded message minus the sender's stamp at
    encode time, both on this host's monotonic clock."""
    import subprocess

    img = camera_like_jpeg(3, target=size - 600)
    child = subprocess.Popen([sys.executable, "-c", _RECEIVER, url_rx, str(n), str(n / hz + 10)],
                             stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout is not None
        port = json.loads(child.stdout.readline())["ready"]
        tx = open_transport(url_tx_of(port), sender="tx", clock="mono")
        sizes = []
        period = 1.0 / hz
        nxt = time.monotonic()
        for i in range(n):
            nxt += period
            sizes.append(tx.send(EdgeFrame(index=i, t_ns=0, wrist_image=Image(img, 640, 480))))
            time.sleep(max(0.0, nxt - time.monotonic()))
        out = json.loads(child.stdout.readline())
        child.wait(10)
    finally:
        if child.poll() is None:
            child.kill()
    datagrams = len(tx.fragmenter.split(b"\x80" * sizes[0])) if hasattr(tx, "fragmenter") else None
    tx.close()
    a = np.array(out["lat"], dtype=float) / 1e6
    return {
        "messages": n, "received": len(a), "message_bytes": sizes[0], "datagrams_per_message": datagrams,
        "p50_ms": round(float(np.percentile(a, 50)), 3) if len(a) else None,
        "p99_ms": round(float(np.percentile(a, 99)), 3) if len(a) else None,
        "max_ms": round(float(a.max()), 3) if len(a) else None,
        "receiver_stats": out["stats"],
    }


# -- (c) clock sync ------------------------------------------------------------------------------------------
def bench_clocksync(seeds: int, seconds: float) -> dict:
    """A simulated headset clock 250 ms ahead and 50 ppm fast; forward leg 2 + U(0, 8) ms, return leg
    2 + Exp(2 ms) capped at 8 ms (so 2-10 ms, asymmetric). Requests follow TimeSyncClient's default
    schedule (fast_hz for fast_count samples, then slow_hz). The error is checked every 10 ms of local time from
    5 s on, as a 100 Hz consumer (the edge pairing frames) would query it."""
    kw = TimeSyncClient.__init__.__kwdefaults__
    fast_s, slow_s, fast_n = 1e9 / kw["fast_hz"], 1e9 / kw["slow_hz"], kw["fast_count"]
    errs, inside, final_skew = [], [], []
    recovery = []
    for seed in range(seeds):
        g = np.random.default_rng(seed)
        off, skew = 250e6, 50e-6
        est = ClockSyncEstimator()
        t0 = 1e12
        t = t0
        samples = 0
        step_at = t0 + seconds * 0.6e9 if seed % 2 else None
        stepped_t = None
        q = t0 + 5e9
        while t < t0 + seconds * 1e9:
            interval = fast_s if samples < fast_n else slow_s
            if step_at and stepped_t is None and t >= step_at:
                off += 1e9
                stepped_t = t
                samples = 0  # the client goes back to its fast rate after a step (TimeSyncClient does)
            fwd = 2e6 + g.uniform(0, 8e6)
            back = 2e6 + min(g.exponential(2e6), 8e6)
            t2 = (t + fwd) * (1 + skew) + off
            t3 = t2 + g.uniform(50e3, 300e3)
            t4 = t + fwd + (t3 - t2) / (1 + skew) + back
            est.add(int(t), int(t2), int(t3), int(t4))
            samples += 1
            nxt = t + interval
            while q < nxt:
                truth = q * skew + off
                e = abs(est.offset_at(int(q)) - truth)
                if stepped_t is None:
                    errs.append(e)
                    inside.append(e <= est.uncertainty_at(int(q)))
                elif not recovery or recovery[-1][0] != seed:
                    if e < 1e6:
                        recovery.append((seed, (q - stepped_t) / 1e9))
                q += 1e7
            t = nxt
        final_skew.append(est.skew_ppm)
    a = np.array(errs) / 1e6
    return {
        "seeds": seeds, "seconds": seconds, "queries": len(a),
        "schedule": f"{kw['fast_hz']:g} Hz x {fast_n}, then {kw['slow_hz']:g} Hz",
        "p50_error_ms": round(float(np.percentile(a, 50)), 4),
        "p99_error_ms": round(float(np.percentile(a, 99)), 4),
        "max_error_ms": round(float(a.max()), 4),
        "within_uncertainty_pct": round(100 * float(np.mean(inside)), 2),
        "skew_ppm_estimates": [round(s, 1) for s in final_skew],
        "step_1s_recovery_s": [round(r, 2) for _, r in recovery],
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="shorter runs (noisier figures)")
    args = ap.parse_args(argv)
    q = args.quick
    in_netns = os.environ.get("EGOGUIDE_IN_NETNS") == "1"
    res: dict = {"python": sys.version.split()[0], "machine": platform.machine(), "cpus": os.cpu_count(),
                 "in_netns": in_netns}
    t_start = time.monotonic()
    res["codec"] = bench_codec(2.0 if q else 8.0)
    n = 60 if q else 200
    res["udp"] = bench_latency("udp://?bind=127.0.0.1:0", lambda port: f"udp://127.0.0.1:{port}", n)
    if in_netns:
        url = "udpm://239.255.76.67:7667?ttl=0"
        res["lcm_udpm"] = bench_latency(url, lambda port: url, n)
    else:
        res["lcm_udpm"] = "skipped: needs scripts/netns"
    res["clocksync"] = bench_clocksync(3 if q else 10, 30.0 if q else 60.0)
    res["runtime_s"] = round(time.monotonic() - t_start, 1)
    res["load_average_1min"] = round(os.getloadavg()[0], 2)  # other work on the machine skews p99

    c, u, lc, cs = res["codec"], res["udp"], res["lcm_udpm"], res["clocksync"]
    rows = [
        (f"codec: EdgeFrame 2x{sum(c['jpeg_bytes']) // 2000} KB JPEG, encode+decode",
         f"{c['roundtrips_per_s']:.0f} /s", ""),
        ("  bare msgpack packb+unpackb, same payload", f"{c['msgpack_roundtrips_per_s']:.0f} /s", ""),
        ("  ratio codec / msgpack (time)", f"{c['ratio_to_msgpack']:.2f}x", "<= 1.5x"),
        (f"HMAC-SHA256 per message ({c['message_bytes']} B)", f"{c['hmac_us_per_message']:.1f} us", ""),
        ("  share of one core at 20 Hz (sign + verify)", f"{c['hmac_core_share_at_20hz_pct']:.3f} %", "< 1 %"),
        ("UDP loopback 100 KB @20 Hz, one-way p50", f"{u['p50_ms']:.3f} ms", ""),
        (f"  p99 ({u['received']}/{u['messages']} received, {u['datagrams_per_message']} datagrams each)",
         f"{u['p99_ms']:.3f} ms",
         "<= 2 ms"),
    ]
    if isinstance(lc, dict):
        rows += [("LCM udpm 100 KB @20 Hz, one-way p50", f"{lc['p50_ms']:.3f} ms", ""),
                 (f"  p99 ({lc['received']}/{lc['messages']} received)", f"{lc['p99_ms']:.3f} ms", "")]
    else:
        rows.append(("LCM udpm latency", lc, ""))
    rows += [
        ("clock sync (250 ms, 50 ppm, 2-10 ms asym.) p50 err", f"{cs['p50_error_ms']:.3f} ms", ""),
        ("  p99 error after 5 s", f"{cs['p99_error_ms']:.3f} ms", "<= 1 ms"),
        ("  error within reported uncertainty", f"{cs['within_uncertainty_pct']:.1f} %", ""),
        ("  recovery after a 1 s step (to < 1 ms)",
         ", ".join(f"{r:.1f}" for r in cs["step_1s_recovery_s"]) + " s", ""),
    ]
    w = max(len(r[0]) for r in rows)
    print(f"{'benchmark':<{w}}  {'result':>14}  goal")
    for name, val, goal in rows:
        print(f"{name:<{w}}  {val:>14}  {goal}")
    print(f"(runtime {res['runtime_s']} s; 1-min load average {res['load_average_1min']} on {res['cpus']} CPUs)")
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(res, indent=2) + "\n")
    print(f"wrote {RESULTS}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
