"""``egoguide workstation run``: the workstation daemon.

One main loop (the thread systemd's watchdog watches) receives from every ingest transport, hands each
message to ``Ingest`` (session log, recorder, consumers), ends silent episodes, sends READY=1 /
WATCHDOG=1 / STATUS= through ``hw.service``, and re-creates the disk reserve when space is back.
Finalising and filtering run on the recorder's background thread; guidance on its consumers' own
threads; replies (RecorderEvent, Guidance, TaskList) go back to each edge at the address its frames
came from, and onto the LCM bus when one is configured.
"""

from __future__ import annotations

import logging
import select
import socket
import threading
import time
from collections import deque
from dataclasses import replace
from typing import Any

from egoguide.common.service import Service
from egoguide.protocol import Envelope, Guidance, TaskList, encode, load_key
from egoguide.protocol.channels import channel_for
from egoguide.protocol.clocksync import TimeSyncClient, TimeSyncServer
from egoguide.protocol.transport import Transport, TransportError, open_transport
from egoguide.protocol.transport.udp import UdpTransport
from egoguide.workstation.config import WorkstationConfig
from egoguide.workstation.consumers import ConsumerContext, FrameConsumer, load_consumer
from egoguide.workstation.ingest import Ingest
from egoguide.workstation.recorder import Recorder
from egoguide.workstation.sessionlog import SessionLog, floors_for_store
from egoguide.workstation.store import Store
from egoguide.workstation.toolpoint import ToolPoint

log = logging.getLogger(__name__)


