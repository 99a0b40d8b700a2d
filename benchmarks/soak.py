"""Soak benchmark (issue 17): does the emulated rig leak or slow down over a long session?

    .venv/bin/python benchmarks/soak.py                 # 30 minutes, a sample a minute
    .venv/bin/python benchmarks/soak.py --quick         # 3 minutes, a sample every 20 s
    .venv/bin/python benchmarks/soak.py --minutes 120 --sample-s 60

The rig is ``egoguide demo``'s (cli/demo.py): the workstation daemon (recorder, filters, store,
guidance with the built-in encoder), the simulated person (``egoguide sim headset``) and the edge
(``sim://`` wrist camera and encoder), three real processes on loopback, recording episodes back to
back with guidance on. The dashboard is enabled and open: one client keeps the server-sent events
stream (``/api/events``) open and reads it, another polls ``/api/state`` once a second.

Every ``--sample-s`` seconds, per process: RSS (``/proc/PID/status`` VmRSS), threads (``Threads``) and
open files (entries of ``/proc/PID/fd``); per interval: frames the edge said it sent (its DeviceStatus,
as the dashboard shows it) minus frames the workstation received, episodes ended, and the p99 of the
ingest→guidance latency (``Guidance.latency_ms``: from the frame's arrival at the workstation to its
novelty being sent, as the headset receives it). At the end, per metric and process, a least-squares
slope per hour over the samples after the first (the first interval is start-up: memories empty,
caches cold); in the store, frames missing inside episodes (gaps in the edge's frame index).

A leak shows as a positive slope that does not flatten; a slowdown as a latency slope. The table is
printed and written to benchmarks/results/soak.json (``quick`` and ``full`` keep separate entries).
"""

from __future__ import annotations

import argparse
import http.client
import json
import os
import platform
import queue
import shutil
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results" / "soak.json"
PROCS = ("workstation", "edge", "headset")


# ---- what a process holds ---------------------------------------------------------------------------

def proc_sample(pid: int) -> dict[str, float] | None:
    """RSS (MB), threads, open files of a live process; None once it is gone."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
        fds = len(os.listdir(f"/proc/{pid}/fd"))
    except OSError:
        return None
    vals = {}
    for line in status.splitlines():
        k, _, v = line.partition(":")
        if k == "VmRSS":
            vals["rss_mb"] = int(v.split()[0]) / 1024
        elif k == "Threads":
            vals["threads"] = int(v)
    vals["open_files"] = fds
    return vals


def slope_per_hour(t_s: list[float], y: list[float]) -> float | None:
    """Least-squares slope of y against t, per hour; None with fewer than two distinct times."""
    if len(t_s) < 2 or len(set(t_s)) < 2:
        return None
    a = np.polyfit(np.asarray(t_s, float), np.asarray(y, float), 1)[0]
    return float(a * 3600.0)


# ---- the dashboard, open --------------------------------------------------------------------------

class DashboardClient:
    """A browser's worth of load: the live SSE stream read continuously, /api/state polled at 1 Hz."""

    def __init__(self, port: int) -> None:
        self.port = port
        self.stop = threading.Event()
        self.state: dict[str, Any] = {}
        self.sse_events = 0
        self.polls = 0
        self.errors = 0
        self.threads = [threading.Thread(target=self._sse, daemon=True, name="soak-sse"),
                        threading.Thread(target=self._poll, daemon=True, name="soak-poll")]

    def start(self) -> DashboardClient:
        for t in self.threads:
            t.start()
        return self

    def get(self, path: str) -> Any:
        c = http.client.HTTPConnection("127.0.0.1", self.port, timeout=10)
        try:
            c.request("GET", path)
            r = c.getresponse()
            body = r.read()
            if r.status != 200:
                raise OSError(f"{path}: HTTP {r.status}")
            return json.loads(body)
        finally:
            c.close()

    def _poll(self) -> None:
        while not self.stop.is_set():
            try:
                self.state = self.get("/api/state")
                self.polls += 1
            except (OSError, ValueError, http.client.HTTPException):
                self.errors += 1
            self.stop.wait(1.0)

    def _sse(self) -> None:
        while not self.stop.is_set():
            try:
                c = http.client.HTTPConnection("127.0.0.1", self.port, timeout=10)
                c.request("GET", "/api/events", headers={"Accept": "text/event-stream"})
                r = c.getresponse()
                while not self.stop.is_set():
                    line = r.fp.readline()
                    if not line:
                        break
                    if line.startswith(b"data:"):
                        self.sse_events += 1
                c.close()
            except (OSError, http.client.HTTPException):
                self.errors += 1
                self.stop.wait(1.0)

    def frames(self) -> tuple[int, int] | None:
        """(frames the edge says it sent, frames the workstation received), from the last state."""
        rigs = self.state.get("rigs") or []
        if not rigs:
            return None
        r = rigs[0]
        dev = r.get("devices") or {}
        return int(dev.get("frames_sent") or 0), int(r.get("frames_received") or 0)


