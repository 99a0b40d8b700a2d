"""Store benchmarks (issue 4): can the workstation keep every frame, fast, and lose at most 0.5 s?

    .venv/bin/python benchmarks/store.py            # everything (about a minute)
    .venv/bin/python benchmarks/store.py --quick    # fewer frames and kill trials
    .venv/bin/python benchmarks/store.py --only ingest,kill

Figures (each stored under its name in benchmarks/results/store.json; figures not run keep their
previous entry):

- ``ingest``: sustained ingest of EdgeFrames carrying two 640×480 JPEG streams (wrist + head) into
  the store through the recorder (append-only log, a write per frame, fsync every 0.5 s), frames/s;
  side by side in the same run, the same JPEG bytes written with plain buffered file writes (the
  baseline) and the whole ingest path without sockets (protocol decode + LCM session log + recorder).
  Goal: >= 200 frames/s (10x the 20 Hz real time).
- ``finalise_filter``: finalising (index, fsync, rename) and filtering (missing modalities, length,
  jumps, blur and brightness of every image of both views) a 10 s episode: from cold (every JPEG
  decoded after the stop), and as the recorder does it at the real 20 Hz pace (image metrics computed
  while recording), measured from the stop to the decision. Goal: <= 1 s.
- ``recovery``: recovering a 1,000-frame log left by a crash, at the next start-up. Goal: <= 1 s.
- ``kill``: the daemon (a real subprocess) is sent SIGKILL at a random moment of an episode streamed
  at 20 Hz over UDP, 20 times; frames the edge had sent before the kill minus frames recovered.
  Goal: never more than 0.5 s (10 frames).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import random
import shutil
import signal
import sys
import tempfile
import threading
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from egoguide.hw.testing import EGOGUIDE, FRAME_NS, Scene, SceneConfig, ServiceProcess, free_udp_port
from egoguide.protocol import decode_envelope, encode
from egoguide.protocol.transport import open_transport
from egoguide.workstation.filters import FilterConfig, evaluate
from egoguide.workstation.ingest import Ingest
from egoguide.workstation.recorder import Recorder, RecorderConfig
from egoguide.workstation.sessionlog import SessionLog
from egoguide.workstation.store import Store, StoreConfig

RESULTS = Path(__file__).resolve().parent / "results" / "store.json"
W, H = 640, 480
STORE_CFG = StoreConfig(reserve_mb=1, min_free_mb=1)


def scene(n_pool: int = 16) -> Scene:
    return Scene(SceneConfig(width=W, height=H, pool=n_pool, quality=85))


def _tmp(base: Path, name: str) -> Path:
    p = base / name
    shutil.rmtree(p, ignore_errors=True)
    p.mkdir(parents=True)
    return p


# ---- ingest -------------------------------------------------------------------------------------

def fig_ingest(base: Path, quick: bool) -> dict[str, Any]:
    n = 600 if quick else 2000
    sc = scene()
    frames = [replace(f, recording=True) for f in sc.frames(n)]
    frame_bytes = np.mean([len(f.wrist_image.data) + len(f.head_image.data) for f in frames])

    # Baseline: the same JPEG bytes with plain buffered writes into one file.
    d = _tmp(base, "plain")
    t0 = time.perf_counter()
    with open(d / "plain.bin", "wb") as fh:
        for f in frames:
            fh.write(f.wrist_image.data)
            fh.write(f.head_image.data)
        fh.flush()
        os.fsync(fh.fileno())
    plain_s = time.perf_counter() - t0

    # The store through the recorder: one episode, the fsync thread running.
    d = _tmp(base, "store")
    store = Store(d, STORE_CFG)
    rec = Recorder(store, RecorderConfig(session="bench"), background=True)
    t0 = time.perf_counter()
    for k, f in enumerate(frames):
        rec.feed("edge-01", f, recv_t_ns=k * FRAME_NS)
    store.sync_all()
    store_s = time.perf_counter() - t0
    rec.end_all("stopped")
    rec.close()
    store.close()

    # The whole ingest path without sockets: decode each encoded envelope, log it, record it.
    datas = [encode(f, sender="edge-01", seq=k + 1, t_ns=f.t_ns, clock="edge") for k, f in enumerate(frames)]
    d = _tmp(base, "ingest")
    store = Store(d / "store", STORE_CFG)
    rec = Recorder(store, RecorderConfig(session="bench"), background=True)
    slog = SessionLog(d / "sessions", "bench")
    ing = Ingest(rec, session_log=slog)
    t0 = time.perf_counter()
    for k, data in enumerate(datas):
        env = decode_envelope(data)
        ing.handle(env, k * FRAME_NS, time.time(), data=data)
    store.sync_all()
    ingest_s = time.perf_counter() - t0
    rec.close()
    slog.close()
    store.close()
    fps_store, fps_plain, fps_ingest = n / store_s, n / plain_s, n / ingest_s
    return {
        "frames": n, "jpeg_bytes_per_frame": int(frame_bytes), "image": f"{W}x{H} x2 (wrist + head)",
        "store_fps": fps_store, "plain_write_fps": fps_plain, "ingest_path_fps": fps_ingest,
        "store_MBps": n * frame_bytes / store_s / 1e6, "plain_MBps": n * frame_bytes / plain_s / 1e6,
        "store_vs_plain": fps_store / fps_plain, "realtime_factor_store": fps_store / 20.0,
        "realtime_factor_ingest_path": fps_ingest / 20.0, "goal_fps": 200, "pass": fps_store >= 200 and fps_ingest >= 200,
    }


# ---- finalise + filter ----------------------------------------------------------------------------

def fig_finalise_filter(base: Path, quick: bool) -> dict[str, Any]:
    """Cold: finalise + filter from scratch (every JPEG decoded after the stop). Live: the recorder at
    the real 20 Hz pace computes the image metrics while recording; measured from the frame that stops
    the episode to the accept/reject decision — what the demonstrator waits for."""
    trials = 3 if quick else 5
    sc = scene()
    frames = list(sc.frames(201))  # 10 s at 20 Hz (+ the frame that stops it)
    fin, filt = [], []
    for t in range(trials):
        d = _tmp(base, f"fin{t}")
        store = Store(d, STORE_CFG)
        w = store.open_episode({"id": f"ep{t}", "rig": "r", "task": "t", "session": "s"})
        for k, f in enumerate(frames[:200]):
            w.append(f, k)
        t0 = time.perf_counter()
        row = store.finalize(w, {"reason": "stopped", "wall_time": time.time()})
        t1 = time.perf_counter()
        with store.load_episode(row.id) as ep:
            dec = evaluate(ep, FilterConfig(), cache_dir=store.metrics_dir)
        t2 = time.perf_counter()
        assert dec.accepted, dec.reasons
        fin.append(t1 - t0)
        filt.append(t2 - t1)
        store.close()
    total = [a + b for a, b in zip(fin, filt, strict=True)]

    n_live = 100 if quick else 200
    d = _tmp(base, "live")
    store = Store(d, STORE_CFG)
    decided = threading.Event()
    rec = Recorder(store, RecorderConfig(session="s"),
                   on_event=lambda rig, ev: decided.set() if ev.event in ("accepted", "rejected") else None)
    t_start = time.perf_counter()
    for k, f in enumerate(frames[:n_live]):
        rec.feed("r", replace(f, recording=True), recv_t_ns=k * FRAME_NS)
        time.sleep(max(0.0, t_start + (k + 1) * FRAME_NS / 1e9 - time.perf_counter()))
    t0 = time.perf_counter()
    rec.feed("r", replace(frames[n_live], recording=False), recv_t_ns=n_live * FRAME_NS)
    decided.wait(30)
    live_s = time.perf_counter() - t0
    rec.close()
    store.close()
    return {"frames": 200, "image": f"{W}x{H} x2", "trials": trials, "finalise_s_median": float(np.median(fin)),
            "filter_s_median": float(np.median(filt)), "cold_total_s_median": float(np.median(total)),
            "cold_total_s_max": float(max(total)), "live_frames": n_live, "live_stop_to_decision_s": live_s,
            "goal_s": 1.0, "pass": live_s <= 1.0 and float(np.median(total)) <= 1.0}


# ---- recovery ---------------------------------------------------------------------------------------

def fig_recovery(base: Path, quick: bool) -> dict[str, Any]:
    sc = scene()
    frames = list(sc.frames(1000))
    times = []
    for t in range(2 if quick else 3):
        d = _tmp(base, f"rec{t}")
        store = Store(d, STORE_CFG)
        w = store.open_episode({"id": f"crashed{t}", "rig": "r", "task": "t", "session": "s"})
        for k, f in enumerate(frames):
            w.append(f, k)
        os.close(w.fd)  # the process dies here
        store.catalog.close()
        size = w.path.stat().st_size
        t0 = time.perf_counter()
        s2 = Store(d, STORE_CFG)
        dt = time.perf_counter() - t0
        [rep] = s2.status.recovered
        assert rep.frames == 1000 and rep.kept
        times.append(dt)
        s2.close()
    return {"frames": 1000, "log_MB": size / 1e6, "recover_s_median": float(np.median(times)),
            "recover_s_max": float(max(times)), "goal_s": 1.0, "pass": max(times) <= 1.0,
            "note": "the log is in the page cache, as after a process crash (not after a power cut)"}


# ---- kill -9 ----------------------------------------------------------------------------------------

def fig_kill(base: Path, quick: bool) -> dict[str, Any]:
    trials = 5 if quick else 20
    rnd = random.Random(2024)
    sc = Scene(SceneConfig(width=W, height=H, pool=8))
    frames = list(sc.frames(80))
    lost_all, kept_all = [], []
    for t in range(trials):
        d = _tmp(base, f"kill{t}")
        port = free_udp_port()
        cfg = d / "ws.toml"
        cfg.write_text(f'[workstation]\nstate_dir = "{d}"\n[ingest]\nurls = ["udp://?bind=127.0.0.1:{port}"]\n'
                       f'clock_sync = false\n[recorder]\nsession = "k{t}"\n[store]\nreserve_mb = 1.0\n'
                       f'min_free_mb = 1.0\n')
        p = ServiceProcess(EGOGUIDE + ["workstation", "run", "--config", str(cfg)], d, "daemon")
        try:
            p.wait_ready(20)
            edge = open_transport(f"udp://127.0.0.1:{port}?bind=127.0.0.1:0", sender="edge-01", clock="edge")
            sent_at: list[float] = []
            stop = threading.Event()

            def stream(edge=edge, sent_at=sent_at, stop=stop) -> None:
                for f in frames:
                    if stop.is_set():
                        return
                    edge.send(replace(f, recording=True))
                    sent_at.append(time.monotonic())
                    time.sleep(FRAME_NS / 1e9)

            th = threading.Thread(target=stream)
            th.start()
            time.sleep(0.6 + rnd.random() * 2.0)
            os.kill(p.pid, signal.SIGKILL)
            killed = time.monotonic()
            p.proc.wait(timeout=10)
            stop.set()
            th.join()
            edge.close()
        finally:
            p.close()
        sent_before = sum(1 for x in sent_at if x < killed)
        store = Store(d / "store", STORE_CFG)
        [rep] = store.status.recovered or [None]
        kept = rep.frames if rep is not None else 0
        store.close()
        lost_all.append(sent_before - kept)
        kept_all.append(kept)
    worst = max(lost_all)
    return {"trials": trials, "frames_lost": lost_all, "frames_kept": kept_all, "max_lost_frames": worst,
            "max_lost_s": worst * FRAME_NS / 1e9, "goal_s": 0.5, "pass": worst * FRAME_NS / 1e9 <= 0.5,
            "note": "lost = frames the edge sent before SIGKILL minus frames recovered at the next start"}


FIGURES = {"ingest": fig_ingest, "finalise_filter": fig_finalise_filter, "recovery": fig_recovery, "kill": fig_kill}


def table(res: dict[str, Any]) -> str:
    rows = [("figure", "result", "goal", "ok")]
    if "ingest" in res:
        r = res["ingest"]
        rows += [
            ("ingest into the store (2x 640x480 JPEG)", f"{r['store_fps']:.0f} frames/s ({r['store_MBps']:.0f} MB/s)",
             ">= 200 frames/s", "yes" if r["store_fps"] >= 200 else "NO"),
            ("  plain buffered writes, same bytes", f"{r['plain_write_fps']:.0f} frames/s ({r['plain_MBps']:.0f} MB/s)",
             "baseline", ""),
            ("  store / plain", f"{r['store_vs_plain']:.2f}", "", ""),
            ("  decode + session log + store", f"{r['ingest_path_fps']:.0f} frames/s", ">= 200 frames/s",
             "yes" if r["ingest_path_fps"] >= 200 else "NO"),
        ]
    if "finalise_filter" in res:
        r = res["finalise_filter"]
        rows.append((f"stop -> decision, {r['live_frames'] / 20:.0f} s episode recorded at 20 Hz",
                     f"{r['live_stop_to_decision_s']:.3f} s", "<= 1 s",
                     "yes" if r["live_stop_to_decision_s"] <= 1 else "NO"))
        rows.append(("finalise + filter from cold, 10 s episode",
                     f"{r['cold_total_s_median']:.3f} s (max {r['cold_total_s_max']:.3f}; finalise "
                     f"{r['finalise_s_median']:.3f} + filter {r['filter_s_median']:.3f})", "<= 1 s",
                     "yes" if r["cold_total_s_median"] <= 1 else "NO"))
    if "recovery" in res:
        r = res["recovery"]
        rows.append(("recover a 1,000-frame log", f"{r['recover_s_median']:.3f} s ({r['log_MB']:.0f} MB)", "<= 1 s",
                     "yes" if r["pass"] else "NO"))
    if "kill" in res:
        r = res["kill"]
        rows.append((f"kill -9, {r['trials']} trials", f"max {r['max_lost_frames']} frames lost "
                     f"({r['max_lost_s']:.2f} s); lost {r['frames_lost']}", "<= 0.5 s", "yes" if r["pass"] else "NO"))
    w = [max(len(x[i]) for x in rows) for i in range(4)]
    return "\n".join("  ".join(c.ljust(w[i]) for i, c in enumerate(r)) for r in rows)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--only", help="comma-separated figures: " + ",".join(FIGURES))
    ap.add_argument("--dir", help="scratch folder (default: a temp folder on the same disk as /tmp)")
    args = ap.parse_args()
    names = [n.strip() for n in args.only.split(",")] if args.only else list(FIGURES)
    base = Path(args.dir) if args.dir else Path(tempfile.mkdtemp(prefix="egoguide-store-bench-"))
    os.environ.setdefault("SVT_LOG", "1")
    res: dict[str, Any] = {}
    try:
        for n in names:
            print(f"running {n} ...", file=sys.stderr, flush=True)
            res[n] = FIGURES[n](base, args.quick)
    finally:
        if not args.dir:
            shutil.rmtree(base, ignore_errors=True)
    old = json.loads(RESULTS.read_text()) if RESULTS.exists() else {}
    old.update(res)
    old["machine"] = {"platform": platform.platform(), "cpus": os.cpu_count(), "python": platform.python_version(),
                      "when": time.strftime("%Y-%m-%d %H:%M:%S")}
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(old, indent=2))
    print(table(res))
    print(f"\nwritten to {RESULTS}")
    return 0 if all(r.get("pass", True) for r in res.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
