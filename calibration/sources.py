"""Where calibration recordings come from: a folder of images (+ poses), a workstation session log
(EdgeFrames: wrist/head JPEG, T^W, T^H, all on the edge clock), or EdgeFrames received live.

Folder layout (what ``--frames DIR`` reads, and what ``--save DIR`` writes)::

    DIR/000000.png ...          images (png/jpg/jpeg/bmp/tif), in name order
    DIR/frames.csv              optional: name,t_ns           (capture times, ns, any one clock)
    DIR/poses.csv               optional, either per image:   name,x,y,z,qx,qy,qz,qw
                                or a timed stream:            t_ns,x,y,z,qx,qy,qz,qw
                                (metres, unit quaternion xyzw; T_parent_child of the tracked body)

A per-image pose belongs to its image; a timed stream is interpolated (linear + SLERP) to each
image's time from frames.csv, and images outside the stream are left without a pose.
"""

from __future__ import annotations

import csv
import logging
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from egoguide.common.camera_model import CalibrationError
from egoguide.common.geometry import make_pose, matrix_to_quat, pose_to_matrix, slerp

log = logging.getLogger(__name__)

IMAGE_EXT = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
MAX_IMAGES = 20000
MAX_POSE_ROWS = 2_000_000


@dataclass
class CalibFrame:
    name: str
    t_ns: int | None
    image: np.ndarray | None = None  # BGR or grey uint8 (decoded lazily by ``load``)
    jpeg: bytes | None = None
    path: Path | None = None
    pose: np.ndarray | None = None  # 4×4 of the tracked body (controller, robot tool), if any
    head_pose: np.ndarray | None = None

    def load(self, grey: bool = True) -> np.ndarray | None:
        import cv2

        if self.image is None:
            if self.jpeg is not None:
                self.image = cv2.imdecode(np.frombuffer(self.jpeg, np.uint8), cv2.IMREAD_COLOR)
            elif self.path is not None:
                self.image = cv2.imread(str(self.path), cv2.IMREAD_COLOR)
            if self.image is None:
                return None
        img = self.image
        if grey and img.ndim == 3:
            return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        return img


def _csv_rows(path: Path, max_rows: int) -> tuple[list[str], list[dict[str, str]]]:
    with path.open(newline="", encoding="utf-8") as fh:
        rd = csv.DictReader(fh)
        rows = []
        for k, row in enumerate(rd):
            if k >= max_rows:
                raise CalibrationError(f"{path}: more than {max_rows} rows")
            rows.append(row)
        return list(rd.fieldnames or []), rows


def _pose_of(row: dict[str, str], where: str) -> np.ndarray:
    try:
        p = np.array([float(row[k]) for k in ("x", "y", "z")])
        q = np.array([float(row[k]) for k in ("qx", "qy", "qz", "qw")])
    except (KeyError, TypeError, ValueError):
        raise CalibrationError(f"{where}: x,y,z,qx,qy,qz,qw must be numbers") from None
    n = float(np.linalg.norm(q))
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(q))) or not 0.5 < n < 1.5:
        raise CalibrationError(f"{where}: not a finite pose with a unit quaternion")
    return make_pose(p, q / n)


class PoseStream:
    """Timed poses, interpolated (linear position, SLERP orientation) to any time inside the stream."""

    def __init__(self, t_ns: np.ndarray, T: np.ndarray, max_gap_ns: int = 100_000_000) -> None:
        order = np.argsort(t_ns, kind="stable")
        self.t = np.asarray(t_ns, dtype=np.int64)[order]
        self.T = np.asarray(T, dtype=np.float64)[order]
        self.q = matrix_to_quat(self.T[:, :3, :3])
        self.max_gap_ns = max_gap_ns

    def __len__(self) -> int:
        return int(self.t.size)

    def at(self, t_ns: int) -> np.ndarray | None:
        t = self.t
        if t.size == 0 or t_ns < t[0] or t_ns > t[-1]:
            return None
        i = int(np.searchsorted(t, t_ns, side="right"))
        if i >= t.size:
            return self.T[-1].copy()
        a, b = i - 1, i
        if t[b] - t[a] > self.max_gap_ns:
            return None
        u = (t_ns - t[a]) / (t[b] - t[a]) if t[b] > t[a] else 0.0
        p = (1 - u) * self.T[a, :3, 3] + u * self.T[b, :3, 3]
        return make_pose(p, slerp(self.q[a], self.q[b], u))