class WorkstationDaemon:
    def __init__(self, cfg: WorkstationConfig, service: Service | None = None,
                 consumers: list[FrameConsumer] | None = None) -> None:
        self.cfg = cfg
        self.svc = service or Service("egoguide-workstation", status_interval_s=cfg.status_interval_s)
        self.key = load_key(cfg.key_file) if cfg.key_file else None
        self.extra_consumers = list(consumers or [])
        self.transports: list[Transport] = []
        self.bus: Transport | None = None
        self.bus_is_ingest = False
        self._send_lock = threading.Lock()
        self.sent: dict[str, int] = {}
        self.sent_hooks: list[Any] = []  # fn(rig, msg) after every reply sent (the dashboard watches them)
        self.send_errors = 0
        self.store: Store | None = None
        self.started = False
        self._last_house = 0.0
        self._last_tasks = 0.0
        # Replies produced off the main loop (finalising thread, guidance workers) are queued and sent
        # (and logged) by the main loop, so the session log is in the order the loop acted in.
        self._outq: deque[tuple[str, Any, bool]] = deque(maxlen=10_000)
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._loop_thread: threading.Thread | None = None

    # -- start / stop ---------------------------------------------------------------------------
    def start(self) -> None:
        cfg = self.cfg
        self._loop_thread = threading.current_thread()
        # handeye.json: the controller pose becomes the tool point at ingest (workstation/toolpoint.py)
        self.tool_point = ToolPoint.from_files(cfg.ingest.tool_calibration, cfg.ingest.tool_calibrations)
        self.store = Store(cfg.store_path, cfg.store)
        for rep in self.store.status.recovered:
            log.warning("recovered %s: %s", rep.episode_id, rep.note)
        # A [[consumers]] table: factory = "module:callable"; every other key (and an optional
        # options = {...} table) is passed to the factory.
        self.consumers = [*self.extra_consumers, *(
            load_consumer(c["factory"], {**{k: v for k, v in c.items() if k not in ("factory", "options")},
                                         **c.get("options", {})}) for c in cfg.consumers)]
        if cfg.dashboard.enabled:  # the web dashboard: a consumer that also reads the daemon's state
            from egoguide.workstation.dashboard import DashboardService

            self.consumers.append(DashboardService(cfg.dashboard, daemon=self))
        notes = _SessionNotes(self)  # each episode's start (guided, scene, ...) into the session log
        self.recorder = Recorder(self.store, cfg.recorder, cfg.filters, on_event=self._on_event,
                                 consumers=[*self.consumers, notes], episode_meta=self.tool_point.episode_meta)
        self.session = self.recorder.session
        # The store's free-space floor governs the session log too (usually the same disk), with
        # margins that leave the store room to start and finalise episodes (floors_for_store).
        log_floor, log_resume = floors_for_store(cfg.store.min_free_mb, cfg.store.reserve_mb)
        self.session_log = (SessionLog(cfg.session_dir, self.session, cfg.session_log.max_file_mb,
                                       min_free_mb=log_floor, resume_free_mb=log_resume)
                            if cfg.session_log.enabled else None)
        if self.session_log is not None:  # what the session is travels in its log (egoguide replay)
            self.session_log.describe(session_description(cfg, self.session, self.consumers, self.tool_point))
        for url in cfg.ingest.urls:
            self.transports.append(open_transport(url, key=self.key, sender=cfg.name, clock="workstation"))
        if cfg.ingest.lcm_url:
            if cfg.ingest.lcm_url in cfg.ingest.urls:
                self.bus = self.transports[cfg.ingest.urls.index(cfg.ingest.lcm_url)]
                self.bus_is_ingest = True
            else:
                self.bus = open_transport(cfg.ingest.lcm_url, key=self.key, sender=cfg.name, clock="workstation",
                                          subscribe=None, channel_prefix=cfg.ingest.channel_prefix)
        self.ingest = Ingest(self.recorder, self.consumers, own_name=cfg.name, session_log=self.session_log,
                             key=self.key, republish=self._republish if self.bus is not None else None,
                             channel_prefix=cfg.ingest.channel_prefix, tool_point=self.tool_point)
        self.sync_server = TimeSyncServer(_Replier(self))
        ctx = ConsumerContext(publish=self.publish, store=self.store, recorder_state=self.recorder.state)
        for c in self.consumers:
            c.start(ctx)
        # Episodes recovered at start-up (or left undecided by a crash) are filtered now.
        n = self.recorder.process_pending()
        if n:
            log.info("filtered %d episode(s) left pending by the last run", n)
        self.started = True
        where = ", ".join(repr(t) for t in self.transports)
        self.svc.ready(f"listening on {where}; store {cfg.store_path}; session {self.session}")

    def stop(self) -> None:
        if not self.started:
            return
        self.started = False
        self.recorder.close("shutdown")
        self._flush_outq()
        for c in self.consumers:
            try:
                c.stop()
            except Exception:
                log.exception("consumer %s failed to stop", getattr(c, "name", c))
        for t in self.transports:
            t.close()
        if self.bus is not None and not self.bus_is_ingest:
            self.bus.close()
        if self.session_log is not None:
            self.session_log.close()
        if self.store is not None:
            self.store.close()
        self._wake_r.close()
        self._wake_w.close()

    def run(self) -> int:
        self.svc.install_signal_handlers()
        try:
            self.start()
        except (TransportError, OSError, ValueError) as e:
            log.error("cannot start: %s", e)
            self.svc.stop(f"failed to start: {e}")
            return 1
        try:
            while not self.svc.stopping:
                self.step(0.05)
        finally:
            self.svc.notifier.stopping("stopping: finalising open episodes")
            self.stop()
            self.svc.stop(f"stopped ({self.svc.stop_reason or 'done'})")
        return 0

    # -- the loop -------------------------------------------------------------------------------
    def step(self, timeout: float = 0.05) -> int:
        """One iteration: receive what is there (waiting up to ``timeout``), send queued replies, then
        housekeeping."""
        n = 0
        fds: dict[int, Transport | None] = {self._wake_r.fileno(): None}
        for t in self.transports:
            try:
                fds[t.fileno()] = t  # type: ignore[attr-defined]  # not every Transport has one (AttributeError: skipped)
            except (AttributeError, OSError):
                pass
        try:
            ready, _, _ = select.select(list(fds), [], [], timeout)
        except InterruptedError:
            ready = []
        for fd in ready:
            src = fds[fd]
            if src is None:
                try:
                    while self._wake_r.recv(4096):
                        pass
                except (BlockingIOError, OSError):
                    pass
            else:
                n += self._drain(src)
        self._flush_outq()
        self._housekeeping()
        return n

    def _drain(self, t: Transport, limit: int = 500) -> int:
        n = 0
        while n < limit:
            r = t.recv(timeout=0)
            if r is None:
                break
            n += 1
            self._handle(r, t)
        return n

    def _handle(self, r: Any, t: Transport) -> None:
        env: Envelope = r.env
        # Arrival: the kernel's receive stamp where the transport has one (a busy loop reading late
        # must not look like a silent edge), as wall time for the log and monotonic for the recorder.
        now_wall_ns, now_mono = time.time_ns(), time.monotonic_ns()
        kt = getattr(r, "kernel_t_ns", None)
        if kt:
            wall_ns = min(int(kt), now_wall_ns)
            mono = min(r.recv_t_ns, now_mono - (now_wall_ns - wall_ns))
        else:
            wall_ns, mono = now_wall_ns, r.recv_t_ns
        wall = wall_ns / 1e9
        if self.sync_server.on_message(r):
            self.ingest.handle(env, mono, wall, r.addr, t)
            return
        lk = self.ingest.links.get(env.sender)
        if lk is not None and lk.sync is not None and lk.sync.on_message(r):
            return
        self.ingest.handle(env, mono, wall, r.addr, t)
        lk = self.ingest.links.get(env.sender)
        if lk is not None and lk.sync is None and self.cfg.ingest.clock_sync and r.addr is not None \
                and env.sender != self.cfg.name:
            lk.sync = TimeSyncClient(_Replier(self, env.sender), fast_count=20)

    def _housekeeping(self) -> None:
        now = time.monotonic()
        self.recorder.tick()
        for lk in self.ingest.links.values():
            if lk.sync is not None and lk.addr is not None:
                try:
                    lk.sync.poll()
                except Exception as e:  # a send error is counted by the transport; never stop the loop
                    log.debug("time sync to %s: %s", lk.rig, e)
        if self.cfg.ingest.tasks and now - self._last_tasks >= 2.0:
            self._last_tasks = now
            for rig in list(self.ingest.links):
                self.send_to_rig(rig, TaskList(tasks=list(self.cfg.ingest.tasks)))
        if now - self._last_house >= 1.0:
            self._last_house = now
            assert self.store is not None
            for t in self.transports:
                if isinstance(t, UdpTransport):
                    # recv(timeout=0) with nothing queued lets stale partial messages expire (and be
                    # counted); a flood of fragments that never complete is otherwise held and
                    # never shows until the next datagram arrives.
                    self._drain(t)
            self.store.housekeeping()
        self.svc.tick(self.status_line())

    # -- sending --------------------------------------------------------------------------------
    def reply_addr(self, rig: str) -> tuple[str, int] | None:
        lk = self.ingest.links.get(rig)
        if lk is None or lk.addr is None:
            return None
        port = self.cfg.ingest.reply_port or lk.addr[1]
        return (lk.addr[0], port)

    def send_to_rig(self, rig: str, msg: Any, bus: bool = True) -> bool:
        """Send ``msg`` to ``rig``'s edge (unicast, on the transport its frames arrive on), log it,
        and publish it on the bus. From another thread it is queued for the main loop."""
        if self._loop_thread is not None and threading.current_thread() is not self._loop_thread \
                and self.started:
            self._outq.append((rig, msg, bus))
            try:
                self._wake_w.send(b"x")
            except (BlockingIOError, OSError):
                pass
            return True
        return self._send_now(rig, msg, bus)

    def _flush_outq(self) -> None:
        while self._outq:
            rig, msg, bus = self._outq.popleft()
            self._send_now(rig, msg, bus)

    def _send_now(self, rig: str, msg: Any, bus: bool = True) -> bool:
        lk = self.ingest.links.get(rig)
        addr = self.reply_addr(rig)
        ok = False
        with self._send_lock:
            t = lk.transport if lk is not None else None
            data = None
            try:
                if isinstance(t, UdpTransport) and addr is not None:
                    data = t.encoder.encode(msg)
                    ok = t.send_encoded(data, addr) > 0
                elif t is self.bus and t is not None:  # the edge publishes on the bus: answer there
                    ok = t.send(msg) > 0
            except Exception as e:  # a send error must not reach the recorder or the loop
                self.send_errors += 1
                log.debug("send to %s failed: %s", rig, e)
            if bus and self.bus is not None and t is not self.bus and msg.TYPE in self.cfg.ingest.republish:
                try:
                    self.bus.send(msg)
                except Exception as e:
                    self.send_errors += 1
                    log.debug("bus publish failed: %s", e)
            if self.session_log is not None:
                if data is None:
                    data = encode(msg, self.key, sender=self.cfg.name, clock="workstation", t_ns=time.monotonic_ns())
                self.session_log.write(channel_for(msg.TYPE, self.cfg.ingest.channel_prefix), data)
            self.sent[msg.TYPE] = self.sent.get(msg.TYPE, 0) + 1
        for fn in self.sent_hooks:
            try:
                fn(rig, msg)
            except Exception:  # an observer's bug must not reach the loop
                log.exception("send hook %r failed", fn)
        return ok

    def _on_event(self, rig: str, ev: Any) -> None:
        self.send_to_rig(rig, ev)

    def publish(self, rig: str, msg: Any) -> None:
        """For consumers: a Guidance gets the recorder's state and episode, then goes to the rig."""
        if isinstance(msg, Guidance):
            state, eid = self.recorder.state(rig)
            msg = replace(msg, recorder_state=state, episode_id=eid)
        self.send_to_rig(rig, msg)

    def _republish(self, channel: str, data: bytes, env: Envelope) -> None:
        if self.bus is None or self.bus_is_ingest or env.type not in self.cfg.ingest.republish:
            return
        try:
            self.bus.send_encoded(data, channel)  # type: ignore[attr-defined]  # an lcm:// or memq:// LcmTransport
        except Exception as e:
            self.send_errors += 1
            log.debug("republish failed: %s", e)

    # -- status ---------------------------------------------------------------------------------
    def status_line(self) -> str:
        st = self.store.status if self.store is not None else None
        rec = self.recorder
        parts = []
        recording = [r for r, s in rec.states().items() if s == "recording"]
        parts.append(f"{len(self.ingest.links)} rig(s)" + (f", recording {','.join(recording)}" if recording else ""))
        s = rec.stats
        parts.append(f"{s.accepted} accepted, {s.rejected} rejected, {s.interrupted} interrupted"
                     + (f", {s.fragments} fragments" if s.fragments else ""))
        if st is not None:
            parts.append(("DISK FULL: not recording, " if st.disk_full else "") + f"{st.free_bytes / 1e9:.1f} GB free")
        bad = sum(bad_packets(t) for t in self.transports)
        if bad:
            parts.append(f"{bad} bad packets")
        if self.session_log is not None and self.session_log.error:
            parts.append(self.session_log.error)
        for c in self.consumers:
            try:
                line = c.status()
            except Exception:
                line = ""
            if line:
                parts.append(line)
        return " | ".join(parts)


