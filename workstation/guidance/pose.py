"""The wrist-pose memory: translation + quaternion, a normalised translation–rotation distance.

    d(a, b) = sqrt( (‖t_a − t_b‖ / σ_t)² + (θ(q_a, q_b) / σ_r)² ),   θ = geodesic angle (0..π)
    sim(a, b) = exp(−d(a, b))

and the memory's similarity of a query is the nearest neighbour's (``pose_k = 1``, the paper) or the mean
over the k nearest. ``exp(−d)`` only makes "higher = more similar" as for images; percentiles do not
depend on the map. The scales σ_t (metres) and σ_r (radians) put the two terms on one footing: from the
config when given, otherwise estimated once from the first ``min_items`` poses as their RMS spread
(σ_t = RMS distance to the mean position, σ_r = RMS geodesic angle to the chordal mean rotation, floored
at 1 cm and 2°), so a unit of d is "one typical spread of this task's wrist poses". Until then the memory
keeps the poses and says it is estimating. The scales are saved with the memory and stay fixed: changing
them would change every stored distance (``rescale`` recomputes all of it, O(n²)).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from egoguide.common.geometry import quat_angle, quat_normalize
from egoguide.workstation.guidance.knn import (
    AddStats,
    KnnMemory,
    MemoryFormatError,
    MemoryScore,
    RowStore,
    _atomic_json,
)

MIN_TRANSLATION_SCALE_M = 0.01
MIN_ROTATION_SCALE_RAD = math.radians(2.0)


def pose_distance(a: np.ndarray, b: np.ndarray, scale_t: float, scale_r: float) -> float:
    """Reference (float64) distance between two poses [x, y, z, qx, qy, qz, qw]."""
    a = np.asarray(a, float)
    b = np.asarray(b, float)
    dt = float(np.linalg.norm(a[:3] - b[:3]))
    th = float(quat_angle(a[3:], b[3:]))
    return math.sqrt((dt / scale_t) ** 2 + (th / scale_r) ** 2)


def check_poses(poses: np.ndarray) -> np.ndarray:
    p = np.asarray(poses, dtype=np.float64)
    if p.ndim == 1:
        p = p[None]
    if p.ndim != 2 or p.shape[1] != 7:
        raise ValueError(f"poses must be (B, 7) [x y z qx qy qz qw], got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError("poses contain NaN or infinity")
    n = np.linalg.norm(p[:, 3:], axis=1)
    if np.any(n < 1e-6):
        raise ValueError("pose quaternion of zero length")
    out = p.copy()
    out[:, 3:] = quat_normalize(p[:, 3:])
    return out


def estimate_scales(poses: np.ndarray) -> tuple[float, float]:
    """(σ_t metres, σ_r radians): RMS spread about the mean position and the chordal mean rotation."""
    p = check_poses(poses)
    t = p[:, :3]
    st = float(np.sqrt(np.mean(np.sum((t - t.mean(axis=0)) ** 2, axis=1))))
    q = p[:, 3:]
    w, v = np.linalg.eigh(q.T @ q)  # chordal L2 mean of ±q: principal eigenvector of Σ q qᵀ
    qm = v[:, -1]
    sr = float(np.sqrt(np.mean(quat_angle(q, np.broadcast_to(qm, q.shape)) ** 2)))
    return max(st, MIN_TRANSLATION_SCALE_M), max(sr, MIN_ROTATION_SCALE_RAD)


class PoseRows(RowStore):
    """Poses stored column-wise: positions (3, n) float64 relative to an origin (the first poses' mean)
    and unit quaternions (4, n) float32, so the per-frame kernel is two small BLAS products over
    contiguous rows; sims = exp(−d) with fixed scales."""

    kind = "pose"
    width = 7
    dtype_name = "float64"  # as saved: world coordinates, exact
    _COLS = 8192  # columns per step: temporaries stay in cache

    def __init__(self, scale_t: float, scale_r: float, origin: Sequence[float] | np.ndarray = (0.0, 0.0, 0.0),
                 capacity: int = 1024) -> None:
        super().__init__(capacity)
        self.scale_t = float(scale_t)
        self.scale_r = float(scale_r)
        self.origin = np.asarray(origin, np.float64).reshape(3)
        self._pt = np.zeros((3, self.capacity), np.float64)
        self._qt = np.zeros((4, self.capacity), np.float32)
        self._pn = np.zeros(self.capacity, np.float64)  # ‖p‖², for ‖a−b‖² = ‖a‖² + ‖b‖² − 2a·b

    def params(self) -> dict[str, Any]:
        return {"scale_t": self.scale_t, "scale_r": self.scale_r, "origin": self.origin.tolist()}

    def empty(self) -> PoseRows:
        return PoseRows(self.scale_t, self.scale_r, self.origin)

    def prepare(self, items: np.ndarray) -> np.ndarray:
        """World-frame poses -> (B, 7) float64 with positions relative to the origin."""
        p = check_poses(items)
        p[:, :3] -= self.origin
        return p

    def append(self, rows: np.ndarray) -> None:
        r = self.prepare(rows)  # rows arrive in world coordinates, like queries
        need = self.count + len(r)
        if need > self.capacity:
            cap = self._grow_to(need)
            pt, qt, pn = np.zeros((3, cap)), np.zeros((4, cap), np.float32), np.zeros(cap)
            pt[:, :self.count] = self._pt[:, :self.count]
            qt[:, :self.count] = self._qt[:, :self.count]
            pn[:self.count] = self._pn[:self.count]
            self._pt, self._qt, self._pn, self.capacity = pt, qt, pn, cap  # readers keep the old ones
        self._pt[:, self.count:need] = r[:, :3].T
        self._qt[:, self.count:need] = r[:, 3:].T
        self._pn[self.count:need] = np.sum(r[:, :3] ** 2, axis=1)
        self.count = need

    def sims(self, queries: np.ndarray, start: int, stop: int) -> np.ndarray:
        pt, qt, pn = self._pt, self._qt, self._pn
        qp = np.ascontiguousarray(queries[:, :3], dtype=np.float64)
        qq = np.ascontiguousarray(queries[:, 3:], dtype=np.float32)
        qn = np.sum(qp * qp, axis=1)[:, None]
        out = np.empty((len(queries), stop - start), np.float32)
        inv_t2 = 1.0 / self.scale_t ** 2
        inv_r = np.float32(2.0 / self.scale_r)  # θ = 2·acos|q·q'|
        for s in range(start, stop, self._COLS):
            e = min(stop, s + self._COLS)
            # translation term in float64: a repeated position keeps distance ~0 (no cancellation)
            dt2 = qp @ pt[:, s:e]
            dt2 *= -2.0
            dt2 += qn
            dt2 += pn[None, s:e]
            np.maximum(dt2, 0.0, out=dt2)
            dt2 *= inv_t2
            o = out[:, s - start:e - start]
            dot = qq @ qt[:, s:e]
            np.abs(dot, out=dot)
            np.minimum(dot, 1.0, out=dot)
            np.arccos(dot, out=dot)
            dot *= inv_r
            dot *= dot
            dot += dt2
            np.sqrt(dot, out=dot)
            np.negative(dot, out=dot)
            np.exp(dot, out=o)
        return out

    def get(self, start: int, stop: int) -> np.ndarray:
        out = np.empty((stop - start, 7), np.float64)
        out[:, :3] = self._pt[:, start:stop].T + self.origin
        out[:, 3:] = self._qt[:, start:stop].T
        return out

    def nbytes(self) -> int:
        return self.count * (3 * 8 + 4 * 4)


class PoseMemory:
    """Wrist-pose memory: a KnnMemory over PoseRows, plus scale estimation from the first poses."""

    def __init__(self, *, k: int = 1, min_items: int = 20, loo: str = "episode", name: str = "pose",
                 scale_t: float | None = None, scale_r: float | None = None) -> None:
        self.k, self.min_items, self.loo, self.name = k, min_items, loo, name
        self.fixed_scales = scale_t is not None and scale_r is not None
        self._cfg_scales = (scale_t, scale_r)
        self._pending: list[tuple[np.ndarray, str]] = []
        self.mem: KnnMemory | None = None
        if scale_t is not None and scale_r is not None:  # fixed_scales
            self.mem = self._new_memory(float(scale_t), float(scale_r), (0.0, 0.0, 0.0))

    def _new_memory(self, st: float, sr: float, origin: Sequence[float] | np.ndarray) -> KnnMemory:
        return KnnMemory(PoseRows(st, sr, origin), k=self.k, min_items=self.min_items, loo=self.loo,
                         name=self.name)

    @property
    def scales(self) -> tuple[float, float] | None:
        if self.mem is None:
            return None
        r = self.mem.rows
        assert isinstance(r, PoseRows)
        return r.scale_t, r.scale_r

    @property
    def size(self) -> int:
        return self.mem.size if self.mem is not None else sum(len(p) for p, _ in self._pending)

    @property
    def reference_size(self) -> int:
        return self.mem.reference_size if self.mem is not None else 0

    def groups(self) -> list[str]:
        if self.mem is not None:
            return self.mem.groups()
        return list(dict.fromkeys(g for _, g in self._pending))

    def status(self) -> str:
        if self.mem is None:
            return f"{self.name}: {self.size} poses, estimating distance scales from the first {self.min_items}"
        return self.mem.status()

    def add(self, poses: np.ndarray, group: str) -> AddStats:
        p = check_poses(poses)
        if self.mem is not None:
            return self.mem.add(p, group)
        self._pending.append((p, group))
        if self.size < self.min_items:
            return AddStats()
        allp = np.concatenate([x for x, _ in self._pending])
        groups = [g for x, g in self._pending for _ in range(len(x))]
        st, sr = estimate_scales(allp)
        cst, csr = self._cfg_scales
        st, sr = (cst or st), (csr or sr)
        self.mem = self._new_memory(st, sr, allp[:, :3].mean(axis=0))
        self._pending = []
        return self.mem.add(allp, groups)

    def score(self, pose: np.ndarray) -> MemoryScore:
        if self.mem is None:
            return MemoryScore(self.name, self.size, 0, None, None, self.status())
        return self.mem.score(check_poses(pose))

    def similarity(self, poses: np.ndarray) -> np.ndarray:
        if self.mem is None:
            raise ValueError(self.status())
        return self.mem.similarity(check_poses(poses))

    def novelty(self, poses: np.ndarray) -> np.ndarray | None:
        return None if self.mem is None else self.mem.novelty(check_poses(poses))

    def loo_values(self) -> np.ndarray:
        return np.zeros(0, np.float32) if self.mem is None else self.mem.loo_values()

    def clear(self) -> None:
        self._pending = []
        self.mem = (self._new_memory(*self._cfg_scales, (0.0, 0.0, 0.0))  # type: ignore[arg-type]  # both set if fixed
                    if self.fixed_scales else None)

    def rescale(self, scale_t: float, scale_r: float) -> None:
        """Recompute everything with new scales (O(n²): for small memories or offline use)."""
        if self.mem is None:
            self._cfg_scales = (scale_t, scale_r)
            return
        n = self.mem.size
        poses = self.mem.rows.get(0, n)
        gids = self.mem._groups[:n]
        names = [self.mem.group_names[g] for g in gids]
        self.mem = self._new_memory(scale_t, scale_r, poses[:, :3].mean(axis=0) if n else (0, 0, 0))
        if n:
            self.mem.add(poses, names)

    # -- persistence ---------------------------------------------------------------------------
    def save(self, folder: str | Path) -> None:
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        if self.mem is not None:
            self.mem.save(folder)
            (folder / "pending.npz").unlink(missing_ok=True)
            return
        # not yet estimated: save the pending poses (tiny) in one atomic file
        tmp = folder / ".pending.npz.tmp"
        poses = np.concatenate([p for p, _ in self._pending]) if self._pending else np.zeros((0, 7))
        with open(tmp, "wb") as fh:
            np.savez(fh, poses=poses, groups=np.array([g for p, g in self._pending for _ in range(len(p))]))
        tmp.replace(folder / "pending.npz")
        _atomic_json(folder / "pending.json", {"k": self.k, "loo": self.loo})

    @classmethod
    def load(cls, folder: str | Path, *, k: int = 1, min_items: int = 20, loo: str = "episode",
             name: str = "pose", scale_t: float | None = None, scale_r: float | None = None) -> PoseMemory:
        folder = Path(folder)
        pm = cls(k=k, min_items=min_items, loo=loo, name=name, scale_t=scale_t, scale_r=scale_r)
        if (folder / "meta.json").exists():
            import json

            meta = json.loads((folder / "meta.json").read_text())
            rp = meta.get("rows_params", {})
            st, sr = float(rp["scale_t"]), float(rp["scale_r"])
            if scale_t is not None and not math.isclose(st, scale_t):
                raise MemoryFormatError(f"{folder}: saved with translation scale {st} m, configured {scale_t}")
            if scale_r is not None and not math.isclose(sr, scale_r):
                raise MemoryFormatError(f"{folder}: saved with rotation scale {sr} rad, configured {scale_r}")
            rows = PoseRows(st, sr, rp.get("origin", (0.0, 0.0, 0.0)))
            # rows.bin holds world coordinates (get() adds the origin back); load re-applies it
            pm.mem = KnnMemory.load(folder, rows, expect={"k": k, "loo": loo})
            pm.mem.name, pm.mem.min_items = name, min_items
        elif (folder / "pending.npz").exists():
            with np.load(folder / "pending.npz") as z:
                poses, groups = z["poses"], z["groups"]
            for g in dict.fromkeys(groups.tolist()):
                pm._pending.append((poses[groups == g], str(g)))
        return pm
