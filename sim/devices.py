"""Sim-backed devices behind the hardware interfaces, so frames travel the real path:
simulated world -> devices -> edge -> transport -> workstation, and guidance comes back.

- ``SimRig``: runs a ``LiveSession`` (the person, the objects, the gripper) in real time in its own
  thread and publishes every world state on the sim link (link.py).
- ``SimHeadsetEmulator``: the edge helper's ``HeadsetEmulator`` (same UDP protocol, clock offset,
  skew, jitter, loss, time sync) whose head pose, controller (wrist) pose, head image, recording and
  partial flags and task come from the rig, and whose received Guidance goes to the demonstrator.
- ``SimCamera`` (``sim://HOST:PORT?camera=wrist&width=640&height=480&fps=20[&calibration=FILE]``,
  also ``wait=`` s for the world at open, ``stale=`` s before a read times out, ``gone=`` s before the
  camera counts as unplugged, ``scale=`` to render smaller and resize (0.5 for 640×480 at 20 Hz on a
  busy machine: a full-size ray cast costs ~50 ms of one core)):
  a ``Camera`` that renders the latest world state through the fisheye wrist model (or the camera
  named, or the model of a calibration file), timestamped with the moment the world looked like that.
- ``SimRotary`` (``sim://HOST:PORT?closed=3900&span=1000&open_width=0.088``): a streaming
  ``RotarySensor`` whose raw angle is the gripper width through the inverse of a linear calibration
  (the defaults match the emulated rig's gripper calibration).

Poses in the headset packets are in the sim's world frame (z up, metres; see tasks.py); the head pose
is the head camera's optical frame, the wrist pose the controller's: the tool frame itself, or with a
``controller_mount`` (T_controller_tool, ``sim headset --controller-mount handeye.json``) the tool
pose through the inverse of that mount, as a real Quest controller clamped to the gripper reports it.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from typing import Any

import numpy as np

from egoguide.common.camera_model import CameraModel, load_camera
from egoguide.common.geometry import matrix_to_pose, pose_inv
from egoguide.common.registry import DeviceURL
from egoguide.hw.camera.base import Camera, CameraError, CameraFrame
from egoguide.hw.headset.emulator import HeadsetEmulator, HeadsetEmulatorConfig
from egoguide.hw.rotary.base import AS5600_COUNTS, MagnetStatus, RotaryError, RotaryReading, RotarySensor
from egoguide.sim.link import DEFAULT_PORT, SimStatePublisher, SimStateSubscriber, StateMsg
from egoguide.sim.live import LiveSample, LiveSession
from egoguide.sim.world import World

log = logging.getLogger(__name__)

Addr = tuple[str, int]
STALE_S = 1.0  # a state older than this: the camera reports a timeout
GONE_S = 3.0  # older than this: the world is gone (fatal: close and reopen)


class SimRig:
    """The simulated world, stepping in real time at ``rate_hz`` and publishing each state."""

    def __init__(self, session: LiveSession, publish: Addr | None = ("127.0.0.1", DEFAULT_PORT),
                 rate_hz: float = 120.0) -> None:
        self.session = session
        self.rate_hz = rate_hz
        self.publisher = SimStatePublisher(publish) if publish is not None else None
        self.lock = threading.RLock()
        self._latest: tuple[int, dict, LiveSample] | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.steps = 0
        self.overruns = 0
        self._snapshot(time.monotonic_ns())

    @property
    def world(self) -> World:
        return self.session.world

    def _snapshot(self, mono_ns: int) -> None:
        with self.lock:
            self._latest = (mono_ns, self.world.render_state(), self.session.sample())
        if self.publisher is not None:
            self.publisher.publish(self._latest[1], mono_ns)

    def step(self, dt: float | None = None) -> None:
        """One world step (the thread calls this; tests may call it directly)."""
        with self.lock:
            self.session.step(dt or 1.0 / self.rate_hz)
            self.steps += 1
        self._snapshot(time.monotonic_ns())

    def latest(self) -> tuple[int, dict, LiveSample]:
        with self.lock:
            assert self._latest is not None
            return self._latest

    def render(self, camera: str, size: int | tuple[int, int]) -> tuple[int, np.ndarray]:
        """(mono_ns, RGB image) of the latest state, consistently (under the lock)."""
        with self.lock:
            assert self._latest is not None
            return self._latest[0], self.world.render(camera, size)

    def _run(self) -> None:
        period = 1.0 / self.rate_hz
        nxt = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            if now < nxt:
                self._stop.wait(nxt - now)
                continue
            if now - nxt > 5 * period:  # the machine stalled: carry on from now, do not race
                self.overruns += 1
                nxt = now
            nxt += period
            try:
                self.step(period)
            except Exception:  # a bug in the world must not silently freeze the rig
                log.exception("sim rig step failed")
                self._stop.wait(0.5)

    def start(self) -> SimRig:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="sim-rig", daemon=True)
            self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self.publisher is not None:
            self.publisher.close()


class SimHeadsetEmulator(HeadsetEmulator):
    """``HeadsetEmulator`` whose samples come from a ``SimRig`` (and whose guidance goes to it)."""

    def __init__(self, config: HeadsetEmulatorConfig, rig: SimRig, out: Any = None,
                 head_camera: str = "head", controller_mount: np.ndarray | None = None) -> None:
        cfg = config
        # T_controller_tool: where the tool point sits in the controller's frame. The headset tracks
        # the controller, so what it streams is T_world_tool · T_controller_tool⁻¹ (None: the
        # controller is the tool point, an ideally mounted rig).
        mount = None if controller_mount is None else np.asarray(controller_mount, dtype=float)
        self.controller_mount = mount
        self._mount_inv = None if mount is None else pose_inv(mount)
        if not cfg.task:
            cfg.task = rig.world.task.name
        super().__init__(cfg, out=out, on_message=self._on_message)
        self.rig = rig
        self.head_camera = head_camera
        self._last_img_state = -1

    def _on_message(self, msg: Any) -> None:
        if type(msg).__name__ == "Guidance":
            with self.rig.lock:
                self.rig.session.on_guidance(msg)

    def packet_at(self, mono_ns: int, index: int):
        from egoguide.protocol import HeadsetPacket

        state_ns, _state, s = self.rig.latest()
        # The sample describes the world at ``state_ns``: stamp it with that moment on our clock.
        h = self.clock.at(state_ns)
        img = None
        if self._jpeg is not None and index % max(1, round(self.cfg.rate_hz / self.cfg.head_image_hz)) == 0:
            t_img, rgb = self.rig.render(self.head_camera, self.cfg.head_image_size)
            img = self._jpeg.encode(np.ascontiguousarray(rgb[..., ::-1]))  # the encoder takes BGR
            h_img = self.clock.at(t_img)
        return HeadsetPacket(
            t_ns=h, head=matrix_to_pose(s.head_pose), wrist=matrix_to_pose(
                s.wrist_pose if self._mount_inv is None else s.wrist_pose @ self._mount_inv),
            recording=s.recording, partial=s.partial, task=s.task or self.cfg.task,
            head_image=img, head_image_t_ns=h_img if img is not None else None)

    def start(self) -> SimHeadsetEmulator:
        self.rig.start()
        super().start()
        return self

    def stop(self) -> None:
        super().stop()
        self.rig.stop()


def _addr(u: DeviceURL) -> Addr:
    host = u.host or "127.0.0.1"
    if ":" in host:
        h, _, p = host.rpartition(":")
        return (h or "127.0.0.1", int(p))
    return (host, DEFAULT_PORT)


class SimCamera(Camera):
    backend = "sim"
    # Frames carry the world's time (``mono_ns`` on the link): the monotonic clock of the bridge's host,
    # where the simulated robot runs. A runner converts only ``"local"`` stamps (StreamFeed).
    clock_domain = "bridge"

    def __init__(self, addr: Addr = ("127.0.0.1", DEFAULT_PORT), camera: str = "wrist", width: int = 640,
                 height: int = 480, fps: float = 20.0, model: CameraModel | None = None, wait_s: float = 2.0,
                 url: str = "", stale_s: float = STALE_S, gone_s: float = GONE_S, scale: float = 1.0) -> None:
        if camera not in World.CAMERAS:
            raise CameraError(f"sim camera must be one of {', '.join(World.CAMERAS)}, not {camera!r}",
                              code="config")
        self.addr, self.camera = addr, camera
        self.width, self.height, self.fps = width, height, fps
        self.model = model
        self.wait_s = wait_s
        self.stale_s, self.gone_s = stale_s, max(gone_s, stale_s)
        # Render at scale × the size, then resize (a 640×480 ray cast costs ~50 ms of one core; at
        # scale 0.5 a quarter of that). 1.0 renders every pixel through the camera model exactly.
        self.scale = scale
        self.url = url or f"sim://{addr[0]}:{addr[1]}?camera={camera}"
        self.sub: SimStateSubscriber | None = None
        self._worlds: dict[tuple[str, str], World] = {}
        self._n = 0
        self._next = 0.0
        self._last_ns = 0

    def open(self) -> None:
        if self.sub is not None:
            return
        sub = SimStateSubscriber(self.addr)
        if sub.poll(timeout=self.wait_s) is None:
            sub.close()
            raise CameraError(f"no simulated world publishing at {self.addr[0]}:{self.addr[1]} "
                              "(start one with `egoguide sim headset`)", code="disconnected", fatal=True)
        self.sub = sub
        self._next = time.monotonic()

    def _world(self, st: StateMsg) -> World:
        key = (str(st.state.get("task")), str(st.state.get("mode")))
        w = self._worlds.get(key)
        if w is None:
            w = World(key[0], seed=0, mode=key[1])
            if self.model is not None:
                w._models[self.camera] = self.model
            self._worlds[key] = w
        return w

    def read(self, timeout: float = 1.0) -> CameraFrame:
        if self.sub is None:
            self.open()
        assert self.sub is not None
        delay = self._next - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        period = 1.0 / self.fps
        self._next = max(self._next + period, time.monotonic() - period)
        st = self.sub.poll(0.0)
        if st is not None and st.mono_ns == self._last_ns:
            # The world has not moved on since our last frame (its thread is late): wait a little for
            # the next state rather than deliver a second frame with the same exposure time.
            st = self.sub.poll(min(timeout, 2 * period))
        age = (time.monotonic_ns() - st.mono_ns) / 1e9 if st is not None else math.inf
        if age > self.stale_s:
            st = self.sub.poll(timeout)
            age = (time.monotonic_ns() - st.mono_ns) / 1e9 if st is not None else math.inf
        if age > self.gone_s:
            self.close()
            raise CameraError(f"the simulated world at {self.addr[0]}:{self.addr[1]} went silent",
                              code="disconnected", fatal=True)
        if st is None or age > self.stale_s:
            raise CameraError("no fresh world state", code="timeout")
        w = self._world(st)
        try:
            w.apply_render_state(st.state)
        except (ValueError, KeyError) as e:
            raise CameraError(f"bad world state: {e}", code="read") from None
        if st.mono_ns == self._last_ns:
            raise CameraError("the world has not moved since the last frame", code="timeout")
        if self.scale != 1.0:
            import cv2

            small = w.render(self.camera, (max(8, round(self.width * self.scale)), max(8, round(self.height * self.scale))))
            rgb = cv2.resize(small, (self.width, self.height), interpolation=cv2.INTER_LINEAR)
        else:
            rgb = w.render(self.camera, (self.width, self.height))
        self._last_ns = st.mono_ns
        self._n += 1
        return CameraFrame(st.mono_ns, np.ascontiguousarray(rgb[..., ::-1]), self._n, "driver")

    def close(self) -> None:
        if self.sub is not None:
            self.sub.close()
            self.sub = None


def open_sim_camera(u: DeviceURL) -> SimCamera:
    cal = u.get_str("calibration", None)
    model = None
    if cal:
        try:
            model = load_camera(cal)
        except ValueError as e:
            raise CameraError(str(e), code="config") from None
    return SimCamera(_addr(u), u.get_str("camera", "wrist") or "wrist", u.get_int("width", 640, 8, 4096) or 640,
                     u.get_int("height", 480, 8, 4096) or 480, u.get_float("fps", 20.0, 0.1, 1000.0) or 20.0,
                     model, u.get_float("wait", 2.0, 0.0, 60.0) or 0.0, u.text,
                     u.get_float("stale", STALE_S, 0.01, 60.0) or STALE_S, u.get_float("gone", GONE_S, 0.01, 600.0) or GONE_S,
                     u.get_float("scale", 1.0, 0.05, 1.0) or 1.0)


class SimRotary(RotarySensor):
    """The gripper's encoder in the simulated world (a streaming sensor at the world's step rate)."""

    backend = "sim"
    streaming = True
    counts = AS5600_COUNTS

    def __init__(self, addr: Addr = ("127.0.0.1", DEFAULT_PORT), closed: int = 3900, span: int = 1000,
                 open_width_m: float = 0.088, noise: float = 0.0, seed: int = 0, wait_s: float = 2.0,
                 url: str = "", gone_s: float = GONE_S) -> None:
        if span == 0 or open_width_m <= 0:
            raise RotaryError("span must be non-zero and open_width positive", code="config")
        self.addr = addr
        self.closed, self.span, self.open_width = closed, span, open_width_m
        self.noise = noise
        self.rng = np.random.default_rng(seed)
        self.wait_s = wait_s
        self.gone_s = gone_s
        self.url = url or f"sim://{addr[0]}:{addr[1]}"
        self.sub: SimStateSubscriber | None = None
        self._last_ns = 0

    def open(self) -> None:
        if self.sub is not None:
            return
        sub = SimStateSubscriber(self.addr)
        if sub.poll(timeout=self.wait_s) is None:
            sub.close()
            raise RotaryError(f"no simulated world publishing at {self.addr[0]}:{self.addr[1]}",
                              code="disconnected", fatal=True)
        self.sub = sub

    def raw_for_width(self, width_m: float) -> int:
        v = self.closed + self.span * width_m / self.open_width
        if self.noise > 0:
            v += self.rng.normal(0, self.noise)
        return int(round(v)) % self.counts

    def read(self, timeout: float = 0.1) -> RotaryReading:
        if self.sub is None:
            self.open()
        assert self.sub is not None
        deadline = time.monotonic() + timeout
        while True:
            st = self.sub.poll(max(0.0, deadline - time.monotonic()))
            if st is not None and st.mono_ns > self._last_ns:
                break
            if time.monotonic() >= deadline:
                if st is not None and (time.monotonic_ns() - st.mono_ns) / 1e9 > self.gone_s:
                    self.close()
                    raise RotaryError("the simulated world went silent", code="disconnected", fatal=True)
                raise RotaryError("no new world state", code="timeout")
        self._last_ns = st.mono_ns
        width = st.state.get("width")
        if not isinstance(width, float | int) or not math.isfinite(width):
            raise RotaryError("world state without a gripper width", code="format")
        return RotaryReading(st.mono_ns, self.raw_for_width(float(width)), self.counts,
                             status=int(MagnetStatus.DETECTED))

    def close(self) -> None:
        if self.sub is not None:
            self.sub.close()
            self.sub = None


def open_sim_rotary(u: DeviceURL) -> SimRotary:
    return SimRotary(_addr(u), u.get_int("closed", 3900, 0, AS5600_COUNTS - 1) or 0,
                     u.get_int("span", 1000, -AS5600_COUNTS, AS5600_COUNTS) or 1000,
                     u.get_float("open_width", 0.088, 1e-3, 1.0) or 0.088, u.get_float("noise", 0.0, 0.0, 100.0) or 0.0,
                     u.get_int("seed", 0) or 0, u.get_float("wait", 2.0, 0.0, 60.0) or 0.0, u.text,
                     u.get_float("gone", GONE_S, 0.01, 600.0) or GONE_S)