def bad_packets(t: Transport) -> int:
    """What reached us and was refused: undecodable, unauthenticated, replayed, and messages lost in
    reassembly (never-completing, inconsistent or evicted fragments: a UDP transport counts those
    in its reassembler, not in ``malformed``)."""
    st = t.stats
    reasm = getattr(t, "reassembler", None)
    return st.malformed + st.unauthenticated + st.replayed + (reasm.stats.dropped if reasm is not None else 0)


def session_description(cfg: WorkstationConfig, session: str, consumers: list[FrameConsumer],
                        tool_point: ToolPoint) -> dict[str, Any]:
    """The session log's description of a session (``SessionLog.describe``; ``egoguide replay``)."""
    from dataclasses import asdict

    rec = asdict(cfg.recorder)
    rec["session"] = session
    if rec.get("guided") is None:
        rec["guided"] = "auto"
    return {"session": session, "host": socket.gethostname(), "workstation": cfg.name, "started_at": time.time(),
            "recorder": rec, "filters": cfg.filters.as_dict(),
            "consumers": [getattr(c, "name", type(c).__name__) for c in consumers],
            "consumer_config": list(cfg.consumers), "tool_calibration": tool_point.identities()}


class _SessionNotes(FrameConsumer):
    """Writes each episode's start into the session log (the recorder's own view of it)."""

    name = "session-notes"

    def __init__(self, d: WorkstationDaemon) -> None:
        self.d = d

    def offer_frame(self, rig: str, frame: Any) -> None:
        pass

    def episode_started(self, rig: str, episode_id: str, meta: dict[str, Any]) -> None:
        if self.d.session_log is not None:
            self.d.session_log.note("episode", rig=rig, id=episode_id, **{
                k: meta.get(k) for k in ("first_index", "guided", "scene", "operator", "task", "partial", "start",
                                         "epoch", "tool_calibration")})


class _Replier:
    """A transport-like object for clock sync: sends through the daemon to one rig (or the sender)."""

    def __init__(self, d: WorkstationDaemon, rig: str | None = None) -> None:
        self.d, self.rig = d, rig

    def send(self, msg: Any, *, channel: str | None = None, addr: tuple[str, int] | None = None) -> int:
        if self.rig is not None:
            return int(self.d.send_to_rig(self.rig, msg, bus=False))
        # A reply to whoever asked: through the first unicast transport, to ``addr``.
        for t in self.d.transports:
            if addr is not None and isinstance(t, UdpTransport):
                return t.send(msg, addr=addr)
        return 0
