"""The edge service: capture, merge, publish, device health (what ``egoguide edge run`` runs).

Threads: the camera capture thread, the encoder sampler, the headset link's receive thread, and a
control thread for the workstation's messages (Guidance / RecorderEvent / TaskList are forwarded to
the headset; TimeSyncRequests are answered, so the workstation can measure its offset to us). The
main loop does one frame per ``step()``: take the newest camera frame, JPEG-encode it, wait briefly
for the headset sample after it, merge, send. A camera that is down does not stop the stream: frames
keep coming at ``frame_rate_hz`` with WRIST_IMAGE missing.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any

from egoguide.protocol import (
    DeviceInfo,
    DeviceStatus,
    EdgeFrame,
    Guidance,
    RecorderEvent,
    TaskList,
    TimeSyncRequest,
)
from egoguide.protocol.clocksync import TimeSyncServer
from egoguide.protocol.transport import open_transport

from ..hw.camera import CameraStream, JpegEncoder, open_camera
from ..hw.headset import HeadsetLink, HeadsetLinkConfig
from ..hw.rotary import CalibrationError, GripperCalibration, RotarySampler, open_rotary
from ..hw.service import ErrorCounter
from .config import EdgeConfig, parse_hostport
from .merge import Merger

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
    from ..hw.calibration.latency import camera_delay_ns

    try:
        ns = camera_delay_ns(path)
    except ValueError as e:
        log.error("camera latency file unusable, no delay applied: %s", e)
        return 0
    if ns:
        log.info("camera timestamps corrected by %.2f ms (from %s)", -ns / 1e6, path)
    return ns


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
        self.jpeg = JpegEncoder(cfg.camera.jpeg_quality, *(cfg.resize() or (None, None)))
        self.merger: Merger | None = None
        self.forwarded = {"Guidance": 0, "RecorderEvent": 0, "TaskList": 0}
        self.last_guidance_t = 0
        self._stop = threading.Event()
        self._control: threading.Thread | None = None
        self._next_status = 0.0
        self._last_emit_t = 0  # when the last frame was emitted (monotonic ns)
        self._last_frame_t = 0  # capture time of the last camera frame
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
                from .webserver import start_headset_web
                self.web, transport = start_headset_web(cfg.web, self.key, hcfg)
            self.headset = HeadsetLink(hcfg, self.key, transport=transport).start()
        except BaseException:
            self.close()
            raise
        self.merger = Merger(cfg.merge, self.headset, self.gripper)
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
                                "(run: egoguide calibrate gripper --output %s)", cfg.encoder.calibration,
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
            if r is None:
                continue
            msg = r.msg
            if isinstance(msg, TimeSyncRequest):
                self._sync_server.on_message(r)
            elif isinstance(msg, (Guidance, RecorderEvent, TaskList)):
                self.forwarded[type(msg).__name__] += 1
                if isinstance(msg, Guidance):
                    self.last_guidance_t = time.monotonic_ns()
                if self.headset is not None:
                    self.headset.forward(msg)

    # -- one frame -----------------------------------------------------------------------------------
    def step(self) -> EdgeFrame:
        """Produce and send one EdgeFrame; blocks until the next camera frame (or the tick while the
        camera is down)."""
        assert self.merger is not None
        period = 1.0 / self.cfg.edge.frame_rate_hz
        f = None
        now = time.monotonic_ns()
        if self.camera is not None:
            # A live camera sets the pace (with some slack for its jitter); once it has missed a frame,
            # our own tick does, so the stream keeps its rate while the camera is away.
            cam_period = 1e9 / max(self.camera.camera.fps, 0.1)
            live = self._last_frame_t and now - self._last_frame_t < 2 * cam_period
            deadline = (self._last_emit_t + (1.5 * cam_period if live else period * 1e9)) if self._last_emit_t else \
                now + 1.5 * cam_period
            f = self.camera.get(timeout=max(0.0, (deadline - now) / 1e9))
        else:
            deadline = self._last_emit_t + period * 1e9 if self._last_emit_t else now
            if deadline > now:
                time.sleep((deadline - now) / 1e9)
        if f is not None:
            self._last_frame_t = f.t_ns
        self._last_emit_t = time.monotonic_ns()
        c0 = time.perf_counter()
        image = None
        t = f.t_ns - self.camera_delay_ns if f is not None else time.monotonic_ns()
        if f is not None:
            try:
                image = self.jpeg.encode(f.image)
            except Exception as e:  # noqa: BLE001 - one bad frame must not end the stream
                self.errors.add("jpeg", str(e))
        c1 = time.perf_counter()
        self.merger.wait_for_headset(t)
        c2 = time.perf_counter()
        frame = self.merger.merge(self.index, t, image)
        c3 = time.perf_counter()
        self.index += 1
        n = self._uplink_send.send(frame)
        c4 = time.perf_counter()
        sent_t = time.monotonic_ns()
        if n:
            self.frames_sent += 1
        m = self.metrics
        m["jpeg_ms"].append((c1 - c0) * 1e3)
        m["wait_ms"].append((c2 - c1) * 1e3)
        m["merge_ms"].append((c3 - c2) * 1e3)
        m["send_ms"].append((c4 - c3) * 1e3)
        m["cost_ms"].append(((c1 - c0) + (c3 - c2) + (c4 - c3)) * 1e3)
        if f is not None:
            m["latency_ms"].append((sent_t - t) / 1e6)
        if frame.pairing_error_ns is not None:
            m["pairing_error_ms"].append(frame.pairing_error_ns / 1e6)
        return frame

    # -- health ------------------------------------------------------------------------------------
    def devices(self) -> list[DeviceInfo]:
        out = []
        if self.camera is not None:
            out.append(self.camera.info())
        if self.gripper is not None:
            out.append(self.gripper.info())
        if self.headset is not None:
            out.append(self.headset.info())
        if self.uplink is not None:
            st = self.uplink.stats
            sent_err = st.errors_by_code.get("send", 0)
            out.append(DeviceInfo(name="uplink", state="degraded" if sent_err and st.last_error.startswith("send")
                                  else "ok", rate_hz=0.0, drops=st.dropped,
                                  errors=sent_err + st.malformed + st.unauthenticated + st.replayed,
                                  last_error=st.last_error[:200], backend=self.cfg.workstation.url[:200]))
        return out

    def status_line(self) -> str:
        parts = ([self.web.status()] if self.web is not None else []) + [f"{self.frames_sent} frames sent"]
        lat = _pct(list(self.metrics["latency_ms"])[-200:], 0.99)
        if lat is not None:
            parts.append(f"p99 capture-to-send {lat:.1f} ms")
        for d in self.devices():
            if d.name == "uplink":
                continue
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
        out["headset"] = self.headset.summary() if self.headset else {}
        out["frames_sent"] = self.frames_sent
        return out
