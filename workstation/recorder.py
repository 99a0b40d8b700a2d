"""The episode recorder: one state machine per rig (sender id), driven by the recording state that
the headset sends through the edge (``EdgeFrame.recording`` / ``partial`` / ``task``).

    idle ──frame.recording──▶ recording ──recording off / silence / disk full──▶ stopped ──▶ idle
                                                                   (finalised + filtered)

Usable without any socket — feed it frames directly::

    rec = Recorder(store, RecorderConfig(session="lab-0601"), FilterConfig(),
                   on_event=lambda rig, ev: print(ev), on_episode_accepted=[memory.add])
    for f in frames:
        rec.feed("edge-01", f, recv_t_ns=time.monotonic_ns())
    rec.close()          # ends open episodes (as interrupted) and waits for finalisation

Stopping an episode returns at once: finalising (index + fsync + rename), filtering and the hooks
run on one background thread (``background=False`` runs them inline, for deterministic tools).

Fragments: an episode counts as started by the person (``start = "pressed"``) only when the recorder
saw a not-recording frame from that rig before its first recording one. Otherwise it came in on a
recording already under way (``start = "joined"``): the daemon restarted, the edge came back after
the silence timeout or restarted, or a recording cut at ``max_episode_s`` went on. Such an episode
is kept and filtered like any other but marked (catalog ``start``, ``EpisodeRow.fragment``, the
``started`` event's detail, ``dataset list``/``stats``/export); the policy sources leave fragments
out unless asked for them. The one exception is a rig's very first frame being the edge's first
(index 0): nothing came before it that anyone could have missed.
"""

from __future__ import annotations

import logging
import socket
import threading
import time
from collections.abc import Callable, Iterable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

from egoguide.protocol import EdgeFrame, Missing, RecorderEvent
from egoguide.workstation.consumers import FrameConsumer
from egoguide.workstation.filters import Decision, FilterConfig, LiveMetrics, MetricsWorker, evaluate
from egoguide.workstation.store import Episode, EpisodeRow, EpisodeWriter, Store, StoreFullError

log = logging.getLogger(__name__)

EventFn = Callable[[str, RecorderEvent], None]
AcceptedFn = Callable[[Episode], None]
INTERRUPTED = ("interrupted", "disk_full", "shutdown", "edge_restart", "max_length", "end_of_log", "headset_silent")


@dataclass
class RigInfo:
    scene: str = ""
    operator: str = ""


@dataclass
class RecorderConfig:
    session: str = ""  # "" = "session-YYYYmmdd-HHMMSS" of the recorder's start
    scene: str = ""
    operator: str = ""
    rigs: dict[str, RigInfo] = field(default_factory=dict)  # per sender id: scene/operator overrides
    silence_timeout_s: float = 2.0  # an edge silent this long during recording ends the episode
    max_episode_s: float = 1800.0  # a recording that never stops is cut here (kept, interrupted)
    guided: bool | None = None  # None: guided when a consumer says it is guiding that rig
    max_rigs: int = 32  # senders tracked at once; frames from more are dropped (idle ones make room)
    late_frame_s: float = 5.0  # a frame this much older than the last episode's end is no late straggler

    def session_name(self, wall: float) -> str:
        return self.session or time.strftime("session-%Y%m%d-%H%M%S", time.localtime(wall))


@dataclass
class RigState:
    rig: str
    state: str = "idle"  # idle | recording | stopped
    writer: EpisodeWriter | None = None
    episode_id: str = ""
    task: str = ""
    partial: bool = False
    epoch: int | None = None
    last_recv_ns: int = 0
    first_t_ns: int | None = None  # oldest capture time in the open episode
    last_t_ns: int | None = None  # newest capture time in the open episode
    ended_t_ns: int | None = None  # newest capture time of the last ended episode
    start_recv_ns: int = 0
    seen: set[tuple[int, int]] = field(default_factory=set)
    refused: bool = False  # a start was refused (disk full) and is not retried until recording goes off
    armed: bool = False  # a not-recording frame was seen since the last start: the next start is seen
    last_end: str = ""  # why the last episode ended (says why a start was not seen)
    frames_total: int = 0
    duplicates: int = 0
    reordered: int = 0
    stale: int = 0
    last_episode: str = ""
    live: LiveMetrics | None = None  # image metrics computed while recording


