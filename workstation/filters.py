"""Static episode filters (paper §3.2): deterministic checks before an episode may enter the memory.

An episode is rejected when

1. a required modality is missing beyond a tolerance (fraction of frames, or one gap too long;
   undecodable JPEGs and lost frames count as missing),
2. it is too short,
3. the wrist or head motion jumps implausibly (linear or angular speed between consecutive frames),
4. images are severely blurred (variance of the Laplacian of the grey image) or too dark/bright.

Every threshold is a field of ``FilterConfig`` (the ``[filters]`` table of the workstation config).
A decision names each reason with the frames involved (positions in the stored episode). Image
metrics are cached per episode in ``<store>/metrics/`` so ``egoguide dataset filter`` re-decides a
whole dataset with new thresholds without decoding every JPEG again.
"""

from __future__ import annotations

import logging
import os
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from egoguide.common.geometry import quat_angle
from egoguide.protocol import Missing
from egoguide.workstation.store.episode import Episode, decode_jpeg

log = logging.getLogger(__name__)

METRICS_VERSION = 1
MODALITIES: dict[str, int] = {
    "wrist_image": Missing.WRIST_IMAGE, "head_image": Missing.HEAD_IMAGE, "wrist_pose": Missing.WRIST_POSE,
    "head_pose": Missing.HEAD_POSE, "gripper": Missing.GRIPPER, "headset_sync": Missing.HEADSET_UNSYNCED,
}
MAX_FRAMES_LISTED = 100


@dataclass
class FilterConfig:
    # (1) missing modalities
    required: list[str] = field(default_factory=lambda: ["wrist_image", "head_image", "wrist_pose",
                                                         "head_pose", "gripper"])
    max_missing_fraction: float = 0.05  # of frames, per modality (and of frames lost in transit)
    max_missing_gap_s: float = 0.5  # longest run without the modality
    # per-modality fractions overriding the one above, e.g. {head_image = 0.3} for a headset whose
    # camera runs slower than the wrist camera, so some frames have no head image close enough in time
    missing_fraction: dict[str, float] = field(default_factory=dict)
    # (2) length
    min_frames: int = 20
    min_duration_s: float = 1.0
    # (3) implausible jumps between consecutive frames
    wrist_max_speed_mps: float = 3.0
    wrist_max_angular_speed_rps: float = 15.0
    head_max_speed_mps: float = 2.0
    head_max_angular_speed_rps: float = 8.0
    max_jumps: int = 0  # jumps tolerated per episode and stream
    min_dt_s: float = 0.01  # shorter frame intervals are treated as this (timestamp jitter)
    # (4) images
    image_views: list[str] = field(default_factory=lambda: ["wrist", "head"])
    image_reduce: int = 2  # decode at 1/2 size: 4x fewer pixels; thresholds below are for this scale
    image_stride: int = 1  # check every n-th frame
    blur_min_laplacian_var: float = 20.0  # variance of the Laplacian of the grey image below = blurred
    max_blurred_fraction: float = 0.2
    brightness_min: float = 20.0  # mean grey level 0-255
    brightness_max: float = 235.0
    max_badly_lit_fraction: float = 0.2
    # memory: accepted episodes are downsampled to this rate before they grow the guidance memory
    memory_rate_hz: float = 2.0

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> FilterConfig:
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown filter settings: {', '.join(sorted(unknown))} "
                             f"(known: {', '.join(sorted(known))})")
        cfg = cls(**d)
        cfg.validate()
        return cfg

    def validate(self) -> None:
        """What the field types cannot say (the config loader runs it too)."""
        cfg = self
        bad = [m for m in [*cfg.required, *cfg.missing_fraction] if m not in MODALITIES]
        if bad:
            raise ValueError(f"unknown required modalities {bad}; known: {sorted(MODALITIES)}")
        bad = [v for v in cfg.image_views if v not in ("wrist", "head")]
        if bad:
            raise ValueError(f"image_views must be 'wrist' and/or 'head', not {bad}")
        if cfg.image_reduce not in (1, 2, 4, 8):
            raise ValueError("image_reduce must be 1, 2, 4 or 8")
        if cfg.image_stride < 1:
            raise ValueError("image_stride must be >= 1")

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class Reason:
    code: str  # e.g. "too_short", "missing_head_image", "wrist_jump", "blurred_wrist", "brightness_head"
    detail: str
    frames: list[int] = field(default_factory=list)  # positions in the episode (first MAX_FRAMES_LISTED)
    count: int = 0  # how many frames are involved in all

    def as_dict(self) -> dict[str, Any]:
        return {"code": self.code, "detail": self.detail, "frames": self.frames, "count": self.count}


