"""Coverage analysis (paper §5, "Dataset distribution"): how widely a dataset spreads in feature space.

- ``covariance_trace(X)``: the trace of the feature covariance, Σ_d Var(X[:, d]), per view and encoder
  (the paper reports 3–5 % more for guided than unguided data);
- ``pose_spread(P)``: the same for wrist translations (m²) plus the RMS rotation about the mean (degrees);
- ``projection(sets, "pca" | "tsne")`` and ``plot_projection``: a 2-D map of two (or more) datasets in one
  shared projection, one panel per view and encoder, as PNG.

The core takes arrays; ``dataset_features`` turns store episodes into them with the guidance engine's
own encoders and decoding, so the numbers describe exactly what the memories see.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from egoguide.common.geometry import quat_angle
from egoguide.workstation.guidance.engine import (
    GuidanceEngine,
    _episode_image,
    _ImageSource,
    downsample_indices,
)


def covariance_trace(x: np.ndarray) -> float:
    """Σ_d Var(x[:, d]) with the unbiased estimator; NaN for fewer than two rows."""
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2 or len(x) < 2:
        return float("nan")
    return float(np.sum(np.var(x, axis=0, ddof=1)))


def pose_spread(poses: np.ndarray) -> dict[str, float]:
    p = np.asarray(poses, dtype=np.float64)
    p = p[np.all(np.isfinite(p), axis=1)] if len(p) else p.reshape(0, 7)
    if len(p) < 2:
        return {"translation_trace_m2": float("nan"), "rotation_rms_deg": float("nan")}
    q = p[:, 3:] / np.linalg.norm(p[:, 3:], axis=1, keepdims=True)
    _, v = np.linalg.eigh(q.T @ q)
    ang = quat_angle(q, np.broadcast_to(v[:, -1], q.shape))
    return {"translation_trace_m2": covariance_trace(p[:, :3]),
            "rotation_rms_deg": float(np.degrees(np.sqrt(np.mean(ang ** 2))))}


def coverage_rows(datasets: dict[str, dict[str, np.ndarray]], poses: dict[str, np.ndarray] | None = None
                  ) -> list[dict[str, Any]]:
    """One row per dataset and feature set ("wrist.dinov2", ...): items and covariance trace; with two
    or more datasets, each row after the first also gets its change relative to the first dataset."""
    names = list(datasets)
    rows: list[dict[str, Any]] = []
    keys = sorted({k for d in datasets.values() for k in d})
    for key in keys:
        base = None
        for i, ds in enumerate(names):
            x = datasets[ds].get(key)
            if x is None:
                continue
            tr = covariance_trace(x)
            row = {"dataset": ds, "features": key, "items": int(len(x)), "trace": tr}
            if i == 0:
                base = tr
            elif base is not None and base > 0 and math.isfinite(base):
                row["change_pct"] = 100.0 * (tr / base - 1.0)
            rows.append(row)
    for i, ds in enumerate(names):
        if poses is None or ds not in poses:
            continue
        sp = pose_spread(poses[ds])
        row = {"dataset": ds, "features": "pose.translation", "items": int(len(poses[ds])),
               "trace": sp["translation_trace_m2"], "rotation_rms_deg": sp["rotation_rms_deg"]}
        if i > 0:
            b = next((r for r in rows if r["dataset"] == names[0] and r["features"] == "pose.translation"), None)
            if b is not None and b["trace"] > 0:
                row["change_pct"] = 100.0 * (row["trace"] / b["trace"] - 1.0)
        rows.append(row)
    return rows


def format_table(rows: Sequence[dict[str, Any]]) -> str:
    head = f"{'features':<20} {'dataset':<24} {'items':>7} {'cov. trace':>12} {'change':>8}  extra"
    lines = [head, "-" * len(head)]
    for r in rows:
        ch = f"{r['change_pct']:+.1f}%" if "change_pct" in r else ""
        extra = f"rot. RMS {r['rotation_rms_deg']:.1f} deg" if "rotation_rms_deg" in r else ""
        unit = " m2" if r["features"].startswith("pose") else ""
        lines.append(f"{r['features']:<20} {r['dataset'][:24]:<24} {r['items']:>7} {r['trace']:>12.5g}{unit:3}"
                     f"{ch:>6}  {extra}")
    return "\n".join(lines)


# --- features from episodes ------------------------------------------------------------------------
def dataset_features(episodes: Iterable[Any], engine: GuidanceEngine, rate_hz: float | None = None,
                     chunk: int = 32) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Encode the downsampled frames of ``episodes`` -> ({"view.label": (n, D)}, poses (m, 7))."""
    rate = engine.config.memory_rate_hz if rate_hz is None else rate_hz
    feats: dict[str, list[np.ndarray]] = {}
    poses: list[np.ndarray] = []
    for ep in episodes:
        idx = downsample_indices(np.asarray(ep.t_ns), rate)
        for view in engine.config.views:
            for s in range(0, len(idx), chunk):
                srcs = [_ImageSource(_episode_image(ep, view, int(i))) for i in idx[s:s + chunk]]
                srcs = [x for x in srcs if x.present]
                for enc in engine.encoders:
                    imgs = [im for im in (x.for_encoder(enc) for x in srcs) if im is not None]
                    if imgs:
                        feats.setdefault(f"{view}.{enc.label}", []).append(enc.encode(imgs))
        if len(idx):
            poses.append(np.asarray(ep.wrist_pose, dtype=float)[idx])
    out = {k: np.concatenate(v) for k, v in feats.items()}
    return out, (np.concatenate(poses) if poses else np.zeros((0, 7)))