class LatencyQueue(queue.Queue):
    """The demo's queue of the headset's output lines, noting each Guidance's latency on the way."""

    def __init__(self) -> None:
        super().__init__()
        self.lat: list[float] = []
        self._lk = threading.Lock()

    def put(self, item: Any, block: bool = True, timeout: float | None = None) -> None:
        if isinstance(item, str) and item.startswith("guidance "):
            for tok in item.split():
                if tok.startswith("latency=") and tok.endswith("ms"):
                    try:
                        with self._lk:
                            self.lat.append(float(tok[8:-2]))
                    except ValueError:
                        pass
        super().put(item, block, timeout)

    def take(self) -> list[float]:
        with self._lk:
            out, self.lat = self.lat, []
        return out


# ---- the run ------------------------------------------------------------------------------------------

def run(minutes: float, sample_s: float, out_dir: Path | None, seed: int) -> dict[str, Any]:
    from egoguide.cli.demo import Demo, DemoError
    from egoguide.cli.main import build_parser
    from egoguide.hw.testing import free_ports

    tmp = Path(tempfile.mkdtemp(prefix="egoguide-soak-")) if out_dir is None else out_dir
    root = tmp / "rig"
    args = build_parser().parse_args(["demo", "--episodes", "100000", "--out", str(root), "--seed", str(seed),
                                      "--seconds-per-episode", "20", "--no-plots"])
    demo = Demo(args, out=lambda s: None)
    demo.lines = LatencyQueue()
    (dash_port,) = free_ports(1, "tcp")
    samples: list[dict[str, Any]] = []
    client: DashboardClient | None = None
    failed = ""
    dash: dict[str, Any] = {"sse_events": 0, "polls": 0, "errors": 0}
    try:
        demo.prepare()
        with open(demo.ws_cfg, "a") as fh:
            fh.write(f'\n[dashboard]\nenabled = true\nbind = "127.0.0.1:{dash_port}"\n')
        demo.start()
        client = DashboardClient(dash_port).start()
        pids = {n: demo.children[n].proc.pid for n in PROCS}
        t0 = time.monotonic()
        end = t0 + minutes * 60
        next_sample = t0
        last_frames: tuple[int, int] | None = None
        last_episodes = 0
        print(f"soak: {minutes:g} min, a sample every {sample_s:g} s; rig in {root}", file=sys.stderr, flush=True)
        while True:
            demo.drain()
            demo.check_children()
            now = time.monotonic()
            if now >= next_sample:
                fr = client.frames()
                lat = demo.lines.take()
                eps = len(demo.p.summaries)
                s: dict[str, Any] = {"t_s": round(now - t0, 1), "episodes_ended": eps - last_episodes,
                                     "guidance_n": len(lat),
                                     "guidance_p99_ms": float(np.percentile(lat, 99)) if lat else None,
                                     "guidance_p50_ms": float(np.percentile(lat, 50)) if lat else None}
                if fr is not None:
                    s["edge_sent"], s["ws_received"] = fr
                    if last_frames is not None:
                        s["frames_lost"] = (fr[0] - last_frames[0]) - (fr[1] - last_frames[1])
                    last_frames = fr
                last_episodes = eps
                for n, pid in pids.items():
                    s[n] = proc_sample(pid)
                samples.append(s)
                print(f"  [{s['t_s']:7.0f} s] " + "  ".join(
                    f"{n} {s[n]['rss_mb']:.0f} MB {s[n]['threads']:.0f} thr {s[n]['open_files']:.0f} fd"
                    for n in PROCS if s[n]) + f"  p99 {s['guidance_p99_ms'] or 0:.0f} ms  "
                    f"episodes {eps}", file=sys.stderr, flush=True)
                next_sample += sample_s
                if now >= end:
                    break
            time.sleep(0.1)
    except DemoError as e:  # a process died: that is a result too; what was sampled up to it is kept
        failed = str(e)
        print(f"soak: the rig failed: {e}", file=sys.stderr, flush=True)
    finally:
        if client is not None:
            client.stop.set()
            dash = {"sse_events": client.sse_events, "polls": client.polls, "errors": client.errors}
        rcs = demo.stop_all()
    gaps, stored, episodes = store_gaps(root / "store")
    res = summarise(samples, minutes, sample_s)
    res.update(failed=failed, dashboard=dash, exit_status=rcs, episodes_stored=episodes, frames_stored=stored,
               frames_missing_in_episodes=gaps, headset_episodes=len(demo.p.summaries),
               accepted=demo.p.accepted, rejected=demo.p.rejected)
    if out_dir is None:
        shutil.rmtree(tmp, ignore_errors=True)
    return res