@dataclass
class RecorderStats:
    episodes_started: int = 0
    episodes_finalised: int = 0
    accepted: int = 0
    rejected: int = 0
    interrupted: int = 0
    frames: int = 0
    duplicates: int = 0
    reordered: int = 0
    stale: int = 0
    refused_starts: int = 0
    fragments: int = 0  # episodes started on a recording already under way (start not seen)
    unknown_rig_dropped: int = 0  # frames from senders beyond max_rigs
    errors: int = 0


class Recorder:
    def __init__(self, store: Store, config: RecorderConfig | None = None, filters: FilterConfig | None = None,
                 *, on_event: EventFn | None = None, on_episode_accepted: Iterable[AcceptedFn] = (),
                 consumers: Iterable[FrameConsumer] = (), background: bool = True,
                 clock_ns: Callable[[], int] = time.monotonic_ns, wall: Callable[[], float] = time.time,
                 episode_meta: Callable[[str], dict[str, Any]] | None = None) -> None:
        self.store = store
        # fn(rig) -> more metadata for each episode of that rig (the tool-point calibration in force)
        self.episode_meta = episode_meta
        self.config = config or RecorderConfig()
        self.filters = filters or FilterConfig()
        self.on_event = on_event
        self.accepted_hooks: list[AcceptedFn] = list(on_episode_accepted)
        self.consumers = list(consumers)
        self.clock_ns = clock_ns
        self.wall = wall
        self.session = self.config.session_name(wall())
        self.rigs: dict[str, RigState] = {}
        self.stats = RecorderStats()
        self._lock = threading.RLock()
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="finalise") if background else None
        self._futures: set[Future[Any]] = set()
        self._kept: dict[str, str] = {}  # episode id -> rig: logs kept when their finalise failed
        # Blur/brightness metrics are computed while recording (a background thread, a bounded
        # queue), so the accept/reject after the stop comes quickly; anything left is done then.
        self._metrics = MetricsWorker() if background and self.filters.image_views \
            and self.filters.image_stride == 1 else None
        self.last_decisions: dict[str, Decision] = {}
        try:
            store.catalog.add_session(self.session, socket.gethostname(), {"recorder": _cfg_dict(self.config),
                                                                           "filters": self.filters.as_dict()},
                                      started_at=wall())
        except Exception as e:  # a catalog on a full disk must not stop the recorder from starting
            log.warning("could not record the session in the catalog: %s", e)


    # -- state ----------------------------------------------------------------------------------
    def state(self, rig: str) -> tuple[str, str]:
        """(state, episode id) of ``rig``; the id is of the open or last ended episode."""
        with self._lock:
            st = self.rigs.get(rig)
            if st is None:
                return "idle", ""
            return st.state, st.episode_id or st.last_episode

    def states(self) -> dict[str, str]:
        with self._lock:
            return {r: s.state for r, s in self.rigs.items()}

    @property
    def recording(self) -> int:
        with self._lock:
            return sum(1 for s in self.rigs.values() if s.state == "recording")

    # -- events ---------------------------------------------------------------------------------
    def _emit(self, rig: str, event: str, episode_id: str, **kw: Any) -> None:
        if self.on_event is None:
            return
        try:
            self.on_event(rig, RecorderEvent(event=event, episode_id=episode_id, rig=rig, **kw))
        except Exception:
            self.stats.errors += 1
            log.exception("recorder event handler failed")

    # -- frames ---------------------------------------------------------------------------------
    def feed(self, rig: str, frame: EdgeFrame, recv_t_ns: int | None = None, wall: float | None = None,
             epoch: int | None = None) -> None:
        """One frame from ``rig``. ``recv_t_ns`` is its arrival on the clock ``tick`` uses; ``wall``
        the arrival in unix seconds; ``epoch`` the sender's envelope epoch (a change = the edge
        restarted)."""
        now = self.clock_ns() if recv_t_ns is None else recv_t_ns
        wall_s = self.wall() if wall is None else wall
        with self._lock:
            st = self.rigs.get(rig)
            if st is None:
                if len(self.rigs) >= self.config.max_rigs and not self._evict_idle():
                    self.stats.unknown_rig_dropped += 1
                    if self.stats.unknown_rig_dropped in (1, 100, 10_000):
                        log.warning("more than %d rigs: dropping frames from %r (%d dropped so far)",
                                    self.config.max_rigs, rig, self.stats.unknown_rig_dropped)
                    return
                st = self.rigs[rig] = RigState(rig)
            if epoch is not None and st.epoch is not None and epoch != st.epoch and st.state == "recording":
                self._end(st, "edge_restart", wall_s, "the edge restarted (new sender epoch)")
            if epoch is not None:
                st.epoch = epoch
            st.last_recv_ns = now
            first_frame = st.frames_total == 0 and not st.armed and st.last_end == ""
            if not frame.recording:
                if frame.missing & Missing.HEADSET_UNSYNCED:
                    # No headset sample (the edge's hold of the last state ran out): the recording state is
                    # unknown, not released. An episode under way ends as interrupted, and what resumes when
                    # the headset is back is a fragment: until the headset says "not recording" again, no
                    # such frame arms the next start. (Before any recording, a rig whose headset is not
                    # heard yet arms as before: a fresh session starts with the button up.)
                    if st.state == "recording":
                        self._end(st, "headset_silent", wall_s,
                                  "the headset went silent while recording (no recording state from it)")
                    if st.last_end == "headset_silent":
                        return
                st.refused = False
                st.armed = True
                if st.state == "recording":
                    self._end(st, "stopped", wall_s, "")
                return
            if st.state != "recording":
                if st.refused:
                    return
                if st.ended_t_ns is not None and 0 <= st.ended_t_ns - frame.t_ns <= self.config.late_frame_s * 1e9:
                    st.stale += 1  # a late frame of the episode that just ended: not a new episode
                    self.stats.stale += 1
                    return
                if not self._start(st, frame, now, wall_s, first_frame):
                    return
            self._append(st, frame, now, wall_s)

    @staticmethod
    def _start_kind(st: RigState, frame: EdgeFrame, first_frame: bool) -> tuple[str, str]:
        """("pressed" | "joined", why) for an episode about to start on ``frame``."""
        if st.armed or (first_frame and int(frame.index) == 0):
            return "pressed", ""
        why = {"interrupted": "the edge was silent and came back still recording",
               "edge_restart": "the edge restarted during the recording",
               "headset_silent": "the headset was silent and came back still recording",
               "max_length": "it goes on from a recording cut at max_episode_s"}.get(
            st.last_end, "the workstation came in on a recording already under way (it restarted, or "
                         "the edge was new to it)")
        return "joined", f"start not seen: {why}"

    def _start(self, st: RigState, frame: EdgeFrame, now: int, wall_s: float, first_frame: bool = False) -> bool:
        info = self.config.rigs.get(st.rig, RigInfo())
        start, start_detail = self._start_kind(st, frame, first_frame)
        guided = self.config.guided
        if guided is None:
            guided = any(_safe_call(c.guided, st.rig, default=False) for c in self.consumers)
        eid = self.store.new_episode_id(self.session, st.rig)
        meta = {
            "id": eid, "rig": st.rig, "task": frame.task, "session": self.session,
            "scene": info.scene or self.config.scene, "operator": info.operator or self.config.operator,
            "partial": bool(frame.partial), "guided": bool(guided), "started_at": wall_s,
            "first_index": int(frame.index), "epoch": st.epoch, "start": start,
        }
        if start_detail:
            meta["start_detail"] = start_detail
        if self.episode_meta is not None:
            meta.update(_safe_call(self.episode_meta, st.rig, default=None) or {})
        try:
            w = self.store.open_episode(meta)
        except StoreFullError as e:
            st.refused = True
            self.stats.refused_starts += 1
            log.error("rig %s: %s", st.rig, e)
            self._emit(st.rig, "interrupted", "", task=frame.task, partial=frame.partial,
                       detail=f"disk full: not recording ({self.store.status.free_bytes / 1e6:.0f} MB free)")
            return False
        st.state, st.writer, st.episode_id = "recording", w, eid
        st.armed = False
        st.task, st.partial, st.start_recv_ns = frame.task, bool(frame.partial), now
        st.seen, st.first_t_ns, st.last_t_ns = set(), None, None
        st.live = LiveMetrics(self.filters.image_reduce) if self._metrics is not None else None
        self.stats.episodes_started += 1
        if start == "joined":
            self.stats.fragments += 1
            log.warning("rig %s: recording episode %s as a fragment (%s)", st.rig, eid, start_detail)
        else:
            log.info("rig %s: recording episode %s (task %r%s)", st.rig, eid, frame.task,
                     ", partial" if frame.partial else "")
        self._emit(st.rig, "started", eid, task=frame.task, partial=bool(frame.partial),
                   detail=f"fragment: {start_detail}" if start_detail else "")
        for c in self.consumers:
            _safe_call(c.episode_started, st.rig, eid, meta)
        return True

    def _append(self, st: RigState, frame: EdgeFrame, now: int, wall_s: float) -> None:
        key = (int(frame.index), int(frame.t_ns))
        if key in st.seen:
            st.duplicates += 1
            self.stats.duplicates += 1
            return
        if st.last_t_ns is not None and frame.t_ns < st.last_t_ns:
            st.reordered += 1  # kept: the index puts it back in capture order
            self.stats.reordered += 1
        assert st.writer is not None
        try:
            st.writer.append(frame, now)
        except StoreFullError as e:
            self.store.mark_full(str(e))
            log.error("rig %s: %s; ending episode %s", st.rig, e, st.episode_id)
            self._end(st, "disk_full", wall_s, "disk full: recording stopped, what was recorded is kept")
            st.refused = True
            return
        except OSError as e:
            self.stats.errors += 1
            log.error("rig %s: cannot write episode %s: %s", st.rig, st.episode_id, e)
            self._end(st, "interrupted", wall_s, f"write error: {e.strerror or e}")
            st.refused = True
            return
        st.seen.add(key)
        if st.live is not None and self._metrics is not None:
            for view in self.filters.image_views:
                img = frame.wrist_image if view == "wrist" else frame.head_image
                if img is not None:
                    self._metrics.submit(st.live, key[0], key[1], view, img.data)
        st.last_t_ns = frame.t_ns if st.last_t_ns is None else max(st.last_t_ns, frame.t_ns)
        st.first_t_ns = frame.t_ns if st.first_t_ns is None else min(st.first_t_ns, frame.t_ns)
        st.frames_total += 1
        self.stats.frames += 1
        if (now - st.start_recv_ns) / 1e9 > self.config.max_episode_s:
            self._end(st, "max_length", wall_s, f"longer than max_episode_s={self.config.max_episode_s:g}")

    def _evict_idle(self) -> bool:
        """Forget the rig that has been idle longest, to make room for a new one."""
        idle = [st for st in self.rigs.values() if st.state == "idle"]
        if not idle:
            return False
        old = min(idle, key=lambda st: st.last_recv_ns)
        del self.rigs[old.rig]
        return True

    def tick(self, now_ns: int | None = None, wall: float | None = None) -> None:
        """Ends episodes of rigs silent for longer than ``silence_timeout_s``; finalises the logs kept
        when a finalise failed, once the store has room again."""
        self._retry_kept()
        now = self.clock_ns() if now_ns is None else now_ns
        wall_s = self.wall() if wall is None else wall
        limit = int(self.config.silence_timeout_s * 1e9)
        with self._lock:
            for st in self.rigs.values():
                if st.state == "recording" and now - st.last_recv_ns > limit:
                    silent = (now - st.last_recv_ns) / 1e9
                    log.warning("rig %s silent for %.1f s: ending episode %s as interrupted", st.rig, silent,
                                st.episode_id)
                    self._end(st, "interrupted", wall_s, f"no frame from the edge for {silent:.1f} s")

    # -- ending ---------------------------------------------------------------------------------
    def _end(self, st: RigState, reason: str, wall_s: float, detail: str) -> None:
        w, eid = st.writer, st.episode_id
        assert w is not None
        frames = w.frames
        dur = 0.0
        if frames > 1 and st.first_t_ns is not None and st.last_t_ns is not None:
            span = (st.last_t_ns - st.first_t_ns) / 1e9
            dur = span * frames / (frames - 1)  # N frames cover N periods, as the catalog counts it
        st.state, st.writer, st.episode_id, st.last_episode = "stopped", None, "", eid
        st.ended_t_ns = st.last_t_ns
        st.last_end = reason
        interrupted = reason in INTERRUPTED
        if interrupted:
            self.stats.interrupted += 1
        log.info("rig %s: episode %s %s after %d frames%s", st.rig, eid, reason, frames,
                 f" ({detail})" if detail else "")
        self._emit(st.rig, "interrupted" if interrupted else "stopped", eid, task=st.task, partial=st.partial,
                   frames=frames, duration_s=dur, detail=detail or reason)
        end = {"reason": reason, "detail": detail, "wall_time": wall_s, "duplicates": st.duplicates,
               "reordered": st.reordered}
        st.duplicates = st.reordered = 0
        live, st.live = st.live, None
        job = (st.rig, w, end, eid, live)
        if self._pool is None:
            self._finalise(*job)
        else:
            fut = self._pool.submit(self._finalise, *job)
            self._futures.add(fut)
            fut.add_done_callback(self._futures.discard)

    def _finalise(self, rig: str, w: EpisodeWriter, end: dict[str, Any], eid: str,
                  live: LiveMetrics | None = None) -> None:
        try:
            row = self.store.finalize(w, end)
        except Exception as e:
            self.stats.errors += 1
            log.exception("episode %s could not be finalised (its log stays for recovery)", eid)
            w.abandon()
            self._emit(rig, "interrupted", eid, detail=f"finalise failed: {e}")
            with self._lock:
                self._kept[eid] = rig  # tick() finalises it once the store has room again
            self._to_idle(rig, eid)
            return
        self.stats.episodes_finalised += 1
        if row is None:
            log.info("episode %s had no frame: nothing kept", eid)
        else:
            self.decide(row, live=live)
        if live is not None:
            live.closed = True
            live.values.clear()
        self._to_idle(rig, eid)

    def _retry_kept(self) -> None:
        with self._lock:
            if not self._kept or self.store.status.disk_full:
                return
            kept, self._kept = dict(self._kept), {}
        for eid in kept:
            try:
                rep = self.store.recover_kept(eid)
            except Exception as e:  # noqa: BLE001 - try again on a later tick
                log.warning("episode %s: finalising the kept log failed again: %s", eid, e)
                rep = None
            row = self.store.catalog.get(eid) if rep is not None and rep.kept else None
            if rep is None:
                with self._lock:
                    self._kept.setdefault(eid, kept[eid])
            elif row is not None:
                self.decide(row, event_first="recovered")

    def _to_idle(self, rig: str, eid: str) -> None:
        with self._lock:
            st = self.rigs.get(rig)
            if st is not None and st.state == "stopped" and st.last_episode == eid:
                st.state = "idle"

    def decide(self, row: EpisodeRow, event_first: str | None = None,
               live: LiveMetrics | None = None) -> Decision | None:
        """Run the filters on a finalised episode, record the decision, send accepted/rejected and,
        when accepted, hand the downsampled episode to the hooks and consumers."""
        try:
            ep = self.store.load_episode(row.id)
        except Exception as e:
            self.stats.errors += 1
            log.error("episode %s cannot be read for filtering: %s", row.id, e)
            return None
        dec = evaluate(ep, self.filters, cache_dir=self.store.metrics_dir, live=live)
        mem = ep.downsample(self.filters.memory_rate_hz) if dec.accepted else None
        try:
            self.store.catalog.set_decision(row.id, dec.accepted, dec.reason_dicts, dec.config,
                                            len(mem) if mem is not None else 0)
        except Exception as e:
            self.stats.errors += 1
            log.error("episode %s: could not store the filter decision: %s", row.id, e)
        self.last_decisions[row.id] = dec
        while len(self.last_decisions) > 256:  # recent decisions only: a long session must not grow memory
            self.last_decisions.pop(next(iter(self.last_decisions)))
        fresh = self.store.catalog.get(row.id) or row
        if event_first:
            self._emit(row.rig, event_first, row.id, task=row.task, partial=row.partial, frames=row.frames,
                       duration_s=row.duration_s, detail=row.note[:200])
        if dec.accepted:
            self.stats.accepted += 1
        else:
            self.stats.rejected += 1
            log.info("episode %s rejected: %s", row.id, "; ".join(f"{r.code}: {r.detail}" for r in dec.reasons))
        reasons = [f"{r.code}: {r.detail}"[:200] for r in dec.reasons][:32]
        if fresh.fragment:  # the person is told it does not count as a whole demonstration
            reasons.insert(0, "fragment: the start of this demonstration was not recorded; "
                              "not used for training by default")
        self._emit(row.rig, "accepted" if dec.accepted else "rejected", row.id, task=row.task,
                   partial=row.partial, frames=row.frames, duration_s=row.duration_s, reasons=reasons[:32])
        if mem is not None:
            mem.row = fresh
            for fn in [*self.accepted_hooks, *(c.episode_accepted for c in self.consumers)]:
                try:
                    fn(mem)
                except Exception:
                    self.stats.errors += 1
                    log.exception("episode-accepted hook %r failed on %s", fn, row.id)
        return dec

    def process_pending(self) -> int:
        """Filter episodes left pending (recovered at start-up, or a crash before the decision)."""
        n = 0
        for row in self.store.pending():
            self.decide(row, event_first="recovered" if row.recovered else None)
            n += 1
        return n

    # -- shutdown -------------------------------------------------------------------------------
    def end_all(self, reason: str = "shutdown", detail: str = "") -> int:
        wall_s = self.wall()
        n = 0
        with self._lock:
            for st in self.rigs.values():
                if st.state == "recording":
                    self._end(st, reason, wall_s, detail or reason)
                    n += 1
        return n

    def wait_idle(self, timeout: float | None = 30.0) -> bool:
        """Wait until every ended episode is finalised and filtered."""
        end = None if timeout is None else time.monotonic() + timeout
        while True:
            futs = list(self._futures)
            if not futs:
                return True
            for f in futs:
                left = None if end is None else max(0.0, end - time.monotonic())
                try:
                    f.result(timeout=left)
                except Exception:
                    pass
            if end is not None and time.monotonic() >= end:
                return not self._futures

    def close(self, reason: str = "shutdown") -> None:
        self.end_all(reason)
        self.wait_idle(timeout=None)
        if self._pool is not None:
            self._pool.shutdown(wait=True)
        if self._metrics is not None:
            self._metrics.stop()


def _safe_call(fn: Callable[..., Any], *args: Any, default: Any = None) -> Any:
    try:
        return fn(*args)
    except Exception:
        log.exception("consumer call %r failed", fn)
        return default


def _cfg_dict(cfg: RecorderConfig) -> dict[str, Any]:
    from dataclasses import asdict

    return asdict(cfg)
