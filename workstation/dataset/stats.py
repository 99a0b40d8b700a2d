"""``egoguide dataset stats``: the paper's dataset table (appendix, Tab. data_stats) and the
episode-length distribution.

Per group (task × guided by default; or session, scene, rig, partial): accepted episodes, their
frames, frames per episode, duration per episode, rejected episodes and distinct scenes — plus
partial demonstrations and episodes still waiting for a decision.

Fragments (``EpisodeRow.fragment``: the recorder did not see the episode start) are not
demonstrations: they are counted in their own column and left out of the accepted episodes, their
frames and the lengths.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from egoguide.workstation.store import EpisodeRow

GROUP_KEYS = ("task", "guided", "session", "scene", "rig", "partial", "operator")


@dataclass
class GroupStats:
    key: dict[str, Any]
    episodes: int = 0  # accepted
    frames: int = 0  # of accepted episodes
    frames_per_episode: float = 0.0
    duration_per_episode_s: float = 0.0
    rejected: int = 0
    pending: int = 0
    scenes: int = 0
    partial: int = 0  # accepted partial demonstrations
    interrupted: int = 0
    recovered: int = 0
    fragments: int = 0  # accepted or pending fragments, not counted as episodes
    lengths: list[int] = field(default_factory=list)  # frames of each accepted episode


def compute(rows: Sequence[EpisodeRow], by: Sequence[str] = ("task", "guided")) -> list[GroupStats]:
    bad = [b for b in by if b not in GROUP_KEYS]
    if bad:
        raise ValueError(f"cannot group by {bad}; choose from {', '.join(GROUP_KEYS)}")
    groups: dict[tuple[Any, ...], list[EpisodeRow]] = {}
    for r in rows:
        if r.status == "recording":
            continue
        groups.setdefault(tuple(getattr(r, b) for b in by), []).append(r)
    out = []
    for key in sorted(groups, key=lambda k: tuple(str(x) for x in k)):
        rs = groups[key]
        acc = [r for r in rs if r.status == "accepted" and not r.fragment]
        g = GroupStats(dict(zip(by, key, strict=True)))
        g.episodes = len(acc)
        g.frames = sum(r.frames for r in acc)
        g.frames_per_episode = g.frames / len(acc) if acc else 0.0
        g.duration_per_episode_s = sum(r.duration_s for r in acc) / len(acc) if acc else 0.0
        g.rejected = sum(1 for r in rs if r.status == "rejected")
        g.pending = sum(1 for r in rs if r.status == "pending")
        g.scenes = len({r.scene for r in acc if r.scene})
        g.partial = sum(1 for r in acc if r.partial)
        g.interrupted = sum(1 for r in rs if r.interrupted)
        g.recovered = sum(1 for r in rs if r.recovered)
        g.fragments = sum(1 for r in rs if r.fragment and r.status != "rejected")
        g.lengths = [r.frames for r in acc]
        out.append(g)
    return out


def _fmt_key(v: Any, k: str) -> str:
    if k in ("guided", "partial"):
        return "yes" if v else "no"
    return str(v) if v != "" else "-"


def table(groups: Sequence[GroupStats], by: Sequence[str]) -> str:
    """A plain-text table in the layout of the paper's appendix."""
    head = [*(b.capitalize() if b != "guided" else "EgoGuide" for b in by), "# Episodes", "# Frames",
            "Frames/Ep", "Duration/Ep (s)", "Rejected", "Scenes", "Partial", "Pending"]
    frag = any(g.fragments for g in groups)  # the column shows only when there is one
    if frag:
        head.append("Fragments")
    body = []
    for g in groups:
        body.append([*(_fmt_key(g.key[b], b) for b in by), f"{g.episodes:,}", f"{g.frames:,}",
                     f"{g.frames_per_episode:.2f}", f"{g.duration_per_episode_s:.2f}",
                     str(g.rejected) if g.rejected else "--", str(g.scenes), str(g.partial), str(g.pending),
                     *([str(g.fragments)] if frag else [])])
    if len(groups) > 1:
        tot = GroupStats({})
        for g in groups:
            tot.episodes += g.episodes
            tot.frames += g.frames
            tot.rejected += g.rejected
            tot.partial += g.partial
            tot.pending += g.pending
            tot.fragments += g.fragments
        dur = sum(g.duration_per_episode_s * g.episodes for g in groups)
        body.append(["total", *[""] * (len(by) - 1), f"{tot.episodes:,}", f"{tot.frames:,}",
                     f"{tot.frames / tot.episodes:.2f}" if tot.episodes else "0.00",
                     f"{dur / tot.episodes:.2f}" if tot.episodes else "0.00", str(tot.rejected) or "--", "",
                     str(tot.partial), str(tot.pending), *([str(tot.fragments)] if frag else [])])
    widths = [max(len(r[i]) for r in [head, *body]) for i in range(len(head))]
    nkey = len(by)

    def line(cells: list[str]) -> str:
        return "  ".join(c.ljust(w) if i < nkey else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths,
                                                                                                   strict=True)))

    rule = "-" * len(line(head))
    rows = [line(head), rule, *(line(b) for b in body[:len(groups)])]
    if len(groups) > 1:
        rows += [rule, line(body[-1])]
    return "\n".join(rows)


def to_json(groups: Sequence[GroupStats]) -> str:
    return json.dumps([asdict(g) for g in groups], indent=2, default=str)


def length_plot(groups: Sequence[GroupStats], path: str | Path, by: Sequence[str], bins: int = 20) -> Path:
    """Histogram of frames per accepted episode, one panel per task, one series per other key."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    tasks = sorted({g.key.get("task", "") for g in groups}) if "task" in by else [""]
    fig, axes = plt.subplots(1, len(tasks), figsize=(5 * len(tasks), 3.6), squeeze=False)
    allv = [v for g in groups for v in g.lengths]
    edges = None
    if allv:
        import numpy as np

        lo, hi = min(allv), max(allv)
        edges = np.linspace(lo, hi + 1, bins + 1) if hi > lo else np.array([lo - 0.5, lo + 0.5])
    for ax, task in zip(axes[0], tasks, strict=True):
        for g in groups:
            if "task" in by and g.key.get("task", "") != task:
                continue
            label = ", ".join(f"{k}={_fmt_key(v, k)}" for k, v in g.key.items() if k != "task") or "all"
            if g.lengths:
                ax.hist(g.lengths, bins=edges if edges is not None else bins, alpha=0.55,
                        label=f"{label} (n={len(g.lengths)})")
        ax.set_title(task or "all tasks")
        ax.set_xlabel("frames per episode")
        ax.set_ylabel("episodes")
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
    fig.suptitle("Episode-length distribution (accepted episodes)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


