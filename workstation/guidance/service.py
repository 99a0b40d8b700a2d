"""The live guidance loop: a frame consumer the workstation daemon hosts (workstation/consumers.py).

    [[consumers]]
    factory = "egoguide.workstation.guidance.service:create"
    encoders = [{ name = "dinov2", model = "/models/dinov2-small" }, { name = "clip", model = "/models/clip-b32" }]
    memory_dir = "/var/lib/egoguide/guidance"
    rate_hz = 10

Threads and the ingest path: ``offer_frame`` (ingest thread) only swaps the rig's newest frame into a slot
under a lock held for a few microseconds; the scoring thread takes the newest frame of each rig at most
``rate_hz`` times a second, drops it if it waited longer than ``max_frame_age_s``, scores it and publishes
``Guidance`` through ``publish(rig, msg)``. Accepted episodes are copied (their downsampled JPEGs and
poses, a few MB) on the finalising thread and encoded and added on a third thread, so neither recording
nor live scoring waits for a memory update. The first frame of every recording is always scored (it skips
the rate limit and is never superseded) and its novelty goes into the catalog (``set_novelty``) once the
recorder names the episode (``episode_started``); ``novelty_at(rig, t_ns)`` answers from the recent
history for anyone else.
"""

from __future__ import annotations

import collections
import logging
import queue
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from egoguide.protocol import EdgeFrame, Guidance
from egoguide.workstation.consumers import ConsumerContext, FrameConsumer
from egoguide.workstation.guidance.config import GuidanceConfig
from egoguide.workstation.guidance.engine import EpisodeData, GuidanceEngine, GuidanceScores

log = logging.getLogger(__name__)

PublishFn = Callable[[str, Any], None]
MAX_PENDING_EPISODES = 256  # accepted episodes waiting for the memory thread; more are dropped (counted)
GUIDED_WINDOW_NS = 3_000_000_000  # a rig counts as guided if it got guidance this recently


@dataclass
class ServiceStats:
    offered: int = 0
    superseded: int = 0  # replaced by a newer frame before their turn (normal when scoring is slower)
    stale: int = 0  # older than max_frame_age_s when their turn came: dropped
    scored: int = 0
    published: int = 0
    publish_errors: int = 0
    score_errors: int = 0
    episodes_queued: int = 0
    episodes_added: int = 0
    episodes_skipped: int = 0  # already in memory
    episodes_dropped: int = 0  # queue full
    episodes_failed: int = 0
    start_novelty_written: int = 0
    episodes_synced: int = 0  # accepted episodes from the store added at start


@dataclass
class _Slot:
    frame: EdgeFrame
    recv_ns: int


