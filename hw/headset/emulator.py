"""A headset emulator that speaks the real protocol over real UDP, with the network's faults.

    egoguide emulate headset --edge 127.0.0.1:7710 --offset-ms 250 --skew-ppm 50 --jitter-ms 3 --loss 0.05

- Sends ``HeadsetPacket`` at 72 Hz (head and wrist pose from ``Trajectory``, head images as small
  JPEGs at ``head_image_hz``, buttons, recording state), or exUMI text datagrams with ``exumi=True``.
- Its clock is ``HeadsetClock``: the monotonic clock plus an offset, a skew, and optional steps
  (jumps). Packets are stamped with it; the trajectory is a function of the step-free headset time,
  so ``truth()`` lets a benchmark compute the true pose at any edge-clock instant.
- The network between it and the edge is emulated in both directions: fixed latency plus uniform
  jitter, loss, reordering (a packet held back 1.5 periods) and duplicates; silent windows.
- Answers ``TimeSyncRequest`` (t2 at the emulated arrival, t3 at departure, both on its clock).
- Prints every Guidance / RecorderEvent / TaskList it receives, one line each.
"""

from __future__ import annotations

import heapq
import itertools
import json
import logging
import math
import random
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, TextIO, cast

from egoguide.hw.headset.trajectory import Trajectory
from egoguide.protocol import (
    Buttons,
    Guidance,
    HeadsetPacket,
    RecorderEvent,
    TaskList,
    TimeSyncReply,
    TimeSyncRequest,
    format_exumi,
)
from egoguide.protocol.channels import EXUMI_PORT, HEADSET_GUIDANCE_PORT, HEADSET_PORT
from egoguide.protocol.transport import open_transport
from egoguide.protocol.transport.udp import UdpTransport

log = logging.getLogger(__name__)

Addr = tuple[str, int]


@dataclass
class HeadsetClock:
    """headset time = mono + offset + skew·(mono − anchor) + the steps taken so far (ns)."""

    anchor_mono_ns: int
    offset_ns: int = 0
    skew_ppm: float = 0.0
    steps: list[tuple[int, int]] = field(default_factory=list)  # (mono time, step ns), sorted

    def smooth(self, mono_ns: int) -> int:
        """The step-free headset time (what the trajectory is a function of)."""
        return mono_ns + self.offset_ns + int((mono_ns - self.anchor_mono_ns) * self.skew_ppm * 1e-6)

    def at(self, mono_ns: int) -> int:
        return self.smooth(mono_ns) + sum(s for t, s in self.steps if mono_ns >= t)

    def now(self) -> int:
        return self.at(time.monotonic_ns())

    def smooth_to_mono(self, h_ns: int) -> int:
        return self.anchor_mono_ns + int(round((h_ns - self.offset_ns - self.anchor_mono_ns) / (1 + self.skew_ppm * 1e-6)))


@dataclass
class HeadsetEmulatorConfig:
    edge: Addr = ("127.0.0.1", HEADSET_PORT)
    bind: Addr = ("127.0.0.1", HEADSET_GUIDANCE_PORT)
    exumi: bool = False  # send exUMI text datagrams (no head pose, no clock sync) instead
    exumi_port: int = EXUMI_PORT
    rate_hz: float = 72.0
    offset_ms: float = 0.0
    skew_ppm: float = 0.0
    latency_ms: float = 1.0  # one-way base delay, both directions
    jitter_ms: float = 0.0  # plus uniform 0..jitter
    loss: float = 0.0  # probability a datagram is lost, each direction
    reorder: float = 0.0  # probability a packet is held back 1.5 periods (arrives after the next one)
    duplicate: float = 0.0  # probability a packet is sent twice
    head_image_hz: float = 72.0  # 0: no head images; below ~50 Hz some frames find none within 20 ms
    head_image_size: tuple[int, int] = (160, 120)
    head_image_quality: int = 70
    seed: int = 0
    recording: str = "off"  # "on", "off" or "cycle:REC_S:IDLE_S"
    task: str = ""
    silences: list[tuple[float, float]] = field(default_factory=list)  # (start s, duration s) after start
    jumps: list[tuple[float, float]] = field(default_factory=list)  # (at s after start, step ms)
    key: bytes | None = None
    sender: str = "headset-emu"
    quiet: bool = False


@dataclass
class EmulatorStats:
    generated: int = 0
    sent: int = 0
    lost: int = 0
    duplicated: int = 0
    reordered: int = 0
    silenced: int = 0
    sync_answered: int = 0
    sync_lost: int = 0
    guidance: int = 0
    recorder_events: int = 0
    task_lists: int = 0


