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

Every absent piece sets its ``Missing`` bit; nothing is dropped silently.

When to merge: what a frame pairs with arrives *after* the frame. The headset sample after ``t`` is a
network trip away, and a head image much more: the WebXR page's images reach the edge 20-50 ms after
their capture (camera pipeline, JPEG in the page, WebSocket, Wi-Fi). So the edge pipelines: a captured
frame (already JPEG-encoded) waits in a short queue and is merged once ``merge_delay_ms`` has passed
since ``t``, or earlier, with ``early_release``, as soon as ``Merger.ready`` says everything it can pair
with is in: the headset sample after ``t`` and the head image nearest ``t`` (one at or after ``t``
has arrived, or the one before is nearer than any later one can be), or those streams have stopped.
The delay bounds how late a sample or image may arrive and still count; the pairing windows (20 ms)
keep their meaning. The queue keeps capture order, so the stream's order and rate do not change;
only its latency grows, by at most the delay (service.py runs the queue).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from egoguide.common.geometry import interpolate_pose
from egoguide.common.ringbuffer import TimeRing
from egoguide.protocol import EdgeFrame, HeadsetPacket, Image, Missing, Pose
from egoguide.protocol.messages import CLOCK_UNCERTAINTY_UNKNOWN

Sample = tuple[int, HeadsetPacket]
IMAGE_STREAM_STALE_NS = 500_000_000  # no head image taken within this long: the image stream has stopped


@dataclass
class MergeConfig:
    pair_window_ms: float = 20.0
    head_image_window_ms: float = 20.0
    # A frame is merged at most this long after its time, so head samples and images that arrive up to
    # this late still pair with it (the page's head images take 20-50 ms). 0: merge at once (lowest
    # latency; the pairing error grows to a headset period and most page images are missed).
    merge_delay_ms: float = 60.0
    early_release: bool = True  # merge before the delay once the sample after and the nearest image are in
    max_queue: int = 16  # frames waiting to be merged; when full the oldest is merged at once (counted)
    interp_max_gap_ms: float = 50.0
    max_extrapolation_ms: float = 20.0
    state_hold_s: float = 2.0  # keep the last recording state/task this long while the headset is silent

    def __post_init__(self) -> None:
        for k in ("pair_window_ms", "head_image_window_ms", "merge_delay_ms", "interp_max_gap_ms",
                  "max_extrapolation_ms", "state_hold_s"):
            v = getattr(self, k)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or v < 0 or v != v:
                raise ValueError(f"merge.{k} must be a non-negative number, not {v!r}")
        if self.merge_delay_ms > 1000:
            raise ValueError(f"merge.merge_delay_ms must be at most 1000 (ms), not {self.merge_delay_ms!r}")
        if not isinstance(self.early_release, bool):
            raise ValueError(f"merge.early_release must be true or false, not {self.early_release!r}")
        if not isinstance(self.max_queue, int) or isinstance(self.max_queue, bool) or not 1 <= self.max_queue <= 1024:
            raise ValueError(f"merge.max_queue must be 1..1024, not {self.max_queue!r}")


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
                       "head_image": 0}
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

    # -- when a frame can be merged -----------------------------------------------------------------
    def ready(self, t_ns: int, now: int | None = None) -> bool:
        """Whether everything a frame at ``t_ns`` can pair with is in: the headset sample after it (or
        the headset is silent) and, on the protocol stream, the head image nearest to it (or images
        have stopped). Waiting longer than this cannot change the frame, only delay it."""
        h = self.headset
        if h is None:
            return True
        now = time.monotonic_ns() if now is None else now
        src = self._source(now)
        if src is None:
            return True
        ring, native = src
        t_remote = self._to_remote(t_ns, native)
        latest = ring.latest()
        if t_remote is None or latest is None:
            return True  # no headset heard yet (or since a clock jump): nothing is coming to wait for
        if now - self._to_local(latest[0], native) > self._silent_ns:
            return True  # the headset is silent (taken off, out of range): neither samples nor images coming
        if latest[0] < t_remote:
            return False  # the sample after the frame is still on its way
        return not native or self._image_ready(t_remote, now)

    def _image_ready(self, t_remote: int, now: int) -> bool:
        imgs = self.headset.images
        before, after = imgs.bracket(t_remote)
        if after is not None or before is None:
            return True  # an image at or after t is in (the nearest is known), or there are no images
        if now - self.headset.to_local(before[0]) > IMAGE_STREAM_STALE_NS:
            return True  # images have stopped (camera refused or off): none is coming
        gap = self._image_gap_ns()
        d = t_remote - before[0]
        # The next image comes at least ``gap`` after this one; if that cannot be nearer, this is it.
        return gap is not None and 2 * d <= gap and d <= self.cfg.head_image_window_ms * 1e6

    def _image_gap_ns(self) -> int | None:
        """A lower bound on the spacing of head images: 80 % of the smallest recent gap."""
        pts = self.headset.images.snapshot()[-9:]
        gaps = [b[0] - a[0] for a, b in zip(pts, pts[1:], strict=False)]
        return int(0.8 * min(gaps)) if gaps else None

    def wait_ready(self, t_ns: int, deadline_ns: int) -> bool:
        """Block until ``ready(t_ns)`` or the deadline (monotonic ns); True if ready. Wakes on every
        headset packet (the source ring's condition), not by polling."""
        h = self.headset
        while True:
            now = time.monotonic_ns()
            src = self._source(now)
            ring = src[0] if src is not None else (h.samples if h is not None else None)
            v = ring.version if ring is not None else 0
            vi = h.images.version if h is not None else 0
            if self.ready(t_ns, now):
                return True
            left = (deadline_ns - now) / 1e9
            if left <= 0 or ring is None:
                return False

            def changed(r: TimeRing[HeadsetPacket] = ring, v: int = v) -> bool:
                return r.version != v

            if ring.wait_for(changed, left) and h.images.version == vi:
                # A packet's image is stored just after its sample: give the link thread a moment.
                time.sleep(0.0005)

    @property
    def _silent_ns(self) -> float:
        """No sample for this long (edge clock): the headset counts as silent, nothing to wait for."""
        return self.cfg.interp_max_gap_ms * 1e6 + 50e6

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
            self.counts["head_image"] += 1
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
        if missing & Missing.CLOCK_UNSYNCED:  # no bound known: never 0, which reads as exact (SPEC §5.2)
            kw["clock_uncertainty_ns"] = CLOCK_UNCERTAINTY_UNKNOWN
        return EdgeFrame(index=index, t_ns=t_ns, wrist_image=wrist_image, missing=int(missing), **kw)
