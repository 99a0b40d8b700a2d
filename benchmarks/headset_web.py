"""Headset page benchmark (issue 10): the WebXR page in headless Chromium against the real edge service
on loopback, with its scripted pose source standing in for the Quest and Chromium's fake camera for the
passthrough feed.

    .venv/bin/python benchmarks/headset_web.py            # about 60 s
    .venv/bin/python benchmarks/headset_web.py --quick    # shorter runs

Figures:
- pose messages per second the page sustains: the scripted source asked for R samples/s (72 = the
  Quest's display rate, then far above it); delivered = HeadsetPackets the edge's headset link took in
  per second; dropped = what the page's link gave up (queue overflow, poses gone stale before their
  turn); skipped = samples the source never made because the page's timers stalled for more than
  50 ms (an XR device drops such frames too). Without and with HMAC (SubtleCrypto signs every
  message): the unsigned run is the baseline, side by side.
- pose-to-edge latency p50/p99 on loopback: arrival at the edge (edge clock) minus the sample's time
  (page clock), with the page-edge clock offset measured directly (best of several round trips
  through the browser), so the figure does not depend on the edge's own clock estimate. Includes the
  page's queueing, msgpack encoding, HMAC, the socket and the edge's decode.
- camera frames per second and JPEG size at 640x480 (quality 0.7), the in-page encode time, and the
  age of an image when it reaches the edge (capture -> arrival).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from headset_web_support import BROWSER_ARGS, CHROMIUM, WebRig  # noqa: E402

from egoguide.hw.testing import wait_until  # noqa: E402
from egoguide.protocol import generate_key  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results" / "headset_web.json"
PAGE_CLOCK_JS = ("() => (BigInt(Math.round(performance.timeOrigin * 1000)) * 1000n"
                 " + BigInt(Math.round(performance.now() * 1e6))).toString()")


def pct(xs: list[float], q: float) -> float | None:
    return float(np.percentile(xs, q)) if xs else None


def page_offset(page: Any) -> tuple[int, int]:
    best = None
    for _ in range(12):
        a = time.monotonic_ns()
        p = int(page.evaluate(PAGE_CLOCK_JS))
        b = time.monotonic_ns()
        if best is None or b - a < best[1]:
            best = (p - (a + b) // 2, b - a)
    assert best is not None
    return best[0], best[1] // 2


def open_paired(browser: Any, rig: WebRig, query: str) -> Any:
    ctx = browser.new_context(permissions=["camera"])  # a fresh one: no token from an earlier run
    page = ctx.new_page()
    page.goto(rig.url(query))
    page.fill("#pair-code", rig.web.code)
    page.click("#pair-button")
    page.wait_for_function("() => document.body.dataset.link === 'open'", timeout=10000)
    return page


def pose_run(browser: Any, rig: WebRig, rate: int, seconds: float) -> dict[str, Any]:
    page = open_paired(browser, rig, f"?source=scripted&rate={rate}&camera=off")
    assert wait_until(lambda: rig.link.clock_synced, 5.0)
    time.sleep(0.5)
    off, unc = page_offset(page)
    js = "() => ({n: window.egoguide.source.count, skipped: window.egoguide.source.skipped, ...window.egoguide.link.stats})"
    s0, n0, t0 = page.evaluate(js), rig.link.stats.packets, time.monotonic_ns()
    mark = len(rig.web.transport.pose_times)
    time.sleep(seconds)
    s1, n1, t1 = page.evaluate(js), rig.link.stats.packets, time.monotonic_ns()
    dur = (t1 - t0) / 1e9
    times = list(rig.web.transport.pose_times)[mark:] if len(rig.web.transport.pose_times) < 4096 else \
        list(rig.web.transport.pose_times)
    lat = [(r - (t - off)) / 1e6 for r, t in times if t0 <= r <= t1]
    made = s1["n"] - s0["n"]
    dropped = (s1["posesDropped"] - s0["posesDropped"]) + (s1["posesStale"] - s0["posesStale"])
    page.context.close()
    assert wait_until(lambda: not rig.web.transport.connected(), 3.0)
    return {"rate_hz": rate, "generated_hz": made / dur, "delivered_hz": (n1 - n0) / dur,
            "page_dropped": dropped, "source_skipped": s1["skipped"] - s0["skipped"],
            "dropped_share": dropped / max(1, made), "latency_ms": {"p50": pct(lat, 50), "p99": pct(lat, 99),
                                                                     "n": len(lat)},
            "clock_probe_uncertainty_ms": unc / 1e6}


def camera_run(browser: Any, rig: WebRig, seconds: float) -> dict[str, Any]:
    page = open_paired(browser, rig, "?source=scripted")
    page.wait_for_function("() => window.egoguide.camera && window.egoguide.camera.stats.captured > 5",
                           timeout=10000)
    assert wait_until(lambda: rig.link.clock_synced, 5.0)
    off, _ = page_offset(page)
    sizes: list[int] = []
    enc: list[float] = []
    t0 = time.monotonic_ns()
    mark = len(rig.web.transport.image_times)
    c0 = page.evaluate("() => window.egoguide.camera.stats.captured")
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        st = page.evaluate("() => window.egoguide.camera.stats")
        sizes.append(st["bytes"])
        enc.append(st["encodeMs"])
        time.sleep(0.1)
    t1 = time.monotonic_ns()
    c1 = page.evaluate("() => window.egoguide.camera.stats.captured")
    arr = [(r, t) for r, t in list(rig.web.transport.image_times)[mark:] if t0 <= r <= t1]
    ages = [(r - (t - off)) / 1e6 for r, t in arr]
    imgs = [img for t, img in rig.link.images.snapshot()]
    jpeg = [len(i.data) for i in imgs if (i.width, i.height) == (640, 480)]
    page.context.close()
    dur = (t1 - t0) / 1e9
    return {"captured_hz": (c1 - c0) / dur, "delivered_hz": len(arr) / dur,
            "jpeg_bytes": {"p50": pct(jpeg, 50), "mean": float(np.mean(jpeg)) if jpeg else None, "n": len(jpeg)},
            "encode_ms": {"p50": pct(enc, 50), "p99": pct(enc, 99)},
            "age_at_edge_ms": {"p50": pct(ages, 50), "p99": pct(ages, 99), "n": len(ages)},
            "size": "640x480", "quality": rig.cfg.web.camera_quality}


def table(res: dict[str, Any]) -> str:
    def f(x: float | None, d: int = 1) -> str:
        return "-" if x is None else f"{x:.{d}f}"

    lines = ["pose messages (scripted source -> edge headset link), headless Chromium, loopback",
             f"{'HMAC':6} {'asked Hz':>9} {'edge got Hz':>12} {'dropped':>8} {'skipped':>8} "
             f"{'latency p50 ms':>15} {'p99 ms':>8}"]
    for r in res["poses"]:
        lines.append(f"{'yes' if r['hmac'] else 'no':6} {r['rate_hz']:>9} "
                     f"{f(r['delivered_hz']):>12} {100 * r['dropped_share']:>7.2f}% {r['source_skipped']:>8} "
                     f"{f(r['latency_ms']['p50'], 2):>15} {f(r['latency_ms']['p99'], 2):>8}")
    for hmac in (False, True):
        ok = [r["rate_hz"] for r in res["poses"] if r["hmac"] == hmac and r["dropped_share"] < 0.01
              and r["delivered_hz"] >= 0.97 * r["rate_hz"]]
        lines.append(f"sustained {'with' if hmac else 'without'} HMAC: {max(ok) if ok else '-'} poses/s "
                     "(the highest rate asked that arrived whole, under 1 % dropped)")
    c = res["camera"]
    lines += ["", "camera (Chromium fake device, 30 fps) -> JPEG in the page -> edge",
              f"  captured {f(c['captured_hz'])} fps, reached the edge {f(c['delivered_hz'])} fps at {c['size']}, "
              f"quality {c['quality']}",
              f"  JPEG size p50 {f((c['jpeg_bytes']['p50'] or 0) / 1024)} KiB (mean {f((c['jpeg_bytes']['mean'] or 0) / 1024)} "
              f"KiB), in-page encode p50 {f(c['encode_ms']['p50'])} ms / p99 {f(c['encode_ms']['p99'])} ms",
              f"  image age at the edge (capture -> arrival) p50 {f(c['age_at_edge_ms']['p50'])} ms, "
              f"p99 {f(c['age_at_edge_ms']['p99'])} ms"]
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    from playwright.sync_api import sync_playwright

    secs = 2.0 if args.quick else 4.0
    rates = [72, 1000, 2000, 4000] if not args.quick else [72, 1000]
    res: dict[str, Any] = {"machine": platform.machine(), "python": platform.python_version(), "poses": []}
    with tempfile.TemporaryDirectory() as tmp, sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=BROWSER_ARGS)
        res["chromium"] = browser.version
        for hmac in (False, True):
            key = generate_key(Path(tmp) / f"key{int(hmac)}") if hmac else None
            rig = WebRig(Path(tmp) / f"rig{int(hmac)}", key=key)
            try:
                for rate in rates:
                    r = pose_run(browser, rig, rate, secs)
                    r["hmac"] = hmac
                    res["poses"].append(r)
                    print(f"  poses hmac={hmac} rate={rate}: {r['delivered_hz']:.0f} Hz", flush=True)
            finally:
                rig.close()
        rig = WebRig(Path(tmp) / "cam")
        try:
            res["camera"] = camera_run(browser, rig, secs)
        finally:
            rig.close()
        browser.close()
    res["sustained_hz"] = {
        "plain": max([r["rate_hz"] for r in res["poses"] if not r["hmac"] and r["dropped_share"] < 0.01
                      and r["delivered_hz"] >= 0.97 * r["rate_hz"]], default=None),
        "hmac": max([r["rate_hz"] for r in res["poses"] if r["hmac"] and r["dropped_share"] < 0.01
                     and r["delivered_hz"] >= 0.97 * r["rate_hz"]], default=None)}
    try:
        res["load_average"] = list(os.getloadavg())  # a shared machine's figures depend on it
    except OSError:
        pass
    print(table(res))
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(res, indent=2))
    print(f"wrote {RESULTS}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
