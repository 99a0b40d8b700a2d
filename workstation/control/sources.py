"""What the policy runner observes: robot states from the bus, and the two cameras.

- ``StateTracker`` keeps the recent ``RobotState`` samples (bridge clock) and interpolates the tool
  pose and gripper width to any instant among them, so the pose paired with a wrist frame is the pose
  at that frame's capture time (UMI's alignment of low-dimensional data to the camera).
- ``StreamFeed``: a ``hw.camera`` device (``opencv://0``, ``sim://127.0.0.1:7790?camera=ego``, …) run
  in its own thread by ``CameraStream``; the runner takes the newest frame at each tick.
- ``WorldFeed``: the simulated world's camera rendered in-process at the clock's now, for the
  lockstep evaluation (where bridge, world and runner share one process and one simulated clock).
"""

from __future__ import annotations

import collections
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from egoguide.common.geometry import interpolate_pose, make_pose, pose_to_matrix
from egoguide.protocol.messages import RobotState


@dataclass(frozen=True)
class Frame:
    t_ns: int  # capture time, on the runner's clock (the bridge's)
    rgb: np.ndarray  # H×W×3 uint8 RGB


class CameraFeed(Protocol):
    name: str

    def latest(self) -> Frame | None: ...

    def close(self) -> None: ...


class StateTracker:
    """Newest-first history of robot states (ordered by their own sample time)."""

    def __init__(self, history: int = 64) -> None:
        self.states: collections.deque[RobotState] = collections.deque(maxlen=history)
        self.received = 0
        self.out_of_order = 0

    def add(self, s: RobotState) -> None:
        self.received += 1
        if self.states and s.t_ns <= self.states[-1].t_ns:
            self.out_of_order += 1  # a duplicate or a late one: the history stays ordered
            return
        self.states.append(s)

    @property
    def latest(self) -> RobotState | None:
        return self.states[-1] if self.states else None

    def at(self, t_ns: int) -> tuple[np.ndarray, float]:
        """(tool pose 4×4, gripper width) at ``t_ns``: interpolated between the two samples around it;
        clamped to the oldest/newest sample outside the history (never extrapolated)."""
        if not self.states:
            raise LookupError("no robot state yet")
        st = self.states
        if t_ns >= st[-1].t_ns or len(st) == 1:
            s = st[-1]
            return pose_to_matrix(s.tcp_pose), float(s.gripper_width_m)
        if t_ns <= st[0].t_ns:
            s = st[0]
            return pose_to_matrix(s.tcp_pose), float(s.gripper_width_m)
        # few samples (≤ history): a linear scan from the newest end finds the pair quickly
        i = len(st) - 1
        while st[i - 1].t_ns > t_ns:
            i -= 1
        a, b = st[i - 1], st[i]
        u = (t_ns - a.t_ns) / (b.t_ns - a.t_ns)
        p, q = interpolate_pose(np.asarray(a.tcp_pose.position), np.asarray(a.tcp_pose.orientation),
                                np.asarray(b.tcp_pose.position), np.asarray(b.tcp_pose.orientation), u)
        w = (1 - u) * a.gripper_width_m + u * b.gripper_width_m
        return make_pose(p, q), float(w)


class StreamFeed:
    """A camera device in a capture thread; ``latest`` is the newest frame (RGB), kept until replaced."""

    def __init__(self, url: str, name: str, stale_s: float = 1.0, clock: Any = None) -> None:
        """``clock``: the runner's clock; frame times on this host's monotonic clock are converted to
        it (``clock.from_local``: the bridge's clock when the runner is elsewhere). A camera whose
        ``clock_domain`` is ``"bridge"`` (``sim://``: stamped by the world the bridge drives) is
        already on the bridge's clock."""
        from egoguide.hw.camera import open_camera
        from egoguide.hw.camera.stream import CameraStream

        self.name = name
        self.url = url
        cam = open_camera(url)
        self.clock_domain = str(getattr(cam, "clock_domain", "local"))
        from_local = getattr(clock, "from_local", None)
        self._convert: Callable[[int], int] | None = from_local if self.clock_domain == "local" else None
        self.stream = CameraStream(cam, name=name, stale_s=stale_s).start()
        self._last: Frame | None = None
        self._lock = threading.Lock()

    def latest(self) -> Frame | None:
        f = self.stream.get(0.0)
        if f is not None:
            t = int(f.t_ns) if self._convert is None else int(self._convert(int(f.t_ns)))
            with self._lock:
                self._last = Frame(t, np.ascontiguousarray(f.image[..., ::-1]))
        return self._last

    def close(self) -> None:
        self.stream.stop()


class WorldFeed:
    """A simulated camera rendered on demand from a world that is stepped in this process."""

    def __init__(self, world_fn: Callable[[], Any], camera: str, size: int, now_ns: Callable[[], int],
                 lock: Any = None, name: str = "") -> None:
        self.world_fn, self.camera, self.size, self.now_ns = world_fn, camera, int(size), now_ns
        self.lock = lock
        self.name = name or camera
        self.frozen: Frame | None = None  # tests: a camera stuck on one old frame

    def latest(self) -> Frame | None:
        if self.frozen is not None:
            return self.frozen
        if self.lock is not None:
            with self.lock:
                return Frame(self.now_ns(), self.world_fn().render(self.camera, self.size))
        return Frame(self.now_ns(), self.world_fn().render(self.camera, self.size))

    def close(self) -> None:
        pass


__all__ = ["Frame", "CameraFeed", "StateTracker", "StreamFeed", "WorldFeed"]