@dataclass
class Decision:
    accepted: bool
    reasons: list[Reason]
    summary: dict[str, Any]
    config: dict[str, Any]

    @property
    def reason_dicts(self) -> list[dict[str, Any]]:
        return [r.as_dict() for r in self.reasons]

    @property
    def codes(self) -> list[str]:
        return [r.code for r in self.reasons]


# ---- image metrics ------------------------------------------------------------------------------

@dataclass
class ImageMetrics:
    """Per frame and view: variance of the Laplacian, mean grey level, decodable (NaN = not checked)."""

    reduce: int
    stride: int
    blur: dict[str, np.ndarray]
    brightness: dict[str, np.ndarray]
    decodable: dict[str, np.ndarray]  # 1 decodable, 0 undecodable, -1 absent or not checked

    def save(self, path: Path) -> None:
        arrays: dict[str, np.ndarray] = {"params": np.array([METRICS_VERSION, self.reduce, self.stride])}
        for v in self.blur:
            arrays[f"{v}_blur"] = self.blur[v]
            arrays[f"{v}_brightness"] = self.brightness[v]
            arrays[f"{v}_decodable"] = self.decodable[v]
        tmp = path.with_name(path.name + ".tmp")
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)  # type: ignore[arg-type]  # numpy's stub matches **arrays to allow_pickle too
        os.replace(tmp, path)

    @classmethod
    def load(cls, path: Path, reduce: int, stride: int, n: int, views: list[str]) -> ImageMetrics | None:
        try:
            with np.load(path, allow_pickle=False) as z:
                p = z["params"]
                if int(p[0]) != METRICS_VERSION or int(p[1]) != reduce or int(p[2]) != stride:
                    return None
                m = cls(reduce, stride, {}, {}, {})
                for v in views:
                    m.blur[v], m.brightness[v], m.decodable[v] = z[f"{v}_blur"], z[f"{v}_brightness"], \
                        z[f"{v}_decodable"]
                    if len(m.blur[v]) != n:
                        return None
                return m
        except (OSError, KeyError, ValueError):
            return None


def _one(data: bytes | None, reduce: int) -> tuple[float, float, int]:
    if data is None:
        return np.nan, np.nan, -1
    import cv2

    g = decode_jpeg(data, "gray", reduce)
    if g is None or g.size == 0:
        return np.nan, np.nan, 0
    lap = cv2.Laplacian(g, cv2.CV_32F)
    return float(lap.var()), float(g.mean()), 1


_POOL: ThreadPoolExecutor | None = None
_POOL_LOCK = threading.Lock()


def _pool() -> ThreadPoolExecutor:
    global _POOL
    with _POOL_LOCK:
        if _POOL is None:  # OpenCV releases the GIL while decoding: threads use every core
            _POOL = ThreadPoolExecutor(max_workers=max(1, min(4, os.cpu_count() or 1)),
                                       thread_name_prefix="filter-decode")
        return _POOL


class LiveMetrics:
    """Image metrics of one episode computed while it records, so the decision after the stop does
    not wait for hundreds of JPEG decodes. Keyed by (frame index, capture time, view); whatever is not
    done by the time the filters run is computed then."""

    def __init__(self, reduce: int) -> None:
        self.reduce = reduce
        self.values: dict[tuple[int, int, str], tuple[float, float, int]] = {}
        self.closed = False


class MetricsWorker:
    """One background thread computing LiveMetrics from a bounded queue. Never blocks the caller: when
    the queue is full the frame is left for the filters to do."""

    def __init__(self, max_queue: int = 1024) -> None:
        import queue

        self._q: Any = queue.Queue(maxsize=max_queue)
        self._queue_mod = queue
        self.skipped = 0
        self._thread = threading.Thread(target=self._run, name="filter-metrics", daemon=True)
        self._thread.start()

    def submit(self, live: LiveMetrics, index: int, t_ns: int, view: str, data: bytes) -> None:
        try:
            self._q.put_nowait((live, index, t_ns, view, data))
        except self._queue_mod.Full:
            self.skipped += 1

    def _run(self) -> None:
        while True:
            item = self._q.get()
            if item is None:
                return
            live, index, t_ns, view, data = item
            if not live.closed:
                live.values[(index, t_ns, view)] = _one(data, live.reduce)

    def stop(self) -> None:
        self._q.put(None)
        self._thread.join(timeout=5)