class HeadsetEmulator:
    def __init__(self, config: HeadsetEmulatorConfig | None = None, out: TextIO | None = None,
                 on_message: Callable[[Any], None] | None = None) -> None:
        self.cfg = cfg = config or HeadsetEmulatorConfig()
        self.out = out if out is not None else sys.stdout
        self.on_message = on_message
        self.rng = random.Random(cfg.seed)
        self.traj = Trajectory(cfg.seed)
        self.transport = cast(UdpTransport, open_transport(  # udp:// opens a UdpTransport
            f"udp://{cfg.edge[0]}:{cfg.edge[1]}?bind={cfg.bind[0]}:{cfg.bind[1]}",
            key=cfg.key, sender=cfg.sender, clock="headset"))
        self._exumi_dest = (cfg.edge[0], cfg.exumi_port)
        now = time.monotonic_ns()
        self.clock = HeadsetClock(now, int(cfg.offset_ms * 1e6), cfg.skew_ppm)
        self.start_mono_ns = now
        for at_s, ms in sorted(cfg.jumps):
            self.clock.steps.append((now + int(at_s * 1e9), int(ms * 1e6)))
        self.stats = EmulatorStats()
        self.silent = False  # set to go quiet now (a headset taken off, Wi-Fi gone), clear to come back
        self.received: list[Any] = []  # the last messages from the edge (bounded)
        self._heap: list[tuple[int, int, bytes, Addr]] = []
        self._heap_cv = threading.Condition()
        self._seq = itertools.count()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._cam: Any = None
        self._jpeg: Any = None
        if cfg.head_image_hz > 0 and not cfg.exumi:
            from egoguide.hw.camera.jpeg import JpegEncoder
            from egoguide.hw.camera.synthetic import SyntheticCamera

            self._cam = SyntheticCamera(*cfg.head_image_size, seed=cfg.seed + 1)
            self._jpeg = JpegEncoder(quality=cfg.head_image_quality)

    def jump(self, ms: float) -> None:
        """Step the headset clock by ``ms`` now (an OS time correction, an app restart)."""
        self.clock.steps.append((time.monotonic_ns(), int(ms * 1e6)))
        self.clock.steps.sort()

    # -- truth ---------------------------------------------------------------------------------------
    def truth(self) -> dict[str, Any]:
        """Everything a benchmark needs to recompute the true poses (JSON-able)."""
        return {"anchor_mono_ns": self.clock.anchor_mono_ns, "offset_ns": self.clock.offset_ns,
                "skew_ppm": self.clock.skew_ppm, "steps": self.clock.steps, "seed": self.cfg.seed,
                "rate_hz": self.cfg.rate_hz, "start_mono_ns": self.start_mono_ns,
                "config": {k: v for k, v in asdict(self.cfg).items() if k != "key"}}

    def write_truth(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.truth(), indent=1))

    # -- network emulation ---------------------------------------------------------------------------
    def _delay_ns(self) -> int:
        c = self.cfg
        return int((c.latency_ms + self.rng.uniform(0.0, c.jitter_ms)) * 1e6)

    def _silent(self, mono_ns: int) -> bool:
        if self.silent:
            return True
        s = (mono_ns - self.start_mono_ns) / 1e9
        return any(a <= s < a + d for a, d in self.cfg.silences)

    def _queue(self, due_ns: int, data: bytes, addr: Addr) -> None:
        with self._heap_cv:
            heapq.heappush(self._heap, (due_ns, next(self._seq), data, addr))
            self._heap_cv.notify()

    def _emit(self, data: bytes, addr: Addr, now: int) -> None:
        """Put one datagram on the emulated wire (loss, duplicates, reordering, delay)."""
        c = self.cfg
        if self.rng.random() < c.loss:
            self.stats.lost += 1
            return
        extra = 0
        if c.reorder and self.rng.random() < c.reorder:
            extra = int(1.5e9 / c.rate_hz)
            self.stats.reordered += 1
        self._queue(now + self._delay_ns() + extra, data, addr)
        if c.duplicate and self.rng.random() < c.duplicate:
            self.stats.duplicated += 1
            self._queue(now + self._delay_ns() + extra + 200_000, data, addr)

    def _dispatch(self) -> None:
        sock = self.transport.sock
        while not self._stop.is_set():
            with self._heap_cv:
                if not self._heap:
                    self._heap_cv.wait(0.05)
                    continue
                due = self._heap[0][0]
                wait = (due - time.monotonic_ns()) / 1e9
                if wait > 0:
                    self._heap_cv.wait(min(wait, 0.05))
                    continue
                _, _, data, addr = heapq.heappop(self._heap)
            try:
                if len(data) <= self.transport.limits.max_datagram and addr != self._exumi_dest:
                    self.transport.send_encoded(data, addr)
                else:
                    sock.sendto(data, addr)
                self.stats.sent += 1
            except OSError as e:
                log.debug("emulated headset send failed: %s", e)

    # -- packets -------------------------------------------------------------------------------------
    def _recording(self, s: float) -> bool:
        r = self.cfg.recording
        if r == "on":
            return True
        if r.startswith("cycle:"):
            rec, idle = (float(x) for x in r.split(":")[1:3])
            return (s % (rec + idle)) < rec
        return False

    def packet_at(self, mono_ns: int, index: int) -> HeadsetPacket:
        h = self.clock.at(mono_ns)
        ts = self.clock.smooth(mono_ns) / 1e9
        trig = 0.5 + 0.5 * math.sin(ts * 1.3)
        img = None
        if self._cam is not None and index % max(1, round(self.cfg.rate_hz / self.cfg.head_image_hz)) == 0:
            img = self._jpeg.encode(self._cam.render(ts, index))
        return HeadsetPacket(
            t_ns=h, head=self.traj.pose(self.traj.head(ts)), wrist=self.traj.pose(self.traj.wrist(ts)),
            buttons=int(Buttons.TRIGGER) if trig > 0.5 else 0, trigger=round(trig, 4),
            recording=self._recording((mono_ns - self.start_mono_ns) / 1e9), task=self.cfg.task,
            head_image=img, head_image_t_ns=h if img is not None else None)

    def _produce(self) -> None:
        c = self.cfg
        period = int(1e9 / c.rate_hz / (1 + c.skew_ppm * 1e-6))  # the headset's 72 Hz, on our clock
        nxt = time.monotonic_ns()
        k = 0
        while not self._stop.is_set():
            now = time.monotonic_ns()
            if now < nxt:
                self._stop.wait((nxt - now) / 1e9)
                continue
            if now - nxt > 5 * period:  # fell far behind (machine stalled): resume, do not burst
                nxt = now
            t_sample = nxt
            nxt += period
            k += 1
            if self._silent(t_sample):
                self.stats.silenced += 1
                continue
            p = self.packet_at(t_sample, k)
            self.stats.generated += 1
            if c.exumi:
                self._emit(format_exumi(p.wrist, True), self._exumi_dest, time.monotonic_ns())
            else:
                self._emit(self.transport.encoder.encode(p, t_ns=p.t_ns), c.edge, time.monotonic_ns())

    def _receive(self) -> None:
        while not self._stop.is_set():
            r = self.transport.recv(timeout=0.05)
            if r is None:
                continue
            msg = r.msg
            if isinstance(msg, TimeSyncRequest):
                self._answer(msg, r.recv_t_ns, r.addr)
                continue
            self.received.append(msg)
            del self.received[:-256]
            if self.on_message is not None:
                self.on_message(msg)
            self._print(msg)

    def _answer(self, req: TimeSyncRequest, recv_t: int, addr: Addr | None) -> None:
        c = self.cfg
        if self._silent(recv_t) or self.rng.random() < c.loss:  # the request is lost on its way in
            self.stats.sync_lost += 1
            return
        arrival = recv_t + self._delay_ns()  # the edge -> headset leg
        t2 = self.clock.at(arrival)
        reply = TimeSyncReply(id=req.id, t1_ns=req.t1_ns, t2_ns=t2, t3_ns=t2 + 20_000)
        self.stats.sync_answered += 1
        if self.rng.random() < c.loss:
            self.stats.sync_lost += 1
            return
        data = self.transport.encoder.encode(reply, t_ns=t2)
        self._queue(arrival + 20_000 + self._delay_ns(), data, addr or c.edge)

    def _print(self, msg: Any) -> None:
        if isinstance(msg, Guidance):
            self.stats.guidance += 1
            line = (f"guidance frame={msg.frame_index} wrist={_fmt(msg.wrist_novelty)} head={_fmt(msg.head_novelty)} "
                    f"pose={_fmt(msg.pose_novelty)} latency={msg.latency_ms:.1f}ms recorder={msg.recorder_state}"
                    + (f" status={msg.status!r}" if msg.status else ""))
        elif isinstance(msg, RecorderEvent):
            self.stats.recorder_events += 1
            line = f"recorder {msg.event} episode={msg.episode_id} frames={msg.frames}" + (
                f" reasons={','.join(msg.reasons)}" if msg.reasons else "")
        elif isinstance(msg, TaskList):
            self.stats.task_lists += 1
            line = f"tasks {', '.join(msg.tasks)} (current: {msg.current or '-'})"
        else:
            line = f"{type(msg).__name__}"
        if not self.cfg.quiet:
            print(line, file=self.out, flush=True)

    # -- lifecycle -----------------------------------------------------------------------------------
    def start(self) -> HeadsetEmulator:
        for fn, name in ((self._dispatch, "net"), (self._produce, "produce"), (self._receive, "recv")):
            t = threading.Thread(target=fn, name=f"headset-emu-{name}", daemon=True)
            t.start()
            self._threads.append(t)
        return self

    def stop(self) -> None:
        self._stop.set()
        with self._heap_cv:
            self._heap_cv.notify_all()
        for t in self._threads:
            t.join(timeout=2.0)
        self.transport.close()

    def __enter__(self) -> HeadsetEmulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def _fmt(v: float | None) -> str:
    return "-" if v is None else f"{v:.1f}"


__all__ = ["HeadsetEmulator", "HeadsetEmulatorConfig", "HeadsetClock", "EmulatorStats"]
