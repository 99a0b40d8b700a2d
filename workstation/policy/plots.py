"""Loss-curve PNG (matplotlib, Agg backend: no display needed)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any


def loss_curves(history: list[dict[str, Any]], path: Path, kind: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def series(key: str) -> tuple[list[float], list[float]]:
        xs, ys = [], []
        for r in history:
            v = r.get(key)
            if v is not None and not (isinstance(v, float) and math.isnan(v)) and v != "":
                xs.append(float(r["step"]))
                ys.append(float(v))
        return xs, ys

    extra = kind == "gerp"
    fig, axes = plt.subplots(1, 2 if extra else 1, figsize=(11 if extra else 6, 4), squeeze=False)
    ax = axes[0][0]
    for key, label in (("loss", "train loss"), ("fm_loss", "flow-matching loss"), ("act_loss", "composed loss"),
                       ("val_loss", "val loss"), ("val_action_mse", "val sampled-chunk MSE")):
        xs, ys = series(key)
        if xs and any(y > 0 for y in ys):
            ax.plot(xs, ys, label=label, marker="o" if key.startswith("val") else None, ms=3)
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_title(f"{kind}: losses (normalised action units)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    if extra:
        ax2 = axes[0][1]
        for key, label in (("lambda_act", "λ_act"), ("alpha", "α (train)"), ("val_alpha", "α (val)")):
            xs, ys = series(key)
            if xs:
                ax2.plot(xs, ys, label=label)
        ax2.set_ylim(-0.05, 1.05)
        ax2.set_xlabel("step")
        ax2.set_title("curriculum and gate")
        ax2.grid(alpha=0.3)
        ax2.legend(fontsize=8)
    fig.tight_layout()
    path = Path(path)
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    tmp.replace(path)
    return path
