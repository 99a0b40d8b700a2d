"""Ingest: what happens to each message that arrives, shared by the live daemon and ``egoguide replay``.

    message ──▶ session log (LCM log format) ──▶ tool point (EdgeFrame.wrist_pose: controller → tool)
                                             ──▶ recorder (EdgeFrame) ──▶ frame consumers (guidance)
                                             └─▶ per-rig link state (DeviceStatus, address, latency)
                                             └─▶ republish callback (LCM bus), when given

No sockets here: the daemon hands in decoded envelopes with their arrival time; replay hands in the
envelopes of a session log with the log's timestamps. So both run the same recorder, store and
filters, and replay gives the decisions the live run gave.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

from egoguide.protocol import DeviceStatus, EdgeFrame, Envelope, encode
from egoguide.protocol.channels import channel_for
from egoguide.protocol.clocksync import ClockSyncEstimator
from egoguide.workstation.consumers import FrameConsumer
from egoguide.workstation.recorder import Recorder
from egoguide.workstation.sessionlog import SessionLog
from egoguide.workstation.toolpoint import ToolPoint

log = logging.getLogger(__name__)

# Message types a workstation takes in; everything else (our own RecorderEvents and Guidance echoed
# on a bus, robot traffic) is logged but not acted on.
INBOUND = ("EdgeFrame", "DeviceStatus", "HeadsetPacket", "Heartbeat", "TimeSyncRequest", "TimeSyncReply")


@dataclass
class RigLink:
    rig: str
    addr: tuple[str, int] | None = None
    transport: Any = None  # the transport its messages arrive on (replies go back on it)
    frames: int = 0
    last_recv_ns: int = 0
    status: DeviceStatus | None = None
    latency_ms: float | None = None  # arrival - capture, once the clock offset is known (EWMA)
    sync: Any = None  # TimeSyncClient toward this edge, when clock sync is on
    epoch: int | None = None


@dataclass
class IngestStats:
    by_type: dict[str, int] = field(default_factory=dict)
    ignored: int = 0
    consumer_errors: int = 0


def envelope_bytes(env: Envelope, key: bytes | str | None = None) -> bytes:
    """The envelope encoded again exactly as sent (same sender, sequence, time, clock, epoch)."""
    return encode(env.msg, key, sender=env.sender, seq=env.seq, t_ns=env.t_ns, clock=env.clock, epoch=env.epoch,
                  minor=env.version[1])


class Ingest:
    def __init__(self, recorder: Recorder, consumers: Iterable[FrameConsumer] = (), *, own_name: str = "",
                 session_log: SessionLog | None = None, key: bytes | str | None = None,
                 republish: Callable[[str, bytes, Envelope], None] | None = None,
                 channel_prefix: str = "", tool_point: ToolPoint | None = None) -> None:
        self.recorder = recorder
        # The controller pose becomes the tool point here: after the session log (which keeps the
        # raw controller pose), before the recorder and the consumers (workstation/toolpoint.py).
        self.tool_point = tool_point or ToolPoint()
        self.consumers = list(consumers)
        self.own_name = own_name
        self.session_log = session_log
        self.key = key
        self.republish = republish
        self.prefix = channel_prefix
        self.links: dict[str, RigLink] = {}
        self.max_links = max(1, recorder.config.max_rigs)
        self.stats = IngestStats()

    def link(self, rig: str) -> RigLink | None:
        lk = self.links.get(rig)
        if lk is None:
            if len(self.links) >= self.max_links:  # a flood of sender ids must not grow memory
                old = min(self.links.values(), key=lambda x: x.last_recv_ns)
                if self.recorder.state(old.rig)[0] == "recording":
                    return None
                del self.links[old.rig]
            lk = self.links[rig] = RigLink(rig)
        return lk

    def handle(self, env: Envelope, recv_t_ns: int, wall_s: float, addr: tuple[str, int] | None = None,
               transport: Any = None, data: bytes | None = None, log_it: bool = True) -> None:
        """Act on one accepted message. ``data``: its encoded bytes when the caller has them."""
        tname = env.type
        self.stats.by_type[tname] = self.stats.by_type.get(tname, 0) + 1
        # Silence is judged at every message's arrival, live and in replay alike, so both see the
        # same gaps and end the same episodes.
        self.recorder.tick(recv_t_ns, wall_s)
        channel = channel_for(tname, self.prefix)
        if log_it and (self.session_log is not None or self.republish is not None):
            if data is None:
                data = envelope_bytes(env, self.key)
            if self.session_log is not None:
                self.session_log.write(channel, data, int(wall_s * 1e6))
        if env.sender == self.own_name or tname not in INBOUND:
            self.stats.ignored += 1
            return
        rig = env.sender
        lk = self.link(rig)
        if lk is None:
            self.stats.ignored += 1
            return
        if addr is not None:
            lk.addr, lk.transport = addr, transport
        lk.last_recv_ns = recv_t_ns
        if self.republish is not None and data is not None:
            self.republish(channel, data, env)
        msg = env.msg
        if isinstance(msg, EdgeFrame):
            lk.frames += 1
            lk.epoch = env.epoch
            self._latency(lk, msg, recv_t_ns)
            msg = self.tool_point.apply(rig, msg)
            self.recorder.feed(rig, msg, recv_t_ns=recv_t_ns, wall=wall_s, epoch=env.epoch)
            for c in self.consumers:
                try:
                    c.offer_frame(rig, msg)
                except Exception:
                    self.stats.consumer_errors += 1
                    log.exception("consumer %s failed to take a frame", getattr(c, "name", c))
        elif isinstance(msg, DeviceStatus):
            lk.status = msg

    def _latency(self, lk: RigLink, f: EdgeFrame, recv_t_ns: int) -> None:
        est: ClockSyncEstimator | None = lk.sync.est if lk.sync is not None else None
        if est is None or not est.synced:
            return
        ms = (recv_t_ns - est.to_local(f.t_ns)) / 1e6
        lk.latency_ms = ms if lk.latency_ms is None else 0.9 * lk.latency_ms + 0.1 * ms

    def tick(self, now_ns: int, wall_s: float) -> None:
        self.recorder.tick(now_ns, wall_s)
