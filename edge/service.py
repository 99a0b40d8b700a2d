"""The edge service: capture, merge, publish, device health (what ``egoguide edge run`` runs).

Threads: the camera capture thread, the encoder sampler, the headset link's receive thread, and a
control thread for the workstation's messages (Guidance / RecorderEvent / TaskList are forwarded to
the headset; TimeSyncRequests are answered, so the workstation can measure its offset to us). The
latest TaskList is kept: one that comes before any headset is known, or before a new headset (or
page) appears, is sent to it as soon as it is heard.

The main loop is a two-stage pipeline run by ``step()``, which sends one frame per call: each camera
frame is JPEG-encoded as soon as it is taken and queued with its time; the oldest queued frame is
merged and sent once ``merge.merge_delay_ms`` has passed since its time, or earlier once the merger
says everything it pairs with is in (``merge.early_release``; see edge/merge.py for why). While a
frame waits, the loop keeps taking camera frames, so the rate does not change and frames go out in
capture order. A full queue (``merge.max_queue``) merges its oldest frame at once: counted, logged
and shown in DeviceStatus ("merge" degraded), never dropped; ``close()`` sends what is still queued.
A camera that is down does not stop the stream: frames keep coming at ``frame_rate_hz`` with
WRIST_IMAGE missing.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from egoguide.common.ringbuffer import rate_from_times
from egoguide.common.service import ErrorCounter
from egoguide.edge.config import EdgeConfig, parse_hostport
from egoguide.edge.merge import Merger
from egoguide.hw.camera import CameraStream, JpegEncoder, open_camera
from egoguide.hw.headset import HeadsetLink, HeadsetLinkConfig
from egoguide.hw.rotary import CalibrationError, GripperCalibration, RotarySampler, open_rotary
from egoguide.protocol import (
    DeviceInfo,
    DeviceStatus,
    EdgeFrame,
    Guidance,
    Image,
    RecorderEvent,
    TaskList,
    TimeSyncRequest,
)
from egoguide.protocol.clocksync import TimeSyncServer
from egoguide.protocol.transport import open_transport

log = logging.getLogger(__name__)


class _Locked:
    def __init__(self, transport: Any) -> None:
        self._t = transport
        self._lock = threading.Lock()

    def send(self, msg: Any, **kw: Any) -> int:
        with self._lock:
            return int(self._t.send(msg, **kw))


def _camera_delay(path: str) -> int:
    """The latency file's camera delay in ns (0 without one); an unusable file is logged, not fatal."""
    from egoguide.common.latency_file import camera_delay_ns

    try:
        ns = camera_delay_ns(path)
    except ValueError as e:
        log.error("camera latency file unusable, no delay applied: %s", e)
        return 0
    if ns:
        log.info("camera timestamps corrected by %.2f ms (from %s)", -ns / 1e6, path)
    return ns


@dataclass
class Pending:
    """A captured frame waiting in the merge queue."""

    t_ns: int  # the frame time (capture time less the camera delay), edge clock
    image: Image | None  # already JPEG-encoded; None: no camera frame (camera down, or none configured)
    capture_t_ns: int  # the camera's own stamp (0 without a camera frame)
    due_ns: int  # merged at the latest then (monotonic)
    queued_ns: int
    jpeg_ms: float


OVERFLOW_DEGRADED_S = 10.0  # "merge" stays degraded this long after the queue last overflowed


def _pct(xs: list[float], q: float) -> float | None:
    if not xs:
        return None
    s = sorted(xs)
    return s[min(len(s) - 1, int(q * (len(s) - 1) + 0.5))]