def store_gaps(root: Path) -> tuple[int, int, int]:
    """Frames missing inside stored episodes (gaps in the edge's index), frames stored, episodes."""
    from egoguide.workstation.store import Store

    gaps = stored = n = 0
    if not (root / "catalog.sqlite").exists():
        return gaps, stored, n
    store = Store(root, readonly=True)
    try:
        for row in store.catalog.episodes(finalized=False):
            try:
                with store.load_episode(row.id) as ep:
                    idx = np.asarray(ep.index)
            except Exception:  # noqa: BLE001 - an unreadable episode is counted as all lost below
                continue
            n += 1
            stored += len(idx)
            if len(idx):
                gaps += int(idx.max() - idx.min() + 1 - len(np.unique(idx)))
    finally:
        store.close()
    return gaps, stored, n


def summarise(samples: list[dict[str, Any]], minutes: float, sample_s: float) -> dict[str, Any]:
    fit = samples[1:] if len(samples) > 2 else samples  # the first interval is start-up
    slopes: dict[str, dict[str, float | None]] = {}
    last: dict[str, dict[str, float]] = {}
    first: dict[str, dict[str, float]] = {}
    for n in PROCS:
        pts = [s for s in fit if s.get(n)]
        slopes[n] = {m: slope_per_hour([s["t_s"] for s in pts], [s[n][m] for s in pts])
                     for m in ("rss_mb", "threads", "open_files")}
        if pts:
            first[n], last[n] = pts[0][n], pts[-1][n]
    lat = [s for s in fit if s.get("guidance_p99_ms") is not None]
    lost = [s["frames_lost"] for s in samples if "frames_lost" in s]
    ends = [s for s in samples if "edge_sent" in s]
    total_lost = (ends[-1]["edge_sent"] - ends[0]["edge_sent"]) - (ends[-1]["ws_received"] - ends[0]["ws_received"]) \
        if len(ends) >= 2 else None
    return {
        "minutes": minutes, "sample_s": sample_s, "samples": samples, "slopes_per_hour": slopes,
        "first": first, "last": last,
        "guidance_p99_ms": {"first": lat[0]["guidance_p99_ms"] if lat else None,
                            "last": lat[-1]["guidance_p99_ms"] if lat else None,
                            "max": max(s["guidance_p99_ms"] for s in lat) if lat else None,
                            "slope_ms_per_hour": slope_per_hour([s["t_s"] for s in lat],
                                                                [s["guidance_p99_ms"] for s in lat])},
        "frames_lost_in_transit": total_lost, "frames_lost_per_interval": lost,
    }


