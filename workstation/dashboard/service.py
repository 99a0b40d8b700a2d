"""The dashboard as one of the daemon's frame consumers (workstation/consumers.py).

What it shows and where it comes from:

- per rig, from the frames offered on the ingest thread (kept by reference, O(1)): the latest wrist and
  head JPEGs, pairing error, the edge's headset clock offset ± uncertainty, gripper width, missing
  modalities, recording/task flags, and a short history of pairing error and offset;
- novelty values and their history, and recorder events: from the messages the daemon sends to each
  rig (``on_sent``, hooked into ``WorkstationDaemon.send_to_rig``);
- device status, workstation-to-edge clock offset and latency, recorder state, store space, counters:
  read from the daemon when a snapshot is built (a few times a second, on the web server's thread);
- the episode list with accept/reject reasons and the dataset statistics and plot: from the catalog,
  re-read when a recorder event says something changed (and every few seconds regardless).

Nothing here can block or break recording: ``offer_frame`` only swaps references under a lock held for
microseconds, every read of daemon state is defensive, and a failure of the web server is logged and
leaves the daemon running.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from egoguide.protocol import EdgeFrame, Guidance, Missing, RecorderEvent
from egoguide.workstation.consumers import ConsumerContext, FrameConsumer
from egoguide.workstation.dashboard.config import DashboardConfig

log = logging.getLogger(__name__)

MAX_RIGS = 64  # rigs tracked; a flood of sender ids cannot grow memory without bound
MAX_EVENTS = 50


@dataclass
class _Rig:
    frame: EdgeFrame | None = None
    frame_wall: float = 0.0
    frames: int = 0
    guidance: Guidance | None = None
    guidance_wall: float = 0.0
    novelty: collections.deque = field(default_factory=lambda: collections.deque(maxlen=4096))
    sync: collections.deque = field(default_factory=lambda: collections.deque(maxlen=4096))
    last_sync_wall: float = 0.0


def _r(x: float | None, nd: int = 2) -> float | None:
    return None if x is None else round(float(x), nd)


class DashboardService(FrameConsumer):
    name = "dashboard"

    def __init__(self, config: DashboardConfig | None = None, daemon: Any = None, *,
                 state_dir: str | Path | None = None) -> None:
        self.config = config or DashboardConfig(enabled=True)
        self.daemon = daemon
        self.state_dir = Path(state_dir or (daemon.cfg.state_dir if daemon is not None else "."))
        self._lock = threading.Lock()
        self._rigs: dict[str, _Rig] = {}
        self._events: collections.deque[dict[str, Any]] = collections.deque(maxlen=MAX_EVENTS)
        self.episodes_version = 0
        self._episodes_cache: tuple[int, float, list[dict[str, Any]]] | None = None
        self._stats_cache: tuple[int, list[Any], dict[str, Any]] | None = None
        self._plot: tuple[int, bytes | None, float] | None = None  # (episodes version, PNG, when drawn)
        self._stats_lock = threading.Lock()
        self.server: Any = None
        self.url = ""
        self.error = ""
        self.started_wall = time.time()
        self.offered = 0
        self.dropped_rigs = 0
        if daemon is not None and hasattr(daemon, "sent_hooks"):
            daemon.sent_hooks.append(self.on_sent)

    # -- FrameConsumer -----------------------------------------------------------------------------
    def start(self, ctx: ConsumerContext | None = None) -> None:
        if ctx is not None:
            self.ctx = ctx
        from egoguide.workstation.dashboard.server import DashboardServer

        try:
            self.server = DashboardServer(self).start()
            self.url = self.server.url
        except OSError as e:  # the port is taken, the address is not ours: no dashboard, daemon runs on
            why = e.strerror or str(e)
            self.error = (f"dashboard not started: cannot listen on {self.config.bind}: {why}" if e.errno
                          else f"dashboard not started: {why}")
            log.error("%s", self.error)

    def stop(self) -> None:
        if self.server is not None:
            self.server.stop()
            self.server = None

    def _rig(self, rig: str) -> _Rig | None:
        r = self._rigs.get(rig)
        if r is None:
            if len(self._rigs) >= MAX_RIGS:
                self.dropped_rigs += 1
                return None
            r = self._rigs[rig] = _Rig()
        return r

    def offer_frame(self, rig: str, frame: EdgeFrame) -> None:
        now = time.time()
        with self._lock:
            r = self._rig(rig)
            if r is None:
                return
            r.frame, r.frame_wall = frame, now
            r.frames += 1
            self.offered += 1
            if now - r.last_sync_wall >= 0.25:  # 4 Hz is plenty for a sparkline
                r.last_sync_wall = now
                r.sync.append((now, frame.pairing_error_ns / 1e6 if frame.pairing_error_ns is not None else None,
                               frame.clock_offset_ns / 1e6))
                self._trim(r.sync, now)

    def episode_started(self, rig: str, episode_id: str, meta: dict[str, Any]) -> None:
        self.episodes_version += 1

    def episode_accepted(self, episode: Any) -> None:
        self.episodes_version += 1

    def status(self) -> str:
        if self.error:
            return self.error
        n = self.server.clients if self.server is not None else 0
        return f"dashboard {self.url} ({n} viewer{'s' if n != 1 else ''})"

    def _trim(self, dq: collections.deque, now: float) -> None:
        horizon = now - self.config.history_s
        while dq and dq[0][0] < horizon:
            dq.popleft()

    # -- what the daemon sends ---------------------------------------------------------------------
    def on_sent(self, rig: str, msg: Any) -> None:
        """Every message the daemon sends to a rig (Guidance, RecorderEvent, ...); must be quick."""
        now = time.time()
        if isinstance(msg, Guidance):
            with self._lock:
                r = self._rig(rig)
                if r is None:
                    return
                r.guidance, r.guidance_wall = msg, now
                r.novelty.append((now, msg.wrist_novelty, msg.head_novelty, msg.pose_novelty))
                self._trim(r.novelty, now)
        elif isinstance(msg, RecorderEvent):
            with self._lock:
                self._events.append({"t": now, "rig": msg.rig or rig, "event": msg.event, "episode": msg.episode_id,
                                     "task": msg.task, "frames": msg.frames, "duration_s": _r(msg.duration_s),
                                     "reasons": list(msg.reasons)[:8], "detail": msg.detail[:200]})
            self.episodes_version += 1

    # -- images ------------------------------------------------------------------------------------
    def image(self, rig: str, view: str) -> tuple[bytes, int] | None:
        with self._lock:
            r = self._rigs.get(rig)
            f = r.frame if r is not None else None
        if f is None:
            return None
        img = f.wrist_image if view == "wrist" else f.head_image if view == "head" else None
        if img is None:
            return None
        return bytes(img.data), int(f.index)

    # -- snapshot ------------------------------------------------------------------------------------
    def snapshot(self) -> dict[str, Any]:
        now = time.time()
        d = self.daemon
        with self._lock:
            rigs = {k: (v.frame, v.frame_wall, v.frames, v.guidance, v.guidance_wall, list(v.novelty), list(v.sync))
                    for k, v in self._rigs.items()}
            events = list(self._events)[::-1]
        links = dict(getattr(getattr(d, "ingest", None), "links", {}) or {})
        states = _safe(lambda: d.recorder.states(), {}) if d is not None else {}
        names = sorted(set(rigs) | set(links))
        out_rigs = []
        for name in names:
            frame, fwall, nframes, g, gwall, nov, sync = rigs.get(name, (None, 0.0, 0, None, 0.0, [], []))
            lk = links.get(name)
            state, eid = _safe(lambda n=name: d.recorder.state(n), ("idle", "")) if d is not None else ("idle", "")
            out_rigs.append({
                "rig": name,
                "recorder": {"state": state, "episode": eid, "frames": _episode_frames(d, name)},
                "frame": _frame_info(frame, fwall, now),
                "frames_received": lk.frames if lk is not None else nframes,
                "last_seen_s": _r(now - fwall, 2) if fwall else None,
                "novelty": _novelty(g, gwall, now, nov),
                "sync_history": [[_r(t - now, 2), _r(p, 3), _r(o, 3)] for t, p, o in sync],
                "workstation_clock": _ws_clock(lk),
                "devices": _devices(lk),
            })
        st = getattr(getattr(d, "store", None), "status", None)
        rec_stats = getattr(getattr(d, "recorder", None), "stats", None)
        consumers = [c for c in (getattr(d, "consumers", None) or []) if c is not self]
        return {
            "t": now,
            "workstation": {
                "name": getattr(getattr(d, "cfg", None), "name", ""),
                "status": _safe(lambda: d.status_line(), "") if d is not None else "",
                "session": getattr(d, "session", ""),
                "uptime_s": _r(now - self.started_wall, 1),
                "free_gb": _r(st.free_bytes / 1e9, 2) if st is not None else None,
                "disk_full": bool(st.disk_full) if st is not None else False,
                "counts": {k: getattr(rec_stats, k) for k in ("accepted", "rejected", "interrupted", "frames",
                                                              "episodes_started")} if rec_stats else {},
                "consumers": [{"name": getattr(c, "name", "?"), "status": _safe(c.status, "")[:300]}
                              for c in consumers],
            },
            "states": states,
            "rigs": out_rigs,
            "events": events[:20],
            "history_s": self.config.history_s,
            "episodes_version": self.episodes_version,
        }

    # -- catalog --------------------------------------------------------------------------------------
    def episodes(self) -> list[dict[str, Any]]:
        """The newest episodes (newest first), re-read when an event changed something or every 5 s."""
        v = self.episodes_version
        c = self._episodes_cache
        now = time.monotonic()
        if c is not None and c[0] == v and now - c[1] < 5.0:
            return c[2]
        store = getattr(self.daemon, "store", None)
        if store is None:
            return []
        rows = store.catalog.episodes(finalized=False)[-self.config.episodes:][::-1]
        out = [{
            "id": r.id, "rig": r.rig, "task": r.task, "session": r.session, "status": r.status,
            "frames": r.frames, "duration_s": _r(r.duration_s), "partial": r.partial, "guided": r.guided,
            "started_at": r.started_at, "end_reason": r.end_reason, "interrupted": r.interrupted,
            "reasons": [{"code": str(x.get("code", ""))[:40], "detail": str(x.get("detail", ""))[:200]}
                        for x in r.reasons[:8]],
            "novelty": r.novelty_at_start,
        } for r in rows]
        self._episodes_cache = (v, now, out)
        return out

    def stats(self, with_plot: bool = False) -> tuple[dict[str, Any], bytes | None]:
        """The dataset table (workstation.dataset.stats), re-read when the episodes changed, and with
        ``with_plot`` its episode-length PNG, redrawn at most every ``stats_interval_s`` (matplotlib is
        the slow part)."""
        store = getattr(self.daemon, "store", None)
        if store is None:
            return {"by": [], "groups": [], "table": ""}, None
        from egoguide.workstation.dataset import stats as ds

        by = ("task", "guided")
        with self._stats_lock:
            v = self.episodes_version
            if self._stats_cache is None or self._stats_cache[0] != v:
                groups = ds.compute(store.catalog.episodes(), by)
                table = {"by": list(by), "table": ds.table(groups, by) if groups else "",
                         "groups": [{"key": dict(g.key), "episodes": g.episodes, "frames": g.frames,
                                     "frames_per_episode": _r(g.frames_per_episode),
                                     "duration_per_episode_s": _r(g.duration_per_episode_s), "rejected": g.rejected,
                                     "pending": g.pending, "partial": g.partial, "scenes": g.scenes,
                                     "interrupted": g.interrupted} for g in groups]}
                self._stats_cache = (v, groups, table)
            _, groups, table = self._stats_cache
            if not with_plot:
                return table, self._plot[1] if self._plot else None
            now = time.monotonic()
            last = self._plot
            due = last is None or (last[0] != v and (last[1] is None or now - last[2] >= self.config.stats_interval_s))
            if due:
                png = None
                if any(g.lengths for g in groups):
                    import tempfile

                    with tempfile.TemporaryDirectory(prefix="egoguide-dash-") as tmp:
                        png = ds.length_plot(groups, Path(tmp) / "lengths.png", by).read_bytes()
                self._plot = (v, png, now)
            return table, self._plot[1] if self._plot else None


def _safe(fn: Any, default: Any) -> Any:
    try:
        return fn()
    except Exception:  # noqa: BLE001 - the dashboard never takes the daemon's state down with it
        return default


def _episode_frames(d: Any, rig: str) -> int | None:
    try:
        st = d.recorder.rigs.get(rig)
        w = st.writer if st is not None else None
        return int(w.frames) if w is not None else None
    except Exception:  # noqa: BLE001
        return None


def _frame_info(f: EdgeFrame | None, wall: float, now: float) -> dict[str, Any] | None:
    if f is None:
        return None
    return {
        "index": int(f.index), "age_s": _r(now - wall, 2), "recording": bool(f.recording), "partial": bool(f.partial),
        "task": f.task[:200], "pairing_error_ms": _r(f.pairing_error_ns / 1e6, 3) if f.pairing_error_ns is not None
        else None, "clock_offset_ms": _r(f.clock_offset_ns / 1e6, 3),
        "clock_uncertainty_ms": _r(f.clock_uncertainty_ns / 1e6, 3),
        "gripper_mm": _r(f.gripper_width_m * 1000, 1) if f.gripper_width_m is not None else None,
        "missing": Missing(int(f.missing) & sum(int(m) for m in Missing)).names(),
        "wrist_image": f.wrist_image is not None, "head_image": f.head_image is not None,
        "size": [f.wrist_image.width, f.wrist_image.height] if f.wrist_image is not None else None,
    }


def _novelty(g: Guidance | None, wall: float, now: float, hist: list[tuple]) -> dict[str, Any]:
    return {
        "wrist": _r(g.wrist_novelty, 1) if g is not None else None,
        "head": _r(g.head_novelty, 1) if g is not None else None,
        "pose": _r(g.pose_novelty, 1) if g is not None else None,
        "age_s": _r(now - wall, 2) if g is not None else None,
        "latency_ms": _r(g.latency_ms, 1) if g is not None else None,
        "status": g.status[:200] if g is not None else "",
        "memory_sizes": dict(list(g.memory_sizes.items())[:16]) if g is not None else {},
        "history": [[_r(t - now, 2), _r(w, 1), _r(h, 1), _r(p, 1)] for t, w, h, p in hist],
    }


def _ws_clock(lk: Any) -> dict[str, Any] | None:
    if lk is None:
        return None
    out: dict[str, Any] = {"latency_ms": _r(lk.latency_ms, 2)}
    est = getattr(getattr(lk, "sync", None), "est", None)
    if est is not None:
        out.update(synced=bool(est.synced), offset_ms=_r(est.offset_ns / 1e6, 3) if est.synced else None,
                   uncertainty_ms=_r(est.uncertainty_ns / 1e6, 3) if est.synced else None,
                   skew_ppm=_r(est.skew_ppm, 2), min_rtt_ms=_r(est.min_rtt_ns / 1e6, 3))
    return out


def _devices(lk: Any) -> dict[str, Any] | None:
    st = getattr(lk, "status", None)
    if st is None:
        return None
    return {"uptime_s": _r(st.uptime_s, 1), "frames_sent": st.frames_sent, "status": st.status[:300],
            "devices": [{"name": x.name[:60], "state": x.state, "rate_hz": _r(x.rate_hz, 1), "drops": x.drops,
                         "errors": x.errors, "last_error": x.last_error[:200], "backend": x.backend[:120]}
                        for x in st.devices[:32]]}