class EdgeService:
    def __init__(self, cfg: EdgeConfig, key: bytes | None = None) -> None:
        self.cfg = cfg
        self.key = key
        self.index = 0
        self.frames_sent = 0
        self.started = time.monotonic()
        self.errors = ErrorCounter("edge", logger=log)
        self.uplink: Any = None
        self.headset: HeadsetLink | None = None
        self.web: Any = None  # the headset page's server (edge/webserver.py), when [web] enabled
        self.gripper: RotarySampler | None = None
        self.camera: CameraStream | None = None
        self.camera_delay_ns = 0  # camera-to-pose delay (latency file), subtracted from capture times
        w, h = cfg.resize() or (None, None)
        self.jpeg = JpegEncoder(cfg.camera.jpeg_quality, w, h, passthrough=cfg.camera.jpeg_passthrough)
        self.merger: Merger | None = None
        self.forwarded = {"Guidance": 0, "RecorderEvent": 0, "TaskList": 0}
        self.last_guidance_t = 0
        # the workstation's latest TaskList, and the headsets it has reached (by host: an IP, or "ws:<page>")
        self.task_list: TaskList | None = None
        self._task_list_t = 0.0  # when it came (monotonic s)
        self._task_list_to: set[str] = set()
        self._stop = threading.Event()
        self._control: threading.Thread | None = None
        self._next_status = 0.0
        # the merge queue (see the module docstring)
        self.queue: deque[Pending] = deque()
        self.queue_stats = {"queued": 0, "early": 0, "due": 0, "overflow": 0, "flushed": 0, "max_depth": 0}
        self._last_overflow_t = 0
        self._sent_times: deque[int] = deque(maxlen=128)
        self._last_take_t = 0  # when the last frame entered the queue (monotonic ns)
        self._last_capture_t = 0  # the camera stamp of the last camera frame taken
        self._last_frame_t = 0  # the camera stamp of the last camera frame sent
        self.metrics: dict[str, deque[float]] = {k: deque(maxlen=20000) for k in
                                                 ("jpeg_ms", "merge_ms", "send_ms", "cost_ms", "wait_ms",
                                                  "latency_ms", "pairing_error_ms")}

    # -- lifecycle ---------------------------------------------------------------------------------
    def start(self) -> EdgeService:
        """Open everything. A bad device string or an unusable port raises (a configuration error);
        a device that is absent does not: it is reported and retried."""
        cfg = self.cfg
        try:
            self._open_devices()
            self.uplink = open_transport(cfg.workstation.url, key=self.key, sender=cfg.edge.sender, clock="edge")
            self._uplink_send = _Locked(self.uplink)
            self._sync_server = TimeSyncServer(self._uplink_send)
            hcfg = HeadsetLinkConfig(
                bind=parse_hostport(cfg.headset.bind, "headset.bind"),
                exumi_bind=parse_hostport(cfg.headset.exumi_bind, "headset.exumi_bind") if cfg.headset.exumi_bind
                else None,
                address=cfg.headset.address, guidance_port=cfg.headset.guidance_port,
                sync_fast_hz=cfg.headset.sync_fast_hz, sync_slow_hz=cfg.headset.sync_slow_hz,
                clock_jump_ms=cfg.headset.clock_jump_ms, stale_s=cfg.headset.stale_s, sender=cfg.edge.sender)
            transport = None
            if cfg.web.enabled:  # the WebXR page: its WebSocket joins the link's UDP socket
                from egoguide.edge.webserver import start_headset_web
                self.web, transport = start_headset_web(cfg.web, self.key, hcfg)
            self.headset = HeadsetLink(hcfg, self.key, transport=transport).start()
        except BaseException:
            self.close()
            raise
        self.merger = Merger(cfg.merge, self.headset, self.gripper)
        fps = max(cfg.edge.frame_rate_hz, self.camera.camera.fps if self.camera is not None else 0.0)
        need = math.ceil(cfg.merge.merge_delay_ms / 1e3 * fps) + 1
        if need > cfg.merge.max_queue:
            log.warning("merge.max_queue = %d holds less than merge.merge_delay_ms = %g ms of frames at %g Hz "
                        "(%d): frames will be merged early; raise max_queue to %d", cfg.merge.max_queue,
                        cfg.merge.merge_delay_ms, fps, need, need + 2)
        self._control = threading.Thread(target=self._control_loop, name="edge-control", daemon=True)
        self._control.start()
        log.info("edge %s: EdgeFrames to %s; headset on %s%s", cfg.edge.sender, cfg.workstation.url,
                 cfg.headset.bind, f" (+exUMI on {cfg.headset.exumi_bind})" if cfg.headset.exumi_bind else "")
        return self

    def _open_devices(self) -> None:
        cfg = self.cfg
        if cfg.encoder.device:
            cal = None
            if cfg.encoder.calibration:
                try:
                    cal = GripperCalibration.load(cfg.encoder.calibration)
                except FileNotFoundError:
                    log.warning("no gripper calibration at %s: frames carry the raw angle but no width "
                                "(run: egoguide calibrate gripper --out %s)", cfg.encoder.calibration,
                                cfg.encoder.calibration)
                except (CalibrationError, OSError) as e:
                    log.error("gripper calibration unusable: %s", e)
            sensor = open_rotary(cfg.encoder.device)
            self.gripper = RotarySampler(sensor, cfg.encoder.rate_hz, cal if cal and cal.counts == sensor.counts
                                         else None, max_gap_ms=cfg.encoder.max_gap_ms,
                                         max_hold_ms=cfg.encoder.hold_ms).start()
        if cfg.camera.device:
            self.camera_delay_ns = _camera_delay(cfg.camera.latency_file)
            self.camera = CameraStream(open_camera(cfg.camera.device)).start()

    def wait_ready(self, timeout_s: float, stop: threading.Event | None = None) -> bool:
        """Wait for first data from every configured device (True), or give up after ``timeout_s``."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end and not (stop is not None and stop.is_set()):
            cam_ok = self.camera is None or self.camera.frames > 0
            enc_ok = self.gripper is None or self.gripper.samples > 0
            if cam_ok and enc_ok:
                return True
            time.sleep(0.05)
        return False

    def close(self) -> None:
        self._stop.set()
        if self._control is not None:
            self._control.join(timeout=2.0)
        if self.uplink is not None and self.merger is not None:
            try:
                self.flush()
            except Exception as e:  # noqa: BLE001 - shutting down: say so, close the rest anyway
                log.error("could not send the %d queued frames at shutdown: %s", len(self.queue), e)
        for part in (self.camera, self.gripper, self.headset):
            if part is not None:
                part.stop()
        if self.web is not None:
            self.web.stop()
        if self.uplink is not None:
            self.uplink.close()
        if self.cfg.edge.metrics_file:
            try:
                Path(self.cfg.edge.metrics_file).write_text(json.dumps(self.metrics_summary(raw=True)))
            except OSError as e:
                log.error("cannot write metrics to %s: %s", self.cfg.edge.metrics_file, e)

    # -- workstation messages ------------------------------------------------------------------------
    def _control_loop(self) -> None:
        while not self._stop.is_set():
            try:
                r = self.uplink.recv(timeout=0.1)
            except Exception as e:  # noqa: BLE001 - keep answering the workstation whatever happens
                if self._stop.is_set():
                    return
                self.errors.add("control", f"{type(e).__name__}: {e}")
                self._stop.wait(0.1)
                continue
            self._control_tick()
            if r is None:
                continue
            msg = r.msg
            if isinstance(msg, TimeSyncRequest):
                self._sync_server.on_message(r)
            elif isinstance(msg, TaskList):
                self.forwarded["TaskList"] += 1
                self._new_task_list(msg)
            elif isinstance(msg, (Guidance, RecorderEvent)):
                self.forwarded[type(msg).__name__] += 1
                if isinstance(msg, Guidance):
                    self.last_guidance_t = time.monotonic_ns()
                if self.headset is not None:
                    self.headset.forward(msg)

    def _control_tick(self) -> None:
        """Once per control-loop turn: hand the cached TaskList to a headset that appeared since."""
        try:
            self._deliver_task_list()
        except Exception as e:  # noqa: BLE001 - the control loop must keep answering the workstation
            self.errors.add("task_list", f"{type(e).__name__}: {e}")

    # -- the task list ---------------------------------------------------------------------------------
    def _new_task_list(self, msg: TaskList) -> None:
        self.task_list = msg
        self._task_list_t = time.monotonic()
        self._task_list_to = set()
        h = self.headset
        if h is None:
            return
        if h.headset_addr is None:
            # No headset heard yet: the link would drop it. Pages already connected get it now (and
            # pages that connect later get it from the web server, which keeps the last one); a UDP
            # headset gets it from _deliver_task_list once its first packet arrives.
            if self.web is not None:
                ws = self.web.transport
                for peer in ws.connected():
                    if ws.send(msg, addr=peer.addr):
                        self._task_list_to.add(peer.addr[0])
                ws.last_task_list = msg
            return
        self._deliver_task_list()

    def _deliver_task_list(self) -> None:
        msg, h = self.task_list, self.headset
        if msg is None or h is None:
            return
        addr = h.headset_addr
        if addr is None or addr[0] in self._task_list_to:
            return
        if self.web is not None and isinstance(addr[0], str) and addr[0].startswith("ws:"):
            ws = self.web.transport
            peer = ws.peers.get(addr[0][3:])
            if peer is not None and peer.conn is not None and ws.last_task_list is msg \
                    and peer.connected_at >= self._task_list_t:
                self._task_list_to.add(addr[0])  # the web server handed it to the page when it connected
                return
        if h.forward(msg):
            self._task_list_to.add(addr[0])

    # -- one frame -----------------------------------------------------------------------------------
    def step(self) -> EdgeFrame:
        """Send one EdgeFrame, the oldest in the merge queue once it is due; meanwhile take (and encode)
        camera frames, or tick at ``frame_rate_hz`` while the camera is down."""
        assert self.merger is not None
        mcfg = self.cfg.merge
        while True:
            now = time.monotonic_ns()
            q = self.queue
            if q:
                head = q[0]
                if now >= head.due_ns:
                    self.queue_stats["due"] += 1
                    return self._send(q.popleft())
                if mcfg.early_release and self.merger.ready(head.t_ns, now):
                    self.queue_stats["early"] += 1
                    return self._send(q.popleft())
            take_by = self._take_deadline(now)
            wake = min(take_by, q[0].due_ns) if q else take_by
            f = None
            if q and mcfg.early_release and self.headset is not None:
                # Sleep on the headset's packets (early release), up to when the next camera frame is due.
                self.merger.wait_ready(q[0].t_ns, min(wake, self._camera_expected(now, take_by)))
                if self.camera is not None:
                    f = self.camera.get(timeout=0)
            elif self.camera is not None:
                f = self.camera.get(timeout=max(0.0, (wake - now) / 1e9))
            elif wake > now:
                time.sleep((wake - now) / 1e9)
            now = time.monotonic_ns()
            if f is None and now < take_by:
                continue  # something else is due (or the headset woke us): look again
            forced = self._enqueue(f, now)  # a camera frame, or the tick of a missing one
            if forced is not None:
                return forced

    def _take_deadline(self, now: int) -> int:
        """By when the next frame must enter the queue: a live camera sets the pace (with slack for its
        jitter); once it has missed a frame, our own tick does, so the stream keeps its rate."""
        period = 1e9 / self.cfg.edge.frame_rate_hz
        if self.camera is None:
            return int(self._last_take_t + period) if self._last_take_t else now
        cam_period = 1e9 / max(self.camera.camera.fps, 0.1)
        if not self._last_take_t:
            return int(now + 1.5 * cam_period)
        live = self._last_capture_t and now - self._last_capture_t < 2 * cam_period
        return int(self._last_take_t + (1.5 * cam_period if live else period))

    def _camera_expected(self, now: int, take_by: int) -> int:
        """When to look at the camera again while waiting on the headset: its next frame's expected
        arrival, then every 2 ms until it comes (or the tick replaces it)."""
        if self.camera is None or not self._last_capture_t:
            return take_by
        due = int(self._last_capture_t + 1e9 / max(self.camera.camera.fps, 0.1) + 1_000_000)
        return min(take_by, due if due > now else now + 2_000_000)

    def _enqueue(self, f: Any, now: int) -> EdgeFrame | None:
        """Queue a camera frame (JPEG-encoded now) or, with f None, a frame without a wrist image.
        Returns the frame sent to make room when the queue was full."""
        self._last_take_t = now
        c0 = time.perf_counter()
        image = None
        if f is not None:
            self._last_capture_t = f.t_ns
            t = f.t_ns - self.camera_delay_ns
            try:
                image = self.jpeg.encode_frame(f)
            except Exception as e:  # noqa: BLE001 - one bad frame must not end the stream
                self.errors.add("jpeg", str(e))
        else:
            t = now
        jpeg_ms = (time.perf_counter() - c0) * 1e3
        mcfg = self.cfg.merge
        p = Pending(t_ns=t, image=image, capture_t_ns=f.t_ns if f is not None else 0,
                    due_ns=t + int(mcfg.merge_delay_ms * 1e6), queued_ns=now, jpeg_ms=jpeg_ms)
        forced = None
        if len(self.queue) >= mcfg.max_queue:
            # Never drop: merge the oldest now, with whatever has arrived for it, and say so.
            self.queue_stats["overflow"] += 1
            self._last_overflow_t = now
            self.errors.add("merge_queue", f"merge queue full ({mcfg.max_queue} frames): frame merged "
                                           f"{(self.queue[0].due_ns - now) / 1e6:.0f} ms early")
            forced = self.queue.popleft()
        self.queue.append(p)
        self.queue_stats["queued"] += 1
        self.queue_stats["max_depth"] = max(self.queue_stats["max_depth"], len(self.queue))
        return self._send(forced) if forced is not None else None

    def _send(self, p: Pending) -> EdgeFrame:
        assert self.merger is not None
        c2 = time.perf_counter()
        wait_ms = (time.monotonic_ns() - p.queued_ns) / 1e6
        frame = self.merger.merge(self.index, p.t_ns, p.image)
        c3 = time.perf_counter()
        self.index += 1
        n = self._uplink_send.send(frame)
        c4 = time.perf_counter()
        sent_t = time.monotonic_ns()
        self._sent_times.append(sent_t)
        if n:
            self.frames_sent += 1
        if p.capture_t_ns:
            self._last_frame_t = p.capture_t_ns
        m = self.metrics
        m["jpeg_ms"].append(p.jpeg_ms)
        m["wait_ms"].append(wait_ms)
        m["merge_ms"].append((c3 - c2) * 1e3)
        m["send_ms"].append((c4 - c3) * 1e3)
        m["cost_ms"].append(p.jpeg_ms + ((c3 - c2) + (c4 - c3)) * 1e3)
        if p.capture_t_ns:
            m["latency_ms"].append((sent_t - p.t_ns) / 1e6)
        if frame.pairing_error_ns is not None:
            m["pairing_error_ms"].append(frame.pairing_error_ns / 1e6)
        return frame

    def flush(self) -> int:
        """Merge and send every queued frame now (at shutdown); returns how many."""
        n = 0
        while self.queue:
            self._send(self.queue.popleft())
            self.queue_stats["flushed"] += 1
            n += 1
        return n

    # -- health ------------------------------------------------------------------------------------
    def devices(self) -> list[DeviceInfo]:
        out = []
        if self.camera is not None:
            out.append(self.camera.info())
        if self.gripper is not None:
            out.append(self.gripper.info())
        if self.headset is not None:
            out.append(self.headset.info())
        if self.web is not None:
            out.append(self.web.info())
        if self.merger is not None:
            out.append(self.merge_info())
        if self.uplink is not None:
            st = self.uplink.stats
            sent_err = st.errors_by_code.get("send", 0)
            out.append(DeviceInfo(name="uplink", state="degraded" if sent_err and st.last_error.startswith("send")
                                  else "ok", rate_hz=0.0, drops=st.dropped,
                                  errors=sent_err + st.malformed + st.unauthenticated + st.replayed,
                                  last_error=st.last_error[:200], backend=self.cfg.workstation.url[:200]))
        return out

    def merge_info(self) -> DeviceInfo:
        """The merge queue as a device: its output rate, and frames it had to merge early (queue full)."""
        now = time.monotonic_ns()
        mcfg, qs = self.cfg.merge, self.queue_stats
        recent = qs["overflow"] and now - self._last_overflow_t < OVERFLOW_DEGRADED_S * 1e9
        rate = rate_from_times([t for t in self._sent_times if now - t < 2e9], now)
        err = (f"{qs['overflow']} frames merged before their delay: queue full ({mcfg.max_queue})"
               if qs["overflow"] else "")
        return DeviceInfo(name="merge", state="degraded" if recent else "ok", rate_hz=round(rate, 1),
                          drops=qs["overflow"], errors=0, last_error=err[:200],
                          backend=f"delay {mcfg.merge_delay_ms:g} ms{', early release' if mcfg.early_release else ''}"
                                  f", queue {len(self.queue)}/{mcfg.max_queue}")

    def status_line(self) -> str:
        parts = ([self.web.status()] if self.web is not None else []) + [f"{self.frames_sent} frames sent"]
        lat = _pct(list(self.metrics["latency_ms"])[-200:], 0.99)
        if lat is not None:
            parts.append(f"p99 capture-to-send {lat:.1f} ms")
        for d in self.devices():
            if d.name in ("uplink", "headset-web") or (d.name == "merge" and d.state == "ok"):
                continue  # the page has its own part above; the merge queue only when it is in trouble
            s = f"{d.name} {d.state}"
            if d.rate_hz:
                s += f" {d.rate_hz:g} Hz"
            if d.state in ("degraded", "down") and d.last_error:
                s += f" ({d.last_error[:60]})"
            parts.append(s)
        if self.headset is not None and self.headset.clock_synced:
            parts.append(f"clock ±{self.headset.uncertainty_ns(time.monotonic_ns()) / 1e6:.1f} ms")
        return "; ".join(parts)

    def device_status(self) -> DeviceStatus:
        return DeviceStatus(devices=self.devices(), uptime_s=round(time.monotonic() - self.started, 3),
                            frames_sent=self.frames_sent, status=self.status_line()[:250])

    def maybe_send_status(self, now: float | None = None) -> bool:
        now = time.monotonic() if now is None else now
        if now < self._next_status:
            return False
        self._next_status = now + self.cfg.edge.status_interval_s
        self._uplink_send.send(self.device_status())
        return True

    def metrics_summary(self, raw: bool = False) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for k, v in self.metrics.items():
            xs = list(v)
            out[k] = {"n": len(xs), "p50": _pct(xs, 0.5), "p99": _pct(xs, 0.99), "max": max(xs) if xs else None}
            if raw:
                out[k]["values"] = xs
        out["merge_counts"] = dict(self.merger.counts) if self.merger else {}
        out["jpeg"] = {"passed_through": self.jpeg.passed, "encoded": self.jpeg.encoded, "refused": self.jpeg.refused}
        out["queue"] = {**self.queue_stats, "merge_delay_ms": self.cfg.merge.merge_delay_ms,
                        "early_release": self.cfg.merge.early_release, "max_queue": self.cfg.merge.max_queue}
        out["headset"] = self.headset.summary() if self.headset else {}
        out["frames_sent"] = self.frames_sent
        return out