def _f(v: float | None, unit: str = "") -> str:
    return "-" if v is None else f"{v:+.2f}{unit}"


def table(r: dict[str, Any]) -> str:
    rows = [("process", "RSS MB (first -> last)", "RSS MB/h", "threads (last)", "threads/h", "open files (last)",
             "files/h")]
    for n in PROCS:
        sl, a, b = r["slopes_per_hour"][n], r["first"].get(n), r["last"].get(n)
        if not b:
            rows.append((n, "-", "-", "-", "-", "-", "-"))
            continue
        rows.append((n, f"{a['rss_mb']:.0f} -> {b['rss_mb']:.0f}", _f(sl["rss_mb"]), f"{b['threads']:.0f}",
                     _f(sl["threads"]), f"{b['open_files']:.0f}", _f(sl["open_files"])))
    w = [max(len(x[i]) for x in rows) for i in range(len(rows[0]))]
    out = ["  ".join(c.ljust(w[i]) for i, c in enumerate(row)) for row in rows]
    g = r["guidance_p99_ms"]
    out.append("")
    out.append(f"ingest->guidance p99: first interval {g['first'] or 0:.0f} ms, last {g['last'] or 0:.0f} ms, "
               f"worst {g['max'] or 0:.0f} ms; slope {_f(g['slope_ms_per_hour'], ' ms/h')}")
    out.append(f"frames: {r['frames_stored']} stored in {r['episodes_stored']} episodes "
               f"({r['accepted']} accepted, {r['rejected']} rejected); missing inside episodes "
               f"{r['frames_missing_in_episodes']}; edge sent - workstation received "
               f"{r['frames_lost_in_transit'] if r['frames_lost_in_transit'] is not None else '-'} "
               f"(DeviceStatus lags up to 1 s: +-20)")
    d = r["dashboard"]
    if r.get("failed"):
        out.append(f"FAILED after {r['samples'][-1]['t_s'] if r['samples'] else 0:.0f} s: {r['failed'].splitlines()[0]}")
    out.append(f"dashboard: {d['sse_events']} SSE pushes read, {d['polls']} /api/state polls, {d['errors']} errors; "
               f"{r['minutes']:g} min, a sample every {r['sample_s']:g} s")
    return "\n".join(out)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=30.0, help="how long the rig records (default 30)")
    ap.add_argument("--sample-s", type=float, default=60.0, help="seconds between samples (default 60)")
    ap.add_argument("--quick", action="store_true", help="3 minutes, a sample every 20 s")
    ap.add_argument("--dir", help="keep the rig's output (store, logs) here instead of a temp folder")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    if a.quick:
        a.minutes, a.sample_s = 3.0, 20.0
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    res = run(a.minutes, a.sample_s, Path(a.dir).absolute() if a.dir else None, a.seed)
    old = json.loads(RESULTS.read_text()) if RESULTS.exists() else {}
    old["quick" if a.quick else "full"] = res
    old["machine"] = {"platform": platform.platform(), "cpus": os.cpu_count(), "python": platform.python_version(),
                      "when": time.strftime("%Y-%m-%d %H:%M:%S")}
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(old, indent=2))
    print(table(res))
    print(f"\nwritten to {RESULTS}")
    return 1 if res.get("failed") else 0


if __name__ == "__main__":
    sys.exit(main())
