"""Edge benchmark (issue 3): the emulated rig, end to end, as real processes on loopback.

    .venv/bin/python benchmarks/edge.py            # about 80 s
    .venv/bin/python benchmarks/edge.py --quick    # shorter runs

Three processes per condition: the headset emulator (72 Hz, 250 ms clock offset, 50 ppm skew, 1 ms
latency + uniform 0..3 ms jitter each way, loss as given), the serial encoder emulator on a pty, and
``egoguide edge run`` with the synthetic 640x480 camera at 20 Hz. This script is the workstation: it
receives the EdgeFrames and compares them with the emulator's ground truth (its clock parameters and
trajectory, from its truth file).

Figures, per condition:
- pairing error |pose_t - t| p50/p99 (goal at 0 % loss: p99 <= 7 ms, half a 72 Hz period);
- timing error of the interpolated wrist pose against the true trajectory: the time shift tau with
  p_est ~= p_true(t + tau), tau = v.(p_est - p_true)/|v|^2, over frames where the hand moves faster
  than 5 cm/s (goal p99 <= 1 ms), plus the position error;
- share of frames validly paired within 20 ms (goal at 5 % loss: >= 99 %);
- share of frames with a head image within 20 ms, and that image's time offset |head_image_t - t|;
- per-frame edge cost (JPEG 640x480 + merge + send, measured inside the edge) and capture-to-send
  latency (capture time to the socket send, inside the edge; also capture to our receive) p99
  (goals 10 / 15 ms on this machine; a Pi is slower). The merge delay (merge_delay_ms, 60 ms at most,
  early release once the sample after the frame and its nearest head image are in) adds to the latter
  by design: frames wait for late head samples and images.
Conditions: head images at 72 Hz (one per packet) and at 36 Hz (every other packet: the nearest image
is often the one after the frame), at 0 % and 5 % loss. The baseline run side by side is the same rig
with ``merge_delay_ms = 0`` (merge each frame at once): what the delay buys in pairing and head images,
and what it costs in latency. If benchmarks/results/edge.baseline.json exists (the results of an
earlier version), its figures are printed next to these.

Camera CPU per frame, MJPG passthrough vs decode + re-encode (issue 16): ``V4L2Camera`` on the emulated
MJPG capture device (``emulated-v4l2://``, the backend's own code; its JPEGs are encoded up front, so
the emulator costs nothing per frame) and the edge's ``JpegEncoder.encode_frame``, side by side in this
process: the camera's JPEG sent as it is, against OpenCV decoding the buffer (``raw=0``, what every
frame cost before) and the edge encoding it again at q80. Thread CPU time, 640x480.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from egoguide.hw.emulate import write_rig_config
from egoguide.hw.headset import Trajectory
from egoguide.hw.testing import EGOGUIDE, RigPorts
from egoguide.protocol import EdgeFrame, Missing
from egoguide.protocol.transport import open_transport

RESULTS = Path(__file__).resolve().parent / "results" / "edge.json"
BASELINE = RESULTS.with_name("edge.baseline.json")


def pct(xs, q):
    return float(np.percentile(np.asarray(xs, dtype=float), q)) if len(xs) else float("nan")


def run_condition(name: str, loss: float, merge_delay_ms: float, head_image_hz: float, warmup_s: float,
                  measure_s: float, workdir: Path) -> dict[str, Any]:
    d = workdir / name
    d.mkdir(parents=True)
    rig = RigPorts.free()
    hs, guid, ws = rig.headset, rig.guidance, rig.workstation
    cfg = write_rig_config(d, ("127.0.0.1", ws), rig.as_dict(), "synthetic://?width=640&height=480&fps=20",
                           str(d / "metrics.json"), extra=f"\n[merge]\nmerge_delay_ms = {merge_delay_ms}\n")
    listener = open_transport(f"udp://?bind=127.0.0.1:{ws}")
    link = d / "encoder.tty"
    env = dict(os.environ)
    env.pop("NOTIFY_SOCKET", None)
    procs = []
    logs = []

    def spawn(tag, argv):
        f = open(d / f"{tag}.log", "wb")
        logs.append(f)
        p = subprocess.Popen(EGOGUIDE + argv, stdout=f, stderr=subprocess.STDOUT, env=env)
        procs.append((tag, p))
        return p

    frames: list[tuple[EdgeFrame, int]] = []
    try:
        spawn("encoder", ["emulate", "encoder", "--link", str(link)])
        end = time.monotonic() + 10
        while not link.exists() and time.monotonic() < end:
            time.sleep(0.05)
        spawn("headset", ["emulate", "headset", "--edge", f"127.0.0.1:{hs}", "--bind", f"127.0.0.1:{guid}",
                          "--offset-ms", "250", "--skew-ppm", "50", "--latency-ms", "1", "--jitter-ms", "3",
                          "--loss", str(loss), "--recording", "on", "--quiet", "--head-image-hz", str(head_image_hz),
                          "--truth-file", str(d / "truth.json")])
        spawn("edge", ["edge", "run", "--config", str(cfg)])
        t_start = time.monotonic()
        while time.monotonic() - t_start < warmup_s + measure_s:
            r = listener.recv(timeout=0.5)
            if r is not None and isinstance(r.msg, EdgeFrame) and time.monotonic() - t_start >= warmup_s:
                frames.append((r.msg, r.recv_t_ns))
    finally:
        for _tag, p in procs[::-1]:  # the edge first, so it writes its metrics with its devices still up
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
        for f in logs:
            f.close()
        listener.close()
    truth = json.loads((d / "truth.json").read_text())
    metrics = json.loads((d / "metrics.json").read_text())
    return analyse(name, loss, merge_delay_ms, head_image_hz, frames, truth, metrics)


def analyse(name, loss, merge_delay_ms, head_image_hz, frames, truth, metrics) -> dict[str, Any]:
    traj = Trajectory(truth["seed"])
    anchor, off, skew = truth["anchor_mono_ns"], truth["offset_ns"], truth["skew_ppm"]
    n = len(frames)
    paired = [f for f, _ in frames if not f.missing & Missing.HEADSET_UNSYNCED]
    pair_err = [abs(f.pairing_error_ns) / 1e6 for f in paired]
    tau, pos_err = [], []
    for f in paired:
        if f.wrist_pose is None:
            continue
        t_h = (f.t_ns + off + (f.t_ns - anchor) * skew * 1e-6) / 1e9  # the emulator's (step-free) clock
        p_true, _ = traj.wrist(t_h)
        v = traj.wrist_velocity(t_h)
        e = np.asarray(f.wrist_pose.position) - p_true
        pos_err.append(float(np.linalg.norm(e)) * 1e3)
        sp = float(np.dot(v, v))
        if sp > 0.05**2:
            tau.append(abs(float(np.dot(v, e)) / sp) * 1e3)
    recv_lat = [(rt - f.t_ns) / 1e6 for f, rt in frames if f.wrist_image is not None]
    img_err = [abs(f.head_image_t_ns - f.t_ns) / 1e6 for f, _ in frames if f.head_image is not None]
    gaps = [(b.t_ns - a.t_ns) / 1e6 for (a, _), (b, _) in zip(frames, frames[1:], strict=False)]
    in_order = all(b.index > a.index for (a, _), (b, _) in zip(frames, frames[1:], strict=False))
    # the edge's clock estimate in each frame against the emulator's true offset at that instant
    clock_err = [abs(f.clock_offset_ns - (off + (f.t_ns - anchor) * skew * 1e-6)) / 1e6 for f, _ in frames
                 if not f.missing & Missing.CLOCK_UNSYNCED]
    m = metrics
    return {
        "condition": name, "loss": loss, "merge_delay_ms": merge_delay_ms, "head_image_hz": head_image_hz,
        "frames": n, "fps": n / max(1e-9, (frames[-1][0].t_ns - frames[0][0].t_ns) / 1e9) if n > 1 else 0.0,
        "frame_gap_ms": {"p50": pct(gaps, 50), "p99": pct(gaps, 99)}, "in_order": in_order,
        "index_gaps": sum(b.index - a.index - 1 for (a, _), (b, _) in zip(frames, frames[1:], strict=False)),
        "pairing_error_ms": {"p50": pct(pair_err, 50), "p99": pct(pair_err, 99), "max": max(pair_err, default=None)},
        "pose_timing_error_ms": {"p50": pct(tau, 50), "p99": pct(tau, 99), "n": len(tau)},
        "pose_position_error_mm": {"p50": pct(pos_err, 50), "p99": pct(pos_err, 99)},
        "paired_share": len(paired) / n if n else 0.0,
        "complete_share": sum(1 for f, _ in frames if f.missing == 0) / n if n else 0.0,
        "head_image_share": len(img_err) / n if n else 0.0,
        "head_image_offset_ms": {"p50": pct(img_err, 50), "p99": pct(img_err, 99)},
        "edge_cost_ms": m["cost_ms"], "jpeg_ms": m["jpeg_ms"], "merge_ms": m["merge_ms"], "wait_ms": m["wait_ms"],
        "capture_to_send_ms": m["latency_ms"],
        "capture_to_receive_ms": {"p50": pct(recv_lat, 50), "p99": pct(recv_lat, 99)},
        "clock_offset_error_ms": {"p50": pct(clock_err, 50), "p99": pct(clock_err, 99)},
        "merge_counts": m["merge_counts"], "queue": m.get("queue", {}),
        "headset_counts": {k: m["headset"].get(k) for k in ("packets", "duplicates", "reordered", "clock_jumps",
                                                             "sync_replies")},
        "clock": m["headset"].get("clock", {}),
        "emulator_truth": {"offset_ns": off, "skew_ppm": skew},
    }


def strip(m: dict[str, Any]) -> dict[str, Any]:
    return {k: ({kk: vv for kk, vv in v.items() if kk != "values"} if isinstance(v, dict) else v) for k, v in m.items()}


def _f(v: Any, fmt: str) -> str:
    return "-" if v is None or (isinstance(v, float) and v != v) else format(v, fmt)


ROWS = [
    ("frames (fps)", lambda r: f"{r['frames']} ({r['fps']:.1f})"),
    ("frame gap p50 / p99, ms", lambda r: f"{_f(r.get('frame_gap_ms', {}).get('p50'), '.1f')} / "
                                          f"{_f(r.get('frame_gap_ms', {}).get('p99'), '.1f')}"),
    ("pairing error p50 / p99, ms", lambda r: f"{r['pairing_error_ms']['p50']:.2f} / {r['pairing_error_ms']['p99']:.2f}"),
    ("pose timing error p50 / p99, ms", lambda r: f"{r['pose_timing_error_ms']['p50']:.3f} / "
                                                  f"{r['pose_timing_error_ms']['p99']:.3f}"),
    ("pose position error p99, mm", lambda r: f"{r['pose_position_error_mm']['p99']:.3f}"),
    ("paired within 20 ms", lambda r: f"{100 * r['paired_share']:.2f} %"),
    ("with a head image (20 ms)", lambda r: _f(100 * r["head_image_share"], ".2f") + " %" if "head_image_share" in r
     else "-"),
    ("  its offset p50 / p99, ms", lambda r: f"{_f(r.get('head_image_offset_ms', {}).get('p50'), '.2f')} / "
                                             f"{_f(r.get('head_image_offset_ms', {}).get('p99'), '.2f')}"),
    ("frames with nothing missing", lambda r: f"{100 * r['complete_share']:.2f} %"),
    ("edge cost p50 / p99, ms", lambda r: f"{r['edge_cost_ms']['p50']:.2f} / {r['edge_cost_ms']['p99']:.2f}"),
    ("  of which JPEG 640x480 p50, ms", lambda r: f"{r['jpeg_ms']['p50']:.2f}"),
    ("queued p50 / p99, ms", lambda r: f"{r['wait_ms']['p50']:.2f} / {r['wait_ms']['p99']:.2f}"),
    ("  released early / at the delay / overflow", lambda r: "/".join(str(r["queue"].get(k, "-")) for k in
                                                                      ("early", "due", "overflow")) if r.get("queue")
     else "-"),
    ("capture-to-send p50 / p99, ms", lambda r: f"{r['capture_to_send_ms']['p50']:.2f} / "
                                                f"{r['capture_to_send_ms']['p99']:.2f}"),
    ("capture-to-receive p99, ms", lambda r: f"{r['capture_to_receive_ms']['p99']:.2f}"),
    ("clock offset error p50 / p99, ms", lambda r: f"{r['clock_offset_error_ms']['p50']:.3f} / "
                                                   f"{r['clock_offset_error_ms']['p99']:.3f}"),
    ("skew estimate at the end, ppm (true 50)", lambda r: f"{r['clock'].get('skew_ppm', float('nan')):.1f}"),
]


def camera_cpu(frames: int = 200, width: int = 640, height: int = 480) -> dict[str, Any]:
    """CPU ms per frame of the edge's camera path (read + wire JPEG), both ways, interleaved in rounds."""
    import time

    from egoguide.hw.camera import JpegEncoder, open_camera

    url = f"emulated-v4l2://?width={width}&height={height}&fps=1000&fourcc=MJPG&quality=80"
    ways = {"passthrough": (url, True), "decode + re-encode": (url + "&raw=0", False)}
    cams = {k: open_camera(u) for k, (u, _) in ways.items()}
    encs = {k: JpegEncoder(80, passthrough=pt) for k, (_, pt) in ways.items()}
    spent = {k: 0.0 for k in ways}
    for c in cams.values():
        c.open()
    try:
        for _ in range(frames // 20):
            for k in ways:
                t0 = time.thread_time()
                for _ in range(20):
                    encs[k].encode_frame(cams[k].read())
                spent[k] += time.thread_time() - t0
    finally:
        for c in cams.values():
            c.close()
    n = (frames // 20) * 20
    out = {k: {"cpu_ms_per_frame": 1e3 * spent[k] / n, "passed_through": encs[k].passed,
               "encoded": encs[k].encoded} for k in ways}
    out["ratio"] = out["decode + re-encode"]["cpu_ms_per_frame"] / max(out["passthrough"]["cpu_ms_per_frame"], 1e-9)
    out["frames"], out["size"] = n, f"{width}x{height}"
    return out


def table(results: list[dict[str, Any]]) -> str:
    rows = [("", *[r["condition"] for r in results])] + [(name, *[fn(r) for r in results]) for name, fn in ROWS]
    widths = [max(len(str(row[i])) for row in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(str(c).ljust(w) for c, w in zip(row, widths, strict=True)) for row in rows]
    lines.insert(1, "-" * len(lines[0]))
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="shorter runs (about 70 s)")
    ap.add_argument("--camera-only", action="store_true", help="only the camera CPU comparison (seconds)")
    args = ap.parse_args()
    cam = camera_cpu(100 if args.quick else 400)
    print(f"camera path CPU per {cam['size']} frame: passthrough {cam['passthrough']['cpu_ms_per_frame']:.3f} ms, "
          f"decode + re-encode {cam['decode + re-encode']['cpu_ms_per_frame']:.3f} ms "
          f"({cam['ratio']:.1f}x), {cam['frames']} frames each\n")
    if args.camera_only:
        return 0
    warm, meas = (4.0, 8.0) if args.quick else (5.0, 20.0)
    # (label, loss, merge_delay_ms (None: the default), head images per second)
    conditions = [("loss 0 %", 0.0, None, 72.0), ("loss 5 %", 0.05, None, 72.0),
                  ("loss 0 %, merge at once (baseline)", 0.0, 0.0, 72.0),
                  ("36 Hz images, loss 0 %", 0.0, None, 36.0), ("36 Hz images, loss 5 %", 0.05, None, 36.0),
                  ("36 Hz images, loss 0 %, at once", 0.0, 0.0, 36.0)]
    from egoguide.edge.merge import MergeConfig

    default_delay = MergeConfig().merge_delay_ms
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="egoguide-bench-edge-") as tmp:
        results = [run_condition(f"c{i}", loss, default_delay if delay is None else delay, hz, warm, meas, Path(tmp))
                   | {"label": label} for i, (label, loss, delay, hz) in enumerate(conditions)]
    load_after = os.getloadavg()
    for r in results:
        r["condition"] = r.pop("label")
    print(table(results))
    print(f"\nload average (1, 5, 15 min) before {', '.join(f'{x:.2f}' for x in load_before)}; "
          f"after {', '.join(f'{x:.2f}' for x in load_after)} ({os.cpu_count()} cores)")
    r0, r5, base, i0, i5, ibase = results
    goals = {
        "pairing_p99_le_7ms_at_0_loss": r0["pairing_error_ms"]["p99"] <= 7.0,
        "pose_timing_p99_le_1ms_at_0_loss": r0["pose_timing_error_ms"]["p99"] <= 1.0,
        "paired_share_ge_99pct_at_5_loss": r5["paired_share"] >= 0.99,
        "edge_cost_p99_le_10ms": r0["edge_cost_ms"]["p99"] <= 10.0,
        # set before the merge delay existed; the delay adds up to merge_delay_ms by design
        "capture_to_send_p99_le_15ms": r0["capture_to_send_ms"]["p99"] <= 15.0,
    }
    print("\ngoals: " + ", ".join(f"{k}={'yes' if v else 'NO'}" for k, v in goals.items()))
    print(f"the merge delay ({default_delay:g} ms, early release) against merging at once: "
          f"pairing p99 {base['pairing_error_ms']['p99']:.2f} -> {r0['pairing_error_ms']['p99']:.2f} ms, "
          f"head images {100 * ibase['head_image_share']:.1f} -> {100 * i0['head_image_share']:.1f} % of frames "
          f"(36 Hz images), capture-to-send p99 {base['capture_to_send_ms']['p99']:.2f} -> "
          f"{r0['capture_to_send_ms']['p99']:.2f} ms")
    if BASELINE.exists():
        old = json.loads(BASELINE.read_text())
        by = {r["condition"]: r for r in old.get("results", [])}
        pairs = [(f"{c} (before)", by[c], f"{c} (now)", r) for c, r in (("loss 0 %", r0), ("loss 5 %", r5)) if c in by]
        if pairs:
            cols = []
            for a, ra, b, rb in pairs:
                cols += [ra | {"condition": a}, rb | {"condition": b}]
            print(f"\nagainst {BASELINE.name} (the edge before the merge delay: wait <= 12 ms for the next sample):")
            print(table(cols))
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps({
        "machine": {"python": platform.python_version(), "cpu": platform.processor() or platform.machine(),
                    "cores": os.cpu_count()},
        "load_average": {"before": load_before, "after": load_after},
        "setup": {"headset_hz": 72, "camera_hz": 20, "camera": "synthetic 640x480, JPEG q80", "offset_ms": 250,
                  "skew_ppm": 50, "latency_ms": 1, "jitter_ms": "uniform 0..3 each way", "warmup_s": warm,
                  "measure_s": meas, "merge_delay_ms": default_delay},
        "results": [strip(r) for r in results], "goals": goals, "camera_cpu": cam,
    }, indent=2, default=float))
    print(f"wrote {RESULTS}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
