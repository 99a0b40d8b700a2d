"""Each policy rollout recorded as a store episode, for analysis with the same tools as the data.

Frame ``i`` is runner tick ``i``: the wrist image and the egocentric image (JPEG, as the rig records
them), T^W (the tool pose at the wrist frame's capture time, robot base frame), T^H (the fixed
egocentric camera's calibrated pose), the gripper width, all stamped with the observation time on the
bridge clock. What only a rollout has goes into the episode's metadata under ``"rollout"``:

- ``policy``: name, kind, checkpoint; ``config``: the runner settings; ``result``: how it ended;
- ``ticks``: per frame, ``[t_ns, alpha, inferred, seq, n_targets, dropped, stale, clock_offset_ns]``
  (``alpha`` None for a policy without a gate, ``seq`` 0 when nothing was sent, ``stale`` the refusal
  reason or "", ``clock_offset_ns`` the runner's estimate of bridge − local clock that converted the
  frame times, None without clock sync; rollouts from before it have seven fields);
- ``commands``: per sent command, ``[seq, sent_t_ns, [[dt_ms, x, y, z, qx, qy, qz, qw, g], ...]]`` with
  each target's due time relative to the send time.

``load_rollout(store, episode_id)`` gives it back as arrays next to the episode.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from egoguide.common.geometry import matrix_to_pose
from egoguide.hw.camera.jpeg import JpegEncoder
from egoguide.protocol.messages import EdgeFrame, Missing, RobotCommand

TICK_FIELDS = ("t_ns", "alpha", "inferred", "seq", "n_targets", "dropped", "stale", "clock_offset_ns")


class RolloutRecorder:
    """Writes one episode per rollout into a ``Store`` (created if the folder is new)."""

    def __init__(self, store: Any, rig: str = "robot", session: str = "", jpeg_quality: int = 90) -> None:
        from egoguide.workstation.store import Store

        self.store = store if isinstance(store, Store) else Store(Path(store))
        self.owns_store = not isinstance(store, Store)
        self.rig = rig
        self.session = session or time.strftime("rollouts-%Y%m%d-%H%M%S")
        self.jpeg = JpegEncoder(jpeg_quality)
        self._w: Any = None
        self._ticks: list[list[Any]] = []
        self._commands: list[list[Any]] = []
        self._index = 0
        self.episode_id = ""

    @property
    def active(self) -> bool:
        return self._w is not None

    def start(self, task: str, meta: dict[str, Any] | None = None) -> str:
        if self._w is not None:
            raise RuntimeError("a rollout is already being recorded")
        eid = self.store.new_episode_id(self.session, self.rig)
        m = {"id": eid, "rig": self.rig, "task": task, "session": self.session, "partial": False, "guided": False,
             "operator": "policy", "started_at": time.time(), "kind": "rollout"}
        m.update(meta or {})
        self._w = self.store.open_episode(m)
        self._ticks, self._commands, self._index = [], [], 0
        self.episode_id = eid
        return eid

    def frame(self, t_ns: int, wrist_rgb: np.ndarray | None, head_rgb: np.ndarray | None, T_w: np.ndarray | None,
              T_h: np.ndarray | None, width: float | None, task: str, tick: dict[str, Any]) -> None:
        """One tick. ``tick`` holds the TICK_FIELDS other than t_ns."""
        if self._w is None:
            return
        missing = 0
        wi = self.jpeg.encode(np.ascontiguousarray(wrist_rgb[..., ::-1])) if wrist_rgb is not None else None
        hi = self.jpeg.encode(np.ascontiguousarray(head_rgb[..., ::-1])) if head_rgb is not None else None
        if wi is None:
            missing |= Missing.WRIST_IMAGE
        if hi is None:
            missing |= Missing.HEAD_IMAGE
        f = EdgeFrame(index=self._index, t_ns=int(t_ns), wrist_image=wi, head_image=hi,
                      head_image_t_ns=int(t_ns) if hi is not None else None,
                      wrist_pose=matrix_to_pose(T_w) if T_w is not None else None,
                      head_pose=matrix_to_pose(T_h) if T_h is not None else None,
                      pose_t_ns=int(t_ns), pairing_error_ns=0,
                      gripper_width_m=None if width is None else float(width), recording=True, task=task,
                      missing=int(missing))
        self._w.append(f, int(t_ns))
        self._index += 1
        a = tick.get("alpha")
        self._ticks.append([int(t_ns), None if a is None else round(float(a), 5), bool(tick.get("inferred")),
                            int(tick.get("seq", 0)), int(tick.get("n_targets", 0)), int(tick.get("dropped", 0)),
                            str(tick.get("stale", "")),
                            None if tick.get("clock_offset_ns") is None else int(tick["clock_offset_ns"])])

    def command(self, cmd: RobotCommand, sent_ns: int) -> None:
        if self._w is None:
            return
        tg = [[round((t.t_ns - sent_ns) / 1e6, 3), *(round(v, 6) for v in t.pose.position),
               *(round(v, 6) for v in t.pose.orientation), round(t.gripper_width_m, 6)] for t in cmd.targets]
        self._commands.append([cmd.seq, int(sent_ns), tg])

    def finish(self, result: dict[str, Any], policy: dict[str, Any], config: dict[str, Any]) -> Any:
        """Finalise the episode (None if it had no frame). Returns its catalog row."""
        w, self._w = self._w, None
        if w is None:
            return None
        rollout = {"policy": policy, "config": config, "result": result, "tick_fields": list(TICK_FIELDS),
                   "ticks": self._ticks, "commands": self._commands}
        reason = "stopped" if result.get("termination") not in ("error",) else "error"
        return self.store.finalize(w, {"reason": reason, "wall_time": time.time()}, {"rollout": rollout})

    def close(self) -> None:
        if self._w is not None:
            self.finish({"termination": "aborted"}, {}, {})
        if self.owns_store:
            self.store.close()


@dataclass
class Rollout:
    episode: Any  # store Episode (close it when done)
    alpha: np.ndarray  # (N,) NaN where the policy has no gate or nothing was inferred yet
    ticks: list[dict[str, Any]]
    commands: list[dict[str, Any]]
    result: dict[str, Any]
    policy: dict[str, Any]
    config: dict[str, Any]


def load_rollout(store: Any, episode_id: str) -> Rollout:
    """A recorded rollout: the episode (images, poses, widths) and its per-tick log."""
    from egoguide.workstation.store import Store

    st = store if isinstance(store, Store) else Store(Path(store), readonly=True)
    ep = st.load_episode(episode_id)
    r = ep.meta.get("rollout")
    if not isinstance(r, dict):
        ep.close()
        raise ValueError(f"episode {episode_id} is not a policy rollout")
    fields = r.get("tick_fields", TICK_FIELDS)
    ticks = [dict(zip(fields, t, strict=False)) for t in r.get("ticks", [])]
    alpha = np.array([np.nan if t.get("alpha") is None else float(t["alpha"]) for t in ticks], dtype=np.float64)
    cmds = [{"seq": c[0], "sent_t_ns": c[1], "targets": np.asarray(c[2], dtype=np.float64).reshape(-1, 9)}
            for c in r.get("commands", [])]
    return Rollout(ep, alpha, ticks, cmds, dict(r.get("result", {})), dict(r.get("policy", {})),
                   dict(r.get("config", {})))


__all__ = ["RolloutRecorder", "Rollout", "load_rollout", "TICK_FIELDS"]
