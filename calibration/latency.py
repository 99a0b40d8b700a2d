"""Latency: clock offset and round-trip statistics between the machines, and the camera-to-pose delay.

Camera-to-pose delay (as exUMI aligns its GoPro with the Quest, here by cross-correlation): swing the
gripper by hand for 10-30 s in front of anything textured (a ChArUco board is best). The motion the
camera sees (``image_motion``: median optical flow, or ``board_angular_speed``: the board pose's
rotation rate) is a delayed copy of the motion the controller reports (``pose_angular_speed``).
``estimate_delay`` finds the lag that maximises their correlation, evaluating the pose signal at
the camera's own sample times for every candidate lag on a 1 ms grid (no resampling of the sparse
camera signal), and refines the peak to a fraction of the grid by a parabola through it and its
neighbours.

Sign: ``camera_delay_ms`` > 0 means a frame's timestamp is that much *later* than the moment its
image shows, measured against the headset's pose stream. The edge subtracts it from every frame's
capture time before pairing the frame with a pose (``[camera] latency_file`` in edge.toml).

Latency file (JSON, written by ``egoguide calibrate latency``, read by the edge)::

    {"format": "egoguide-latency", "version": 1,
     "camera_delay_ms": 37.2,          # what the edge applies (the total, not a correction)
     "measured_ms": 12.1,              # the residual seen in the recording this came from
     "applied_ms": 25.1,               # the delay the edge applied while that recording was made
     "peak_correlation": 0.93, "signal": "flow", "clock": {...}, "created": "...", "meta": {}}
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from egoguide.calibration.pose import rot_angle
from egoguide.common.camera_model import CalibrationError
from egoguide.common.latency_file import (  # noqa: F401 (the calibration suite's API)
    LATENCY_FORMAT,
    LATENCY_VERSION,
    MAX_DELAY_MS,
    LatencyCalibration,
    camera_delay_ns,
    load_latency,
    save_latency,
)


# -- motion signals -----------------------------------------------------------------------------------
def pose_angular_speed(t_ns: np.ndarray, rotations: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Angular speed (rad/s) between consecutive orientations (N,3,3), at the midpoints (ns)."""
    t = np.asarray(t_ns, dtype=np.int64)
    R = np.asarray(rotations, dtype=np.float64)
    if len(t) != len(R) or len(t) < 3:
        raise ValueError("need at least 3 timed orientations")
    order = np.argsort(t, kind="stable")
    t, R = t[order], R[order]
    keep = np.concatenate([[True], np.diff(t) > 0])
    t, R = t[keep], R[keep]
    dt = np.diff(t) / 1e9
    rel = np.einsum("nji,njk->nik", R[:-1], R[1:])  # R_i^T R_{i+1}
    c = np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1.0, 1.0)
    ang = np.arccos(c)
    mid = t[:-1] + (np.diff(t) // 2)
    return mid, ang / dt


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Least-squares rotation R with R a_k ≈ b_k for unit rays (Kabsch, no translation)."""
    U, _, Vt = np.linalg.svd(b.T @ a)
    return U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt


def image_motion(frames: Iterable[tuple[int, np.ndarray]], camera: Any = None, max_corners: int = 300,
                 min_tracked: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """Motion seen by the camera between consecutive frames, at the midpoints (ns).

    Sparse Lucas-Kanade on Shi-Tomasi corners of the earlier frame. With the camera's intrinsics
    (``camera``: a CameraModel) the tracked pixels become rays and the rotation that best maps one
    set onto the other (Kabsch, with outlier rejection) gives the angular speed in rad/s: the same
    quantity the pose stream gives, so the correlation peak is sharp and unbiased. Without intrinsics
    the median image speed in px/s stands in for it (good to a few ms: how image speed depends on
    the rotation axis differs from the angular speed, which can shift the peak a little).
    Pairs with too few tracked points are skipped."""
    import cv2

    ts, vs = [], []
    prev: tuple[int, np.ndarray] | None = None
    for t, img in frames:
        grey = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        if prev is not None and t > prev[0]:
            v = _pair_motion(prev[1], grey, (t - prev[0]) / 1e9, camera, max_corners, min_tracked)
            if v is not None:
                ts.append(prev[0] + (t - prev[0]) // 2)
                vs.append(v)
        prev = (t, grey)
    return np.asarray(ts, dtype=np.int64), np.asarray(vs, dtype=np.float64)


def _pair_motion(g0: np.ndarray, g1: np.ndarray, dt: float, camera: Any, max_corners: int, min_tracked: int
                 ) -> float | None:
    import cv2

    p0 = cv2.goodFeaturesToTrack(g0, max_corners, 0.01, 5)
    if p0 is None or len(p0) < min_tracked:
        return None
    p1, st, _err = cv2.calcOpticalFlowPyrLK(g0, g1, p0, None, winSize=(15, 15), maxLevel=3)
    ok = st.reshape(-1) == 1
    if ok.sum() < min_tracked:
        return None
    a = p0.reshape(-1, 2)[ok].astype(np.float64)
    b = p1.reshape(-1, 2)[ok].astype(np.float64)
    if camera is None:
        return float(np.median(np.linalg.norm(b - a, axis=1))) / dt
    ra, va = camera.unproject(a)
    rb, vb = camera.unproject(b)
    keep = va & vb
    if keep.sum() < min_tracked:
        return None
    ra, rb = ra[keep], rb[keep]
    for _ in range(3):  # refit without the tracks the rotation does not explain (moving things, bad tracks)
        R = _rotation_between(ra, rb)
        err = np.arccos(np.clip(np.einsum("ij,ij->i", ra @ R.T, rb), -1.0, 1.0))
        lim = max(3.0 * float(np.median(err)), 1e-4)
        inl = err <= lim
        if inl.all() or inl.sum() < min_tracked:
            break
        ra, rb = ra[inl], rb[inl]
    return rot_angle(_rotation_between(ra, rb)) / dt


def board_angular_speed(t_ns: np.ndarray, T_cam_board: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The camera's angular speed from board poses (the board is still, the camera turns)."""
    T = np.asarray(T_cam_board)
    return pose_angular_speed(t_ns, T[:, :3, :3])


# -- cross-correlation ---------------------------------------------------------------------------------
@dataclass
class DelayEstimate:
    delay_s: float  # camera timestamps are this much late against the pose stream
    peak_correlation: float
    second_peak: float  # the best correlation at least 3 grid steps away from the peak's lobe
    lags_s: np.ndarray
    correlation: np.ndarray
    samples: int

    @property
    def delay_ms(self) -> float:
        return self.delay_s * 1e3

    @property
    def confident(self) -> bool:
        return self.peak_correlation >= 0.5 and self.second_peak < 0.9 * self.peak_correlation

    def describe(self) -> str:
        q = "" if self.confident else "  (LOW CONFIDENCE: swing the gripper faster and more irregularly)"
        return (f"camera-to-pose delay {self.delay_ms:+.2f} ms (correlation {self.peak_correlation:.3f}, "
                f"next-best lag {self.second_peak:.3f}, {self.samples} camera samples){q}")


def _corr(a: np.ndarray, b: np.ndarray) -> float:
    a = a - a.mean()
    b = b - b.mean()
    d = math.sqrt(float(a @ a) * float(b @ b))
    return float(a @ b) / d if d > 0 else 0.0


def estimate_delay(t_cam_ns: np.ndarray, s_cam: np.ndarray, t_pose_ns: np.ndarray, s_pose: np.ndarray, *,
                   max_lag_s: float = 0.5, step_s: float = 0.001, min_overlap: float = 0.6) -> DelayEstimate:
    """The lag τ maximising corr(s_cam(t), s_pose(t − τ)) over |τ| ≤ ``max_lag_s``."""
    tc = np.asarray(t_cam_ns, dtype=np.float64) / 1e9
    sc = np.asarray(s_cam, dtype=np.float64)
    tp = np.asarray(t_pose_ns, dtype=np.float64) / 1e9
    sp = np.asarray(s_pose, dtype=np.float64)
    if tc.size < 10 or tp.size < 10:
        raise ValueError(f"too few samples ({tc.size} camera, {tp.size} pose): record at least 10 s of motion")
    order = np.argsort(tp)
    tp, sp = tp[order], sp[order]
    # Times relative to the first pose sample, so float64 keeps sub-microsecond resolution.
    t0 = tp[0]
    tc, tp = tc - t0, tp - t0
    n_steps = int(round(max_lag_s / step_s))
    lags = np.arange(-n_steps, n_steps + 1) * step_s
    corr = np.full(lags.shape, np.nan)
    need = max(10, int(min_overlap * tc.size))
    for k, lag in enumerate(lags):
        q = tc - lag
        ok = (q >= tp[0]) & (q <= tp[-1])
        if ok.sum() < need:
            continue
        corr[k] = _corr(sc[ok], np.interp(q[ok], tp, sp))
    if not np.any(np.isfinite(corr)):
        raise ValueError("the camera and pose recordings do not overlap in time")
    c = np.where(np.isfinite(corr), corr, -np.inf)
    i = int(np.argmax(c))
    delay = float(lags[i])
    if 0 < i < len(c) - 1 and np.isfinite(c[i - 1]) and np.isfinite(c[i + 1]):
        den = c[i - 1] - 2 * c[i] + c[i + 1]
        if den < 0:
            delay += step_s * 0.5 * (c[i - 1] - c[i + 1]) / den
    # The main lobe: walk down from the peak while the correlation keeps falling.
    lo = i
    while lo > 0 and c[lo - 1] < c[lo]:
        lo -= 1
    hi = i
    while hi < len(c) - 1 and c[hi + 1] < c[hi]:
        hi += 1
    outside = np.concatenate([c[:max(lo - 3, 0)], c[hi + 4:]])
    outside = outside[np.isfinite(outside)]
    second = float(outside.max()) if outside.size else -1.0
    return DelayEstimate(delay, float(c[i]), second, lags, corr, int(tc.size))


# -- clock statistics -----------------------------------------------------------------------------------
@dataclass
class ClockStats:
    peer: str
    samples: int
    offset_ms: float  # peer clock − local clock (the estimator's, at the newest sample)
    uncertainty_ms: float
    skew_ppm: float
    rtt_min_ms: float
    rtt_median_ms: float
    rtt_p95_ms: float
    rtt_max_ms: float
    offset_spread_ms: float  # std of the per-exchange offsets (the jitter a single exchange has)
    lost: int = 0

    def as_dict(self) -> dict[str, Any]:
        return {k: (round(v, 4) if isinstance(v, float) else v) for k, v in self.__dict__.items()}

    def line(self) -> str:
        return (f"{self.peer:<12} offset {self.offset_ms:+10.3f} ms ± {self.uncertainty_ms:.3f}  skew "
                f"{self.skew_ppm:+7.2f} ppm  RTT min {self.rtt_min_ms:.3f} / median {self.rtt_median_ms:.3f} / "
                f"p95 {self.rtt_p95_ms:.3f} / max {self.rtt_max_ms:.3f} ms  ({self.samples} exchanges"
                + (f", {self.lost} lost" if self.lost else "") + ")")


def clock_stats(peer: str, stamps: Iterable[tuple[int, int, int, int]], lost: int = 0) -> ClockStats:
    """Statistics of four-timestamp exchanges (t1, t4 local; t2, t3 on the peer), fitted with the
    project's NTP-style estimator (min-delay envelopes, skew)."""
    from egoguide.protocol.clocksync import ClockSyncConfig, ClockSyncEstimator

    rows = [tuple(int(x) for x in s) for s in stamps]
    if not rows:
        raise ValueError(f"{peer}: no clock-sync exchanges")
    newest = max(r[3] for r in rows)
    est = ClockSyncEstimator(ClockSyncConfig(window_s=1e6, max_samples=100000, min_samples=1),
                             clock_ns=lambda: newest)
    offs, rtts = [], []
    for t1, t2, t3, t4 in sorted(rows, key=lambda r: r[0]):
        s = est.add(t1, t2, t3, t4)
        if s is not None:
            offs.append(s.offset_ns)
            rtts.append(s.rtt_ns)
    if not rtts:
        raise ValueError(f"{peer}: every exchange was refused (negative or huge round trip)")
    r = np.asarray(rtts, dtype=np.float64) / 1e6
    return ClockStats(peer, len(rtts), est.offset_at(newest) / 1e6, est.uncertainty_at(newest) / 1e6,
                      est.skew_ppm, float(r.min()), float(np.median(r)), float(np.percentile(r, 95)),
                      float(r.max()), float(np.std(np.asarray(offs)) / 1e6), lost)


def measure_clock(peer: str, addr: tuple[str, int], count: int = 100, rate_hz: float = 20.0,
                  timeout_s: float = 0.5, key: bytes | None = None, bind: str = "0.0.0.0:0"
                  ) -> tuple[ClockStats, list[tuple[int, int, int, int]]]:
    """A live exchange: ``count`` TimeSyncRequests over UDP to a peer that answers them (an edge's
    control port, the headset or its emulator, a workstation)."""
    from egoguide.protocol import TimeSyncReply, TimeSyncRequest
    from egoguide.protocol.transport import open_transport

    t = open_transport(f"udp://{addr[0]}:{addr[1]}?bind={bind}", key=key, sender="calibrate", clock="calibrate")
    stamps: list[tuple[int, int, int, int]] = []
    outstanding: dict[int, int] = {}
    rid = int.from_bytes(os.urandom(3), "little")
    period = 1.0 / rate_hz
    try:
        sent = 0
        next_send = time.monotonic()
        end_wait = None
        while True:
            now = time.monotonic()
            if sent < count and now >= next_send:
                t1 = time.monotonic_ns()
                outstanding[rid] = t1
                t.send(TimeSyncRequest(id=rid, t1_ns=t1))
                rid = (rid + 1) & 0xFFFFFFFF
                sent += 1
                next_send = now + period
                if sent == count:
                    end_wait = now + timeout_s
            if end_wait is not None and (now >= end_wait or not outstanding):
                break
            r = t.recv(timeout=min(period, 0.05))
            if r is None or not isinstance(r.msg, TimeSyncReply):
                continue
            m = r.msg
            sent_t1 = outstanding.pop(m.id, None)
            if sent_t1 is None or sent_t1 != m.t1_ns:
                continue
            stamps.append((sent_t1, m.t2_ns, m.t3_ns, r.recv_t_ns))
    finally:
        t.close()
    if not stamps:
        raise TimeoutError(f"{peer} at {addr[0]}:{addr[1]} answered none of {count} time-sync requests "
                           "(is it running, and is the address its control port?)")
    return clock_stats(peer, stamps, lost=count - len(stamps)), stamps


def read_stamps(path: str | Path) -> dict[str, list[tuple[int, int, int, int]]]:
    """Exchanges from a CSV file with columns t1_ns,t2_ns,t3_ns,t4_ns (and optionally peer)."""
    import csv

    p = Path(path)
    out: dict[str, list[tuple[int, int, int, int]]] = {}
    with p.open(newline="") as fh:
        rd = csv.DictReader(fh)
        need = {"t1_ns", "t2_ns", "t3_ns", "t4_ns"}
        if rd.fieldnames is None or not need <= set(rd.fieldnames):
            raise CalibrationError(f"{p}: needs the columns {', '.join(sorted(need))}")
        for k, row in enumerate(rd):
            if k > 1_000_000:
                raise CalibrationError(f"{p}: more than a million rows")
            try:
                s = (int(row["t1_ns"]), int(row["t2_ns"]), int(row["t3_ns"]), int(row["t4_ns"]))
            except (TypeError, ValueError):
                raise CalibrationError(f"{p}: row {k + 2}: times must be integers (ns)") from None
            out.setdefault(row.get("peer") or p.stem, []).append(s)
    return out


def pairwise_offsets(stats: list[ClockStats], local: str = "workstation") -> list[tuple[str, str, float]]:
    """Offsets between every pair of clocks measured from one host: (a, b, b − a in ms)."""
    clocks = {local: 0.0, **{s.peer: s.offset_ms for s in stats}}
    names = list(clocks)
    return [(a, b, clocks[b] - clocks[a]) for i, a in enumerate(names) for b in names[i + 1:]]