def frames_from_dir(path: str | Path) -> list[CalibFrame]:
    d = Path(path)
    if not d.is_dir():
        raise CalibrationError(f"{d}: not a folder")
    names = sorted(p for p in d.iterdir() if p.suffix.lower() in IMAGE_EXT and p.is_file())
    if len(names) > MAX_IMAGES:
        raise CalibrationError(f"{d}: more than {MAX_IMAGES} images")
    frames = [CalibFrame(p.name, None, path=p) for p in names]
    by_name = {f.name: f for f in frames}
    fcsv = d / "frames.csv"
    if fcsv.exists():
        cols, rows = _csv_rows(fcsv, MAX_IMAGES)
        if not {"name", "t_ns"} <= set(cols):
            raise CalibrationError(f"{fcsv}: needs the columns name,t_ns")
        for k, r in enumerate(rows):
            f = by_name.get(r["name"])
            if f is None:
                continue
            try:
                f.t_ns = int(r["t_ns"])
            except (TypeError, ValueError):
                raise CalibrationError(f"{fcsv}: row {k + 2}: t_ns must be an integer") from None
    pcsv = d / "poses.csv"
    if pcsv.exists():
        cols, rows = _csv_rows(pcsv, MAX_POSE_ROWS)
        if "name" in cols:
            for k, r in enumerate(rows):
                f = by_name.get(r["name"])
                if f is not None:
                    f.pose = _pose_of(r, f"{pcsv}: row {k + 2}")
        elif "t_ns" in cols:
            ts, Ts = [], []
            for k, r in enumerate(rows):
                try:
                    ts.append(int(r["t_ns"]))
                except (TypeError, ValueError):
                    raise CalibrationError(f"{pcsv}: row {k + 2}: t_ns must be an integer") from None
                Ts.append(_pose_of(r, f"{pcsv}: row {k + 2}"))
            stream = PoseStream(np.array(ts), np.array(Ts))
            for f in frames:
                if f.t_ns is not None:
                    f.pose = stream.at(f.t_ns)
        else:
            raise CalibrationError(f"{pcsv}: needs a name or a t_ns column")
    return frames


def read_pose_stream(path: str | Path) -> PoseStream:
    """A timed pose stream (t_ns,x,y,z,qx,qy,qz,qw) on its own, e.g. a headset/controller log."""
    p = Path(path)
    cols, rows = _csv_rows(p, MAX_POSE_ROWS)
    if "t_ns" not in cols:
        raise CalibrationError(f"{p}: needs a t_ns column")
    ts = [int(r["t_ns"]) for r in rows]
    return PoseStream(np.array(ts, dtype=np.int64), np.array([_pose_of(r, str(p)) for r in rows]))