# --- projections ----------------------------------------------------------------------------------
def pca_2d(x: np.ndarray, mean: np.ndarray | None = None, basis: np.ndarray | None = None
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    x = np.asarray(x, dtype=np.float64)
    if mean is None or basis is None:
        mean = x.mean(axis=0)
        _, _, vt = np.linalg.svd(x - mean, full_matrices=False)
        basis = vt[:2].T
    return (x - mean) @ basis, mean, basis


def tsne_2d(x: np.ndarray, perplexity: float = 30.0, iters: int = 500, seed: int = 0) -> np.ndarray:
    """Exact t-SNE (van der Maaten & Hinton 2008) for up to a few thousand points, numpy only."""
    x = np.asarray(x, dtype=np.float64)
    n = len(x)
    if n < 5:
        return np.zeros((n, 2))
    perplexity = min(perplexity, (n - 1) / 3)
    d2 = np.maximum(np.sum(x * x, 1)[:, None] + np.sum(x * x, 1)[None] - 2 * x @ x.T, 0)
    target = math.log(perplexity)
    p = np.zeros((n, n))
    for i in range(n):  # binary search of each point's Gaussian precision for the wanted perplexity
        lo, hi, beta = 0.0, np.inf, 1.0
        di = np.delete(d2[i], i)
        for _ in range(50):
            w = np.exp(-(di - di.min()) * beta)
            sw = w.sum()
            h = math.log(sw) + beta * float(np.sum((di - di.min()) * w)) / sw
            if abs(h - target) < 1e-5:
                break
            if h > target:
                lo, beta = beta, beta * 2 if hi == np.inf else (beta + hi) / 2
            else:
                hi, beta = beta, (beta + lo) / 2
        p[i, np.arange(n) != i] = w / sw
    p = (p + p.T) / (2 * n)
    p = np.maximum(p, 1e-12)
    rng = np.random.default_rng(seed)
    y = 1e-4 * rng.standard_normal((n, 2))
    vel = np.zeros_like(y)
    gains = np.ones_like(y)
    for it in range(iters):
        exag = 12.0 if it < 100 else 1.0
        s = np.sum(y * y, 1)
        num = 1.0 / (1.0 + s[:, None] + s[None] - 2 * y @ y.T)
        np.fill_diagonal(num, 0.0)
        q = np.maximum(num / num.sum(), 1e-12)
        pq = (exag * p - q) * num
        grad = 4.0 * (np.diag(pq.sum(1)) - pq) @ y
        gains = np.where(np.sign(grad) != np.sign(vel), gains + 0.2, gains * 0.8).clip(0.01)
        vel = (0.5 if it < 250 else 0.8) * vel - 200.0 * gains * grad
        y = y + vel
        y -= y.mean(axis=0)
    return y


def projection(sets: dict[str, np.ndarray], method: str = "pca", max_points: int = 1500,
               seed: int = 0) -> dict[str, np.ndarray]:
    """One shared 2-D projection of several point sets (each subsampled to ``max_points``)."""
    rng = np.random.default_rng(seed)
    picked = {}
    for k, x in sets.items():
        idx = np.sort(rng.choice(len(x), max_points, replace=False)) if len(x) > max_points else np.arange(len(x))
        picked[k] = np.asarray(x)[idx]
    allx = np.concatenate(list(picked.values()))
    if method == "pca":
        y, _, _ = pca_2d(allx)
    elif method == "tsne":
        y = tsne_2d(allx, seed=seed)
    else:
        raise ValueError("projection must be 'pca' or 'tsne'")
    out, s = {}, 0
    for k, x in picked.items():
        out[k] = y[s:s + len(x)]
        s += len(x)
    return out


def plot_projection(datasets: dict[str, dict[str, np.ndarray]], path: str | Path, method: str = "pca",
                    max_points: int = 1500) -> Path:
    """PNG: one panel per feature set, every dataset in its own colour, covariance traces in the legend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = sorted({k for d in datasets.values() for k in d})
    cols = min(2, max(1, len(keys)))
    rows = math.ceil(len(keys) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(5.5 * cols, 4.5 * rows), squeeze=False)
    for ax, key in zip(axes.ravel(), keys, strict=False):
        sets = {ds: d[key] for ds, d in datasets.items() if key in d and len(d[key]) >= 2}
        if not sets:
            ax.set_visible(False)
            continue
        proj = projection(sets, method, max_points)
        for ds, y in proj.items():
            ax.scatter(y[:, 0], y[:, 1], s=6, alpha=0.55,
                       label=f"{ds} (n={len(sets[ds])}, tr={covariance_trace(sets[ds]):.3g})")
        ax.set_title(f"{key} ({method.upper()})")
        ax.legend(fontsize=8, loc="best")
        ax.set_xticks([])
        ax.set_yticks([])
    for ax in axes.ravel()[len(keys):]:
        ax.set_visible(False)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