def compute_metrics(ep: Episode, views: list[str], reduce: int = 2, stride: int = 1,
                    live: LiveMetrics | None = None) -> ImageMetrics:
    n = len(ep)
    m = ImageMetrics(reduce, stride, {}, {}, {})
    idx = list(range(0, n, stride))
    known = live.values if live is not None and live.reduce == reduce else {}
    index, t_ns = ep.index, ep.t_ns
    for v in views:
        blur = np.full(n, np.nan, np.float32)
        bright = np.full(n, np.nan, np.float32)
        dec = np.full(n, -1, np.int8)
        todo = []
        for i in idx:
            got = known.get((int(index[i]), int(t_ns[i]), v))
            if got is not None:
                blur[i], bright[i], dec[i] = got
            else:
                todo.append(i)
        jpegs = [ep.jpeg(v, i) for i in todo]
        chunk = max(1, len(todo) // 8)
        parts = [list(range(k, min(k + chunk, len(todo)))) for k in range(0, len(todo), chunk)]
        results = list(_pool().map(lambda ks, js=jpegs: [_one(js[k], reduce) for k in ks], parts))
        for ks, rs in zip(parts, results, strict=True):
            for k, (b, br, d) in zip(ks, rs, strict=True):
                i = todo[k]
                blur[i], bright[i], dec[i] = b, br, d
        m.blur[v], m.brightness[v], m.decodable[v] = blur, bright, dec
    return m


def metrics_for(ep: Episode, cfg: FilterConfig, cache_dir: Path | None,
                live: LiveMetrics | None = None) -> ImageMetrics:
    views = list(cfg.image_views)
    path = cache_dir / f"{ep.id}.npz" if cache_dir is not None else None
    if path is not None and path.exists():
        m = ImageMetrics.load(path, cfg.image_reduce, cfg.image_stride, len(ep), views)
        if m is not None:
            return m
    m = compute_metrics(ep, views, cfg.image_reduce, cfg.image_stride, live)
    if path is not None:
        try:
            m.save(path)
        except OSError as e:  # a full disk must not block the decision; the cache is only a cache
            log.warning("could not cache image metrics of %s: %s", ep.id, e)
    return m


# ---- the checks --------------------------------------------------------------------------------

def _listed(mask: np.ndarray) -> tuple[list[int], int]:
    where = np.nonzero(mask)[0]
    return [int(i) for i in where[:MAX_FRAMES_LISTED]], int(len(where))


def _longest_gap_s(absent: np.ndarray, t_ns: np.ndarray, period_s: float) -> tuple[float, int]:
    """Longest time without the modality (from the last frame that had it to the next), and where."""
    if not absent.any():
        return 0.0, -1
    present = np.nonzero(~absent)[0]
    n = len(absent)
    best, where = 0.0, -1
    # Before the first present frame, between present frames, after the last one.
    bounds = [-1, *present.tolist(), n]
    for a, b in zip(bounds, bounds[1:], strict=False):
        if b - a <= 1:
            continue
        t0 = t_ns[a] if a >= 0 else t_ns[0] - int(period_s * 1e9)
        t1 = t_ns[b] if b < n else t_ns[-1] + int(period_s * 1e9)
        gap = (t1 - t0) / 1e9 - period_s
        if gap > best:
            best, where = gap, a + 1
    return best, where


def evaluate(ep: Episode, cfg: FilterConfig | None = None, metrics: ImageMetrics | None = None,
             cache_dir: Path | None = None, live: LiveMetrics | None = None) -> Decision:
    cfg = cfg or FilterConfig()
    reasons: list[Reason] = []
    n = len(ep)
    t = ep.t_ns.astype(np.int64)
    period_s = float(np.median(np.diff(t))) / 1e9 if n > 1 else 0.05
    period_s = period_s if period_s > 0 else 0.05
    summary: dict[str, Any] = {"frames": n, "duration_s": ep.duration_s}

    # (2) too short
    if n < cfg.min_frames or ep.duration_s < cfg.min_duration_s:
        reasons.append(Reason("too_short", f"{n} frames, {ep.duration_s:.2f} s (need {cfg.min_frames} frames "
                                           f"and {cfg.min_duration_s:g} s)", [], n))
    if n == 0:
        return Decision(False, reasons, summary, cfg.as_dict())

    # frames lost in transit: values of the edge's frame counter that never arrived. Frames are stored in
    # capture order and the counter runs in emission order; the two can disagree by a frame (one sent
    # without its late camera image), so count absent values, not steps that are not +1.
    idx = ep.index.astype(np.int64)
    have = np.unique(idx)
    lost = int(have[-1] - have[0] + 1 - len(have)) if n > 1 else 0
    summary["frames_lost"] = lost
    if lost / (n + lost) > cfg.max_missing_fraction:
        frames, count = _listed(~np.isin(idx - 1, have) & (idx > have[0]))  # the first frame after each gap
        reasons.append(Reason("frames_lost", f"{lost} of {n + lost} frames lost in transit "
                                             f"(limit {cfg.max_missing_fraction:.1%})", frames, count))

    # (4) image metrics first: undecodable JPEGs count as a missing image
    views = [v for v in cfg.image_views]
    m = metrics if metrics is not None else (metrics_for(ep, cfg, cache_dir, live) if views else None)
    undecodable: dict[str, np.ndarray] = {}
    if m is not None:
        for v in views:
            undecodable[v] = m.decodable[v] == 0

    # (1) missing modalities
    for name in cfg.required:
        bit = MODALITIES[name]
        absent = (ep.missing & bit) != 0
        view = name.removesuffix("_image") if name.endswith("_image") else None
        n_undec = 0
        if view is not None and view in undecodable:
            n_undec = int(undecodable[view].sum())
            absent = absent | undecodable[view]
        frac = int(absent.sum()) / n
        limit = cfg.missing_fraction.get(name, cfg.max_missing_fraction)
        gap, where = _longest_gap_s(absent, t, period_s)
        summary[f"missing_{name}"] = round(frac, 4)
        if frac > limit or gap > cfg.max_missing_gap_s:
            frames, count = _listed(absent)
            what = f"{name} absent in {frac:.1%} of frames (limit {limit:.1%})"
            if n_undec:
                what += f", {n_undec} undecodable"
            what += f"; longest gap {gap:.2f} s (limit {cfg.max_missing_gap_s:g} s)"
            if where >= 0:
                what += f" from frame {where}"
            reasons.append(Reason(f"missing_{name}", what, frames, count))
    # a gap in the stream itself (nothing arrived) is missing everything
    if n > 1:
        dts = np.diff(t) / 1e9
        gaps = dts - period_s > cfg.max_missing_gap_s
        if gaps.any():
            frames, count = _listed(np.concatenate([[False], gaps]))
            reasons.append(Reason("frame_gap", f"no frame for {dts.max():.2f} s "
                                               f"(limit {cfg.max_missing_gap_s:g} s)", frames, count))

    # (3) implausible jumps
    for name, lim_v, lim_w in (("wrist", cfg.wrist_max_speed_mps, cfg.wrist_max_angular_speed_rps),
                               ("head", cfg.head_max_speed_mps, cfg.head_max_angular_speed_rps)):
        pose = ep.wrist_pose if name == "wrist" else ep.head_pose
        if n < 2:
            break
        ok = np.isfinite(pose).all(axis=1)
        pair = ok[1:] & ok[:-1]
        dt = np.maximum(np.diff(t) / 1e9, cfg.min_dt_s)
        speed = np.linalg.norm(np.diff(pose[:, :3], axis=0), axis=1) / dt
        q0, q1 = pose[:-1, 3:], pose[1:, 3:]
        w = np.zeros(n - 1)
        if pair.any():
            w[pair] = quat_angle(q0[pair], q1[pair]) / dt[pair]
        speed = np.where(pair, speed, 0.0)
        jump = (speed > lim_v) | (w > lim_w)
        summary[f"{name}_max_speed_mps"] = round(float(speed.max()), 4)
        summary[f"{name}_max_angular_speed_rps"] = round(float(w.max()), 4)
        if int(jump.sum()) > cfg.max_jumps:
            frames, count = _listed(np.concatenate([[False], jump]))
            reasons.append(Reason(f"{name}_jump", f"{count} implausible {name} jumps: up to {speed.max():.2f} m/s "
                                                  f"(limit {lim_v:g}) and {w.max():.2f} rad/s (limit {lim_w:g})",
                                  frames, count))

    # (4) blur and brightness
    if m is not None:
        for v in views:
            checked = m.decodable[v] == 1
            nc = int(checked.sum())
            if nc == 0:
                continue
            dark = checked & (m.brightness[v] < cfg.brightness_min)
            bright = checked & (m.brightness[v] > cfg.brightness_max)
            # A black or washed-out image has no texture to measure: it counts as badly lit, not blurred.
            blurred = checked & ~dark & ~bright & (m.blur[v] < cfg.blur_min_laplacian_var)
            summary[f"{v}_blur_median"] = round(float(np.nanmedian(m.blur[v][checked])), 2)
            summary[f"{v}_brightness_median"] = round(float(np.nanmedian(m.brightness[v][checked])), 2)
            fb = int(blurred.sum()) / nc
            if fb > cfg.max_blurred_fraction:
                frames, count = _listed(blurred)
                reasons.append(Reason(f"blurred_{v}", f"{fb:.0%} of {v} images blurred (Laplacian variance < "
                                                      f"{cfg.blur_min_laplacian_var:g}; limit "
                                                      f"{cfg.max_blurred_fraction:.0%})", frames, count))
            fl = int((dark | bright).sum()) / nc
            if fl > cfg.max_badly_lit_fraction:
                frames, count = _listed(dark | bright)
                reasons.append(Reason(f"brightness_{v}", f"{fl:.0%} of {v} images outside brightness "
                                                         f"{cfg.brightness_min:g}-{cfg.brightness_max:g} "
                                                         f"({int(dark.sum())} dark, {int(bright.sum())} bright; "
                                                         f"limit {cfg.max_badly_lit_fraction:.0%})", frames, count))
    return Decision(not reasons, reasons, summary, cfg.as_dict())
