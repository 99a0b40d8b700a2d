"""Turning an action chunk into timed absolute targets, with UMI's latency compensation.

UMI's scheme (``eval_real.py``; notes/umi-family.md): the chunk's steps are anchored to the time of
the observation they were predicted from, not to when the prediction came out, so the time spent
capturing, transferring and inferring is not silently added to every target. Step ``i`` is due at

    t_i = t_obs + dt_i - action_latency

where ``dt_i`` is the step's offset after the observation (``ActionChunk.dt_s``) and
``action_latency`` the robot's actuation delay (UMI's ``robot_action_latency``: the arm is asked to be
there that much earlier, so that it actually is there at ``t_obs + dt_i``). Targets with
``t_i <= now + exec_margin`` are dropped: they are already due (or will be before the command can
reach the arm), and sending them would make the arm hurry to catch up with the past. When every
target is dropped, the last one is kept and scheduled one loop period from now (UMI does the same),
so the arm still heads for where the policy wanted it to end up.

Observation latency is compensated at the source: camera frames carry their capture time (minus the
camera's calibrated delay), robot states their sample time, and the runner interpolates the robot
pose to the wrist frame's capture time, so the observation the policy sees is one instant.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Scheduled:
    indices: np.ndarray  # chunk steps kept, in order
    t_ns: np.ndarray  # their due times (bridge clock)
    dropped: int  # steps dropped as already due
    fallback: bool = False  # every step was due: only the last kept, one period ahead


def schedule_chunk(obs_t_ns: int, dt_s: np.ndarray, now_ns: int, *, exec_margin_s: float = 0.01,
                   action_latency_s: float = 0.0, period_ns: int = 100_000_000,
                   start: int = 0) -> Scheduled:
    """Which steps of a chunk to send now and when each is due. ``start``: steps before it were
    already executed (a chunk used for several loop ticks) and are not considered."""
    dt = np.asarray(dt_s, dtype=np.float64).reshape(-1)
    if dt.size == 0:
        raise ValueError("empty chunk")
    if not np.all(np.isfinite(dt)) or np.any(np.diff(dt) <= 0):
        raise ValueError("chunk step times must be finite and increasing")
    t = int(obs_t_ns) + np.round(dt * 1e9).astype(np.int64) - int(round(action_latency_s * 1e9))
    idx = np.arange(dt.size)
    cand = idx >= start
    keep = cand & (t > int(now_ns) + int(round(exec_margin_s * 1e9)))
    if keep.any():
        k = idx[keep]
        return Scheduled(k, t[k], int(cand.sum() - keep.sum()))
    last = dt.size - 1
    return Scheduled(np.array([last]), np.array([int(now_ns) + int(period_ns)], dtype=np.int64),
                     int(cand.sum()) - 1, fallback=True)


def too_old(t_ns: int | None, now_ns: int, max_age_s: float) -> bool:
    """An observation part is stale when it is missing or older than ``max_age_s`` (or from the
    future by more than that: a clock that jumped is no better than an old sample)."""
    if t_ns is None:
        return True
    age = now_ns - int(t_ns)
    lim = int(max_age_s * 1e9)
    return age > lim or age < -lim


__all__ = ["Scheduled", "schedule_chunk", "too_old"]