def save_frames(frames: list[CalibFrame], path: str | Path) -> Path:
    """Write frames (with times and poses where they have them) in the folder layout above."""
    import cv2

    d = Path(path)
    d.mkdir(parents=True, exist_ok=True)
    with (d / "frames.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["name", "t_ns"])
        for f in frames:
            if f.t_ns is not None:
                w.writerow([f.name, f.t_ns])
    posed = [f for f in frames if f.pose is not None]
    if posed:
        with (d / "poses.csv").open("w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["name", "x", "y", "z", "qx", "qy", "qz", "qw"])
            for f in posed:
                assert f.pose is not None  # posed holds only these
                q = matrix_to_quat(f.pose[:3, :3])
                w.writerow([f.name, *(f"{v:.9f}" for v in f.pose[:3, 3]), *(f"{v:.9f}" for v in q)])
    for f in frames:
        if f.jpeg is not None and f.name.lower().endswith((".jpg", ".jpeg")):
            (d / f.name).write_bytes(f.jpeg)
            continue
        img = f.load(grey=False)
        if img is not None:
            cv2.imwrite(str(d / f.name), img)
    return d


def _from_edge_frame(f, view: str, k: int) -> CalibFrame | None:
    img = f.wrist_image if view == "wrist" else f.head_image
    t = f.t_ns if view == "wrist" else (f.head_image_t_ns if f.head_image_t_ns is not None else f.t_ns)
    pose = f.wrist_pose if view == "wrist" else f.head_pose
    return CalibFrame(f"{k:06d}.jpg", int(t), jpeg=bytes(img.data) if img is not None else None,
                      pose=pose_to_matrix(pose) if pose is not None else None,
                      head_pose=pose_to_matrix(f.head_pose) if f.head_pose is not None else None)


def frames_from_log(path: str | Path, view: str = "wrist", rig: str | None = None, key: bytes | None = None
                    ) -> Iterator[CalibFrame]:
    """EdgeFrames from a workstation session log (an LCM log file, ``lcm.EventLog``)."""
    from egoguide.protocol import EdgeFrame, ProtocolError, decode_envelope
    from egoguide.protocol.channels import channel_for

    try:
        import lcm
    except ImportError:
        raise CalibrationError("reading a session log needs the lcm package (the workstation extra)") from None
    p = Path(path)
    if not p.exists():
        raise CalibrationError(f"{p}: no such session log")
    want = channel_for("EdgeFrame")
    ev = lcm.EventLog(str(p), "r")
    k = 0
    bad = 0
    try:
        for e in ev:
            if not e.channel.endswith(want):
                continue
            try:
                env = decode_envelope(e.data, key)
            except ProtocolError:
                bad += 1
                continue
            if not isinstance(env.msg, EdgeFrame) or (rig is not None and env.sender != rig):
                continue
            cf = _from_edge_frame(env.msg, view, k)
            k += 1
            if cf is not None and cf.jpeg is not None:
                yield cf
    finally:
        ev.close()
        if bad:
            log.warning("%s: %d undecodable events skipped", p, bad)


def frames_from_listen(url: str, duration_s: float, view: str = "wrist", key: bytes | None = None,
                       rig: str | None = None, max_frames: int = 20000) -> list[CalibFrame]:
    """EdgeFrames received for ``duration_s`` on a transport URL (e.g. ``udp://?bind=0.0.0.0:7720``,
    the workstation's port: stop the daemon first, or point the edge at another port)."""
    from egoguide.protocol import EdgeFrame
    from egoguide.protocol.transport import open_transport

    t = open_transport(url, key=key, sender="calibrate", clock="calibrate")
    out: list[CalibFrame] = []
    end = time.monotonic() + duration_s
    try:
        while time.monotonic() < end and len(out) < max_frames:
            r = t.recv(timeout=0.1)
            if r is None or not isinstance(r.msg, EdgeFrame) or (rig is not None and r.env.sender != rig):
                continue
            cf = _from_edge_frame(r.msg, view, len(out))
            if cf is not None and cf.jpeg is not None:
                out.append(cf)
    finally:
        t.close()
    return out


def is_still(frames: list[CalibFrame], i: int, max_deg_s: float, max_m_s: float) -> bool:
    """True when the pose around frame i (its neighbours with poses) moves slower than the limits:
    views taken while the hand is still have no motion blur and no timing error in their pose."""
    f = frames[i]
    if f.pose is None or f.t_ns is None:
        return f.pose is not None
    for j in (i - 1, i + 1):
        if 0 <= j < len(frames):
            g = frames[j]
            if g.pose is None or g.t_ns is None or g.t_ns == f.t_ns:
                continue
            dt = abs(g.t_ns - f.t_ns) / 1e9
            R = f.pose[:3, :3].T @ g.pose[:3, :3]
            ang = np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))
            if ang / dt > max_deg_s or np.linalg.norm(g.pose[:3, 3] - f.pose[:3, 3]) / dt > max_m_s:
                return False
    return True
