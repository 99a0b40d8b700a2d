"""Merge one wrist frame with the headset and the gripper into an ``EdgeFrame``.

For a frame captured at ``t`` (edge clock):

1. ``t`` is mapped onto the headset clock with the current clock estimate.
2. The *nearest* headset sample is the pairing (``pose_t_ns``, ``pairing_error_ns``); it is valid only
   within ``pair_window_ms`` (20 ms), else the frame says HEADSET_UNSYNCED and carries no pose.
3. Poses are interpolated to ``t`` between the two bracketing samples (linear position, SLERP
   orientation) when they are at most ``interp_max_gap_ms`` apart; with only earlier samples they are
   extrapolated from the last two (at most ``max_extrapolation_ms``); otherwise the nearest sample's
   pose is used as is. A pose the headset marked invalid is never used: the bit says so.
4. The head image nearest in time within ``head_image_window_ms``; images are never interpolated.
5. The gripper width interpolated at ``t`` from the encoder's ring buffer.

Every absent piece sets its ``Missing`` bit; nothing is dropped silently. Since the sample after
``t`` is still on its way when the frame is captured, ``wait_for_headset`` waits (at most
``max_wait_ms``) for it, returning early once it is in or cannot come any more.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from egoguide.protocol import EdgeFrame, HeadsetPacket, Image, Missing, Pose

from ..hw.geometry import interpolate_pose
from ..hw.ringbuffer import TimeRing

Sample = tuple[int, HeadsetPacket]


@dataclass
class MergeConfig:
    pair_window_ms: float = 20.0
    head_image_window_ms: float = 20.0
    max_wait_ms: float = 12.0  # 0: never wait (lowest latency, pairing error up to a headset period)
    interp_max_gap_ms: float = 50.0
    max_extrapolation_ms: float = 20.0
    state_hold_s: float = 2.0  # keep the last recording state/task this long while the headset is silent

    def __post_init__(self) -> None:
        for k in ("pair_window_ms", "head_image_window_ms", "max_wait_ms", "interp_max_gap_ms",
                  "max_extrapolation_ms", "state_hold_s"):
            v = getattr(self, k)
            if not isinstance(v, (int, float)) or v < 0 or v != v:
                raise ValueError(f"merge.{k} must be a non-negative number, not {v!r}")


@dataclass(frozen=True)
class Pairing:
    t_remote: int  # the frame time on the headset clock
    nearest: Sample
    wrist: Pose | None
    head: Pose | None
    method: str  # "interpolated", "extrapolated" or "nearest"


def _np(p: Pose) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(p.position, dtype=float), np.asarray(p.orientation, dtype=float)


def _pose(p: np.ndarray, q: np.ndarray) -> Pose:
    q = q / np.linalg.norm(q)
    if q[3] < 0:
        q = -q
    return Pose((float(p[0]), float(p[1]), float(p[2])), (float(q[0]), float(q[1]), float(q[2]), float(q[3])))


def blend(a: Sample, b: Sample, t: int, attr: str, valid: str) -> Pose | None:
    """Pose ``attr`` at time t on the line through samples a and b (u outside [0, 1] extrapolates)."""
    pa, pb = a[1], b[1]
    if not (getattr(pa, valid) and getattr(pb, valid)):
        return None
    u = (t - a[0]) / (b[0] - a[0])
    (p0, q0), (p1, q1) = _np(getattr(pa, attr)), _np(getattr(pb, attr))
    p, q = interpolate_pose(p0, q0, p1, q1, u)
    return _pose(p, q)


def pair_headset(ring: TimeRing[HeadsetPacket], t_remote: int, cfg: MergeConfig) -> Pairing | None:
    """The headset pairing for a frame at ``t_remote`` (headset clock), or None outside the window."""
    before, after = ring.bracket(t_remote)
    cands = [s for s in (before, after) if s is not None]
    if not cands:
        return None
    nearest = min(cands, key=lambda s: abs(s[0] - t_remote))
    if abs(nearest[0] - t_remote) > cfg.pair_window_ms * 1e6:
        return None
    method = "nearest"
    prev: Sample | None = None
    if before is not None and after is not None and after[0] - before[0] <= cfg.interp_max_gap_ms * 1e6:
        a, b, method = before, after, "interpolated"
    elif before is not None and after is None and t_remote - before[0] <= cfg.max_extrapolation_ms * 1e6:
        pts = ring.between(before[0] - int(cfg.interp_max_gap_ms * 1e6), before[0])
        prev = pts[-2] if len(pts) >= 2 else None
        a, b, method = (prev, before, "extrapolated") if prev is not None else (before, before, "nearest")
    else:
        a = b = nearest
    if method == "nearest" or a is b:
        n = nearest[1]
        return Pairing(t_remote, nearest, n.wrist if n.wrist_valid else None, n.head if n.head_valid else None,
                       "nearest")
    wrist = blend(a, b, t_remote, "wrist", "wrist_valid")
    head = blend(a, b, t_remote, "head", "head_valid")
    n = nearest[1]
    # One of the two samples had the pose invalid: fall back to the nearest one if it is valid.
    if wrist is None and n.wrist_valid:
        wrist = n.wrist
    if head is None and n.head_valid:
        head = n.head
    return Pairing(t_remote, nearest, wrist, head, method)


def nearest_image(ring: TimeRing[Image], t_remote: int, window_ns: float) -> tuple[int, Image] | None:
    s = ring.nearest(t_remote)
    if s is None or abs(s[0] - t_remote) > window_ns:
        return None
    return s


class Merger:
    """Builds EdgeFrames from a headset link (``HeadsetLink`` or anything with the same attributes)
    and a gripper sampler (``RotarySampler``); either may be None (that modality is then missing)."""

    def __init__(self, cfg: MergeConfig, headset: Any = None, gripper: Any = None) -> None:
        self.cfg = cfg
        self.headset = headset
        self.gripper = gripper
        self.counts = {"paired": 0, "unpaired": 0, "interpolated": 0, "extrapolated": 0, "nearest": 0,
                       "waited": 0, "wait_timeouts": 0, "no_wait": 0}
        self._last_state: tuple[int, HeadsetPacket] | None = None

    # -- which headset stream --------------------------------------------------------------------
    def _source(self, now: int) -> tuple[TimeRing[HeadsetPacket], bool] | None:
        """(ring, native) of the live headset stream: protocol packets (headset clock, native=True)
        or exUMI datagrams (edge clock)."""
        h = self.headset
        if h is None:
            return None
        nat, ex = h.samples.latest(), h.exumi_samples.latest()
        if nat is not None and (ex is None or h.last_native_t >= ex[0] or now - ex[0] > 1e9):
            return h.samples, True
        if ex is not None:
            return h.exumi_samples, False
        return h.samples, True

    def _to_remote(self, t: int, native: bool) -> int | None:
        return self.headset.to_remote(t) if native else t

    def _to_local(self, t: int, native: bool) -> int:
        return self.headset.to_local(t) if native else t

    # -- waiting ---------------------------------------------------------------------------------
    def wait_for_headset(self, t_ns: int, deadline_ns: int | None = None) -> None:
        """Block until the headset sample after ``t_ns`` has arrived, the deadline passed, or it is
        clear none is coming (the headset is silent, or the expected arrival is past)."""
        if self.headset is None or self.cfg.max_wait_ms <= 0:
            return
        now = time.monotonic_ns()
        src = self._source(now)
        if src is None:
            return
        ring, native = src
        t_remote = self._to_remote(t_ns, native)
        latest = ring.latest()
        if t_remote is None or latest is None or latest[0] >= t_remote:
            return
        if now - self._to_local(latest[0], native) > self.cfg.interp_max_gap_ms * 1e6 + 50e6:
            return  # the headset is silent: nothing to wait for
        limit = t_ns + int(self.cfg.max_wait_ms * 1e6)
        if native:
            period = self.headset.sample_period_ns()
            # The next sample is due one period after the latest, plus its usual network time.
            expect = self._to_local(latest[0] + period, True) + self.headset.arrival_latency_ns(0.5) + 1_000_000
            if t_remote - latest[0] <= period // 2:
                # The latest sample is the nearest one whatever comes next: waiting would only turn a
                # short extrapolation into an interpolation, so do it only if the next one is due soon.
                if expect > limit:
                    self.counts["no_wait"] += 1
                    return
                limit = min(limit, max(expect + 2_000_000, now))
            # Otherwise the next sample will be nearer than the latest: wait for it (up to the limit).
        if deadline_ns is not None:
            limit = min(limit, deadline_ns)
        left = (limit - now) / 1e9
        if left <= 0:
            return
        self.counts["waited"] += 1
        if not ring.wait_for(lambda: (ring.latest_time_unlocked() or 0) >= t_remote, left):
            self.counts["wait_timeouts"] += 1

    # -- merging ---------------------------------------------------------------------------------
    def merge(self, index: int, t_ns: int, wrist_image: Image | None) -> EdgeFrame:
        cfg = self.cfg
        missing = Missing(0)
        if wrist_image is None:
            missing |= Missing.WRIST_IMAGE
        kw: dict[str, Any] = {}
        h = self.headset
        now = time.monotonic_ns()
        src = self._source(now)
        pairing = None
        native = True
        t_remote: int | None = None
        if src is not None:
            ring, native = src
            t_remote = self._to_remote(t_ns, native)
            if t_remote is not None:
                pairing = pair_headset(ring, t_remote, cfg)
        if h is None or (native and not h.clock_synced):
            missing |= Missing.CLOCK_UNSYNCED
        if pairing is None:
            missing |= Missing.HEADSET_UNSYNCED | Missing.WRIST_POSE | Missing.HEAD_POSE
            self.counts["unpaired"] += 1
        else:
            self.counts["paired"] += 1
            self.counts[pairing.method] += 1
            pose_t = self._to_local(pairing.nearest[0], native)
            kw.update(wrist_pose=pairing.wrist, head_pose=pairing.head, pose_t_ns=pose_t,
                      pairing_error_ns=pose_t - t_ns)
            if pairing.wrist is None:
                missing |= Missing.WRIST_POSE
            if pairing.head is None:
                missing |= Missing.HEAD_POSE
            self._last_state = (now, pairing.nearest[1])
        # the head image (only the protocol stream has one; exUMI sends none)
        img = nearest_image(h.images, t_remote, cfg.head_image_window_ms * 1e6) \
            if h is not None and native and t_remote is not None else None
        if img is not None:
            kw.update(head_image=img[1], head_image_t_ns=self._to_local(img[0], native))
        else:
            missing |= Missing.HEAD_IMAGE
        # the gripper
        g = self.gripper.width_at(t_ns) if self.gripper is not None else None
        if g is not None:
            kw["encoder_raw"] = g.raw
            kw["gripper_width_m"] = g.width_m
        if g is None or g.width_m is None:
            missing |= Missing.GRIPPER
        # recording state: from the paired sample, or held briefly while the headset is away
        st = self._last_state
        if st is not None and now - st[0] <= cfg.state_hold_s * 1e9:
            p = st[1]
            kw.update(recording=p.recording, partial=p.partial, task=p.task, buttons=p.buttons)
        if h is not None and native and h.clock_synced:
            kw.update(clock_offset_ns=h.offset_ns(t_ns) or 0, clock_uncertainty_ns=h.uncertainty_ns(t_ns))
        elif h is not None and native:
            kw.update(clock_offset_ns=h.offset_ns(t_ns) or 0)
        return EdgeFrame(index=index, t_ns=t_ns, wrist_image=wrist_image, missing=int(missing), **kw)