class GuidanceService(FrameConsumer):
    name = "guidance"

    def __init__(self, config: GuidanceConfig | None = None, engine: GuidanceEngine | None = None, *,
                 publish: PublishFn | None = None, session: str = "",
                 clock_ns: Callable[[], int] = time.monotonic_ns) -> None:
        self.config = config or (engine.config if engine is not None else GuidanceConfig())
        self.engine = engine or GuidanceEngine(self.config)
        self._publish_fn = publish
        self.session = session
        self.clock_ns = clock_ns
        self.ctx: ConsumerContext | None = None
        self.stats = ServiceStats()
        self._cv = threading.Condition()
        self._slots: dict[str, _Slot] = {}
        self._starts: dict[str, _Slot] = {}  # first frame of a recording: always scored
        self._was_recording: dict[str, bool] = {}
        self._next_ok: dict[str, int] = {}
        self._rig_session: dict[str, str] = {}
        self._history: dict[str, collections.deque[tuple[int, Guidance]]] = {}
        self._last_pub: dict[str, int] = {}
        self._latency_ms: collections.deque[float] = collections.deque(maxlen=200)
        self._score_times: collections.deque[int] = collections.deque(maxlen=50)
        self._pending_start: dict[tuple[str, int], str] = {}  # (rig, first frame index) -> episode id
        self._start_guidance: dict[str, Guidance] = {}  # episode id -> its start guidance
        self._episodes: queue.Queue[EpisodeData | None] = queue.Queue()
        self._in_progress = False  # a frame is being scored (for wait_idle)
        self._stopped = False
        self._threads: list[threading.Thread] = []

    # -- FrameConsumer ---------------------------------------------------------------------------
    def start(self, ctx: ConsumerContext | None = None) -> None:
        if ctx is not None:
            self.ctx = ctx
            # The context names no session; the recorder behind recorder_state does (scope = "session").
            rec: Any = getattr(ctx.recorder_state, "__self__", None)
            if not self.session and isinstance(getattr(rec, "session", None), str):
                self.session = rec.session
            root = getattr(ctx.store, "root", None)
            if self.engine.memory_dir is None and self.config.persist and root is not None \
                    and not self.engine.loaded():
                self.engine.memory_dir = Path(root).parent / "guidance"
            if self.config.sync_on_start and root is not None:
                self._episodes.put(_SYNC)
        self._stopped = False
        self._threads = [threading.Thread(target=self._score_loop, name="guidance-score", daemon=True),
                         threading.Thread(target=self._memory_loop, name="guidance-memory", daemon=True)]
        for t in self._threads:
            t.start()
        log.info("guidance running at up to %.3g Hz per rig; encoders: %s; memories in %s",
                 self.config.rate_hz, self.engine.describe_encoders(), self.engine.memory_dir or "RAM only")

    def stop(self) -> None:
        with self._cv:
            self._stopped = True
            self._cv.notify_all()
        self._episodes.put(None)
        for t in self._threads:
            t.join(timeout=10)
        self._threads = []
        try:
            self.engine.save_all()
        except OSError as e:
            log.error("guidance: could not save memories at shutdown: %s", e)

    def offer_frame(self, rig: str, frame: EdgeFrame) -> None:
        now = self.clock_ns()
        with self._cv:
            self.stats.offered += 1
            was = self._was_recording.get(rig, False)
            self._was_recording[rig] = bool(frame.recording)
            slot = _Slot(frame, now)
            if frame.recording and not was:
                self._starts[rig] = slot
            if rig in self._slots:
                self.stats.superseded += 1
            self._slots[rig] = slot
            self._cv.notify()

    def episode_started(self, rig: str, episode_id: str, meta: dict[str, Any]) -> None:
        session = str(meta.get("session", "") or "")
        first = meta.get("first_index")
        with self._cv:
            if session:
                self._rig_session[rig] = session
            if first is None:
                return
            key = (rig, int(first))
            g = self._find_in_history(rig, int(first))
            if g is None:
                self._pending_start[key] = episode_id
                if len(self._pending_start) > 64:  # never resolved (frame never offered): forget the oldest
                    self._pending_start.pop(next(iter(self._pending_start)))
        if g is not None:
            self._write_start(episode_id, g)

    def episode_accepted(self, episode: Any) -> None:
        """Copy what the memory needs (downsampled frames: a few MB) and queue it; returns at once."""
        try:
            data = _copy_episode(episode, self.config.views)
        except Exception:  # noqa: BLE001 - a bad episode must not hurt the finalising thread
            self.stats.episodes_failed += 1
            log.exception("guidance: cannot read accepted episode %s", getattr(episode, "id", "?"))
            return
        if self._episodes.qsize() >= MAX_PENDING_EPISODES:
            self.stats.episodes_dropped += 1
            log.error("guidance: %d episodes waiting for the memory; dropped %s (rebuild later to include it)",
                      MAX_PENDING_EPISODES, data.id)
            return
        self.stats.episodes_queued += 1
        self._episodes.put(data)

    def guided(self, rig: str) -> bool:
        t = self._last_pub.get(rig)
        return t is not None and self.clock_ns() - t < GUIDED_WINDOW_NS

    # -- queries ---------------------------------------------------------------------------------
    def latest(self, rig: str) -> Guidance | None:
        h = self._history.get(rig)
        return h[-1][1] if h else None

    def novelty_at(self, rig: str, t_ns: int, tolerance_ns: int = 1_000_000_000) -> Guidance | None:
        """The published guidance whose frame time (edge clock) is nearest ``t_ns``, within tolerance."""
        with self._cv:
            h = list(self._history.get(rig, ()))
        best, dist = None, tolerance_ns + 1
        for _, g in h:
            d = abs(g.frame_t_ns - t_ns)
            if d < dist:
                best, dist = g, d
        return best

    def start_novelty(self, episode_id: str) -> Guidance | None:
        return self._start_guidance.get(episode_id)


    def wait_idle(self, timeout: float = 30.0) -> bool:
        """True once no frame and no episode is waiting (for tests and orderly shutdown)."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            with self._cv:
                frames = bool(self._slots or self._starts or self._in_progress)
            if not frames and self._episodes.unfinished_tasks == 0:
                return True
            time.sleep(0.01)
        return False

    def status(self) -> str:
        s = self.stats
        rate = 0.0
        if len(self._score_times) >= 2:
            span = (self._score_times[-1] - self._score_times[0]) / 1e9
            rate = (len(self._score_times) - 1) / span if span > 0 else 0.0
        lat = np.percentile(list(self._latency_ms), [50, 99]) if self._latency_ms else (0.0, 0.0)
        return (f"guidance [{', '.join(e.label for e in self.engine.encoders)}] {rate:.1f} Hz, latency p50 "
                f"{lat[0]:.0f} ms p99 {lat[1]:.0f} ms, scored {s.scored}, stale {s.stale}, "
                f"episodes +{s.episodes_added} (queue {self._episodes.qsize()}, failed {s.episodes_failed})")

    def status_line(self) -> str:
        return f"{self.status()} | {self.engine.status_line()}"


    # -- scoring thread ----------------------------------------------------------------------------
    def _take(self) -> tuple[str, _Slot, bool] | None:
        """Next job under the lock: a start frame first, else the rig whose turn is due; None = stop."""
        period = int(1e9 / self.config.rate_hz)
        max_age = int(self.config.max_frame_age_s * 1e9)
        with self._cv:
            while not self._stopped:
                now = self.clock_ns()
                if self._starts:
                    rig = next(iter(self._starts))
                    slot = self._starts.pop(rig)
                    if self._slots.get(rig) is slot:
                        del self._slots[rig]
                    self._in_progress = True
                    return rig, slot, True
                wait = None
                for rig in list(self._slots):
                    slot = self._slots[rig]
                    if now - slot.recv_ns > max_age:
                        del self._slots[rig]
                        self.stats.stale += 1
                        continue
                    due = self._next_ok.get(rig, 0)
                    if due <= now:
                        del self._slots[rig]
                        self._next_ok[rig] = now + period
                        self._in_progress = True
                        return rig, slot, False
                    wait = due - now if wait is None else min(wait, due - now)
                self._cv.wait(timeout=None if wait is None else wait / 1e9)
        return None

    def _score_loop(self) -> None:
        while True:
            job = self._take()
            if job is None:
                return
            rig, slot, is_start = job
            try:
                self._score_one(rig, slot, is_start)
            except Exception:  # noqa: BLE001 - counted and logged; the loop goes on
                self.stats.score_errors += 1
                log.exception("guidance: scoring a frame from %s failed", rig)
            finally:
                self._in_progress = False

    def _session_for(self, rig: str) -> str:
        return self._rig_session.get(rig, self.session)

    def _score_one(self, rig: str, slot: _Slot, is_start: bool) -> None:
        f = slot.frame
        sc = self.engine.score_frame(f, session=self._session_for(rig))
        self.stats.scored += 1
        state, eid = ("recording" if f.recording else "idle"), ""
        if self.ctx is not None:
            try:
                state, eid = self.ctx.recorder_state(rig)
            except Exception:  # noqa: BLE001 - the recorder's view is optional here
                pass
        now = self.clock_ns()
        g = _guidance(f, sc, latency_ms=(now - slot.recv_ns) / 1e6, recorder_state=state, episode_id=eid)
        with self._cv:
            h = self._history.setdefault(rig, collections.deque())
            h.append((now, g))
            horizon = now - int(self.config.history_s * 1e9)
            while h and h[0][0] < horizon:
                h.popleft()
            eid_start = self._pending_start.pop((rig, int(f.index)), None)
        self._score_times.append(now)
        self._latency_ms.append(g.latency_ms)
        if eid_start is not None:
            self._write_start(eid_start, g)
        self._publish(rig, g)

    def _publish(self, rig: str, g: Guidance) -> None:
        fn = self._publish_fn or (self.ctx.publish if self.ctx is not None else None)
        if fn is None:
            return
        before = self._last_pub.get(rig)
        self._last_pub[rig] = self.clock_ns()  # before sending: the rig may act on it before fn returns
        try:
            fn(rig, g)
            self.stats.published += 1
        except Exception:  # noqa: BLE001 - a failing link must not stop scoring
            self.stats.publish_errors += 1
            if before is None:
                self._last_pub.pop(rig, None)
            else:
                self._last_pub[rig] = before
            log.exception("guidance: publishing to %s failed", rig)

    def _find_in_history(self, rig: str, index: int) -> Guidance | None:
        for _, g in reversed(self._history.get(rig, ())):
            if g.frame_index == index:
                return g
        return None

    def _write_start(self, episode_id: str, g: Guidance) -> None:
        self._start_guidance[episode_id] = g
        if len(self._start_guidance) > 1024:
            self._start_guidance.pop(next(iter(self._start_guidance)))
        store = getattr(self.ctx, "store", None) if self.ctx is not None else None
        if store is None:
            return
        try:
            store.catalog.set_novelty(episode_id, wrist=g.wrist_novelty, head=g.head_novelty, pose=g.pose_novelty)
            self.stats.start_novelty_written += 1
        except Exception:  # noqa: BLE001 - the catalog is another part's; log and go on
            log.exception("guidance: could not write start novelty of %s", episode_id)

    # -- memory thread ------------------------------------------------------------------------------
    def _sync_from_store(self) -> None:
        store = self.ctx.store if self.ctx is not None else None
        if store is None:
            return
        session = self.session if self.config.scope == "session" else None
        added = 0
        for row in store.catalog.episodes(accepted=True, session=session):
            if self._stopped:
                return
            if self.engine.has_episode(row.task, row.id, row.session or ""):
                continue
            try:
                with store.load_episode(row.id) as ep:
                    data = _copy_episode(ep.downsample(self.config.memory_rate_hz), self.config.views)
                rep = self.engine.commit(self.engine.prepare_episode(data, rate_hz=0.0))
                added += 0 if rep.skipped else 1
            except Exception:  # noqa: BLE001 - a damaged episode is skipped, the rest still go in
                self.stats.episodes_failed += 1
                log.exception("guidance: could not add stored episode %s", row.id)
        self.stats.episodes_synced += added
        if added:
            log.info("guidance: added %d accepted episode(s) from the store that the memory lacked", added)

    def _memory_loop(self) -> None:
        while True:
            ep = self._episodes.get()
            try:
                if ep is None:
                    return
                if ep is _SYNC:
                    self._sync_from_store()
                    continue
                # Episodes from the recorder are already downsampled (FilterConfig.memory_rate_hz).
                if self.engine.has_episode(ep.task, ep.id, ep.session):
                    self.stats.episodes_skipped += 1
                    continue
                prep = self.engine.prepare_episode(ep, rate_hz=0.0)
                rep = self.engine.commit(prep)
                if rep.skipped:
                    self.stats.episodes_skipped += 1
                else:
                    self.stats.episodes_added += 1
                    log.info("guidance: episode %s (task %r) added %s in %.0f ms encode + %.0f ms update + "
                             "%.0f ms save", rep.id, rep.task, rep.added, rep.encode_s * 1e3, rep.update_s * 1e3,
                             rep.save_s * 1e3)
            except Exception:  # noqa: BLE001 - one bad episode must not stop the memory thread
                self.stats.episodes_failed += 1
                log.exception("guidance: adding episode %s failed", getattr(ep, "id", "?"))
            finally:
                self._episodes.task_done()


_SYNC: Any = object()  # memory-thread job: add the store's accepted episodes the memories lack


def _clip(v: float | None) -> float | None:
    return None if v is None else float(min(100.0, max(0.0, v)))


def _guidance(f: EdgeFrame, sc: GuidanceScores, *, latency_ms: float, recorder_state: str,
              episode_id: str) -> Guidance:
    state = recorder_state if recorder_state in ("idle", "recording", "stopped") else "idle"
    return Guidance(frame_index=int(f.index), frame_t_ns=int(f.t_ns), wrist_novelty=_clip(sc.wrist),
                    head_novelty=_clip(sc.head), pose_novelty=_clip(sc.pose),
                    memory_sizes={k: int(v) for k, v in sc.sizes.items()}, latency_ms=float(latency_ms),
                    status=sc.status, recorder_state=state, episode_id=episode_id[:200])


def _copy_episode(ep: Any, views: tuple[str, ...]) -> EpisodeData:
    """Own copies of an (already downsampled) episode's JPEGs and poses, safe after the view closes."""
    n = len(ep)
    images: dict[str, Sequence[bytes | np.ndarray | None]] = {
        v: [None if (b := ep.jpeg(v, i)) is None else bytes(b) for i in range(n)] for v in views}
    return EpisodeData(id=str(ep.id), task=str(ep.task), t_ns=np.array(ep.t_ns, dtype=np.int64),
                       wrist_pose=np.array(ep.wrist_pose, dtype=float).reshape(n, 7), images=images,
                       session=str(getattr(ep, "session", "") or ""), rig=str(getattr(ep, "rig", "") or ""))


def create(**options: Any) -> GuidanceService:
    """Factory for the daemon's ``[[consumers]]`` table: the options are a ``[guidance]``-style table."""
    session = str(options.pop("session", ""))
    return GuidanceService(GuidanceConfig.from_dict(options), session=session)
