"""Simulated-world benchmarks (issue 6): rendering speed, demonstration throughput, and the paper's
coverage claim (guided collection covers more than unguided).

    .venv/bin/python benchmarks/sim.py                 # everything (coverage at 100 episodes each)
    .venv/bin/python benchmarks/sim.py --quick         # fewer frames/episodes (coverage at 30 each)
    .venv/bin/python benchmarks/sim.py --only render --only episodes

Figures, one function each (``FIGURES``), each returning a dict stored under its name in
benchmarks/results/sim.json (figures not run keep their previous entry):

- ``render``: frames rendered per second, one core (BLAS/OpenMP pinned to one thread; per CPU-second
  of this process, which a shared machine does not distort, and per wall-clock second), per camera
  (wrist fisheye, head pinhole, fixed ego pinhole) at 96×96 and 224×224, averaged over the states of a
  real demonstration of each task (the scene changes every frame, as in use).
- ``episodes``: demonstrations generated per CPU-minute (and per wall-clock minute) per task and mode:
  unguided without images,
  unguided with wrist + head images at 96×96, guided with images (4 candidate starts per episode,
  each rendered and scored by a constant scorer: the cost of the search without a novelty model).
- ``collect``: ``egoguide sim collect`` through the recorder, filters and store, episodes per minute per mode,
  and the coverage of the two stored datasets (fewer episodes than ``coverage``, to keep the run short).
- ``coverage``: guided vs unguided datasets of the same size, measured by the guidance issue's
  coverage analysis (feature covariance trace per view with the built-in encoder, wrist-pose spread)
  plus the spread of the start poses. The guided collector scores its candidate starts with the
  real ``GuidanceEngine`` whose memories grow with every accepted episode, as in the live system.
  ``coverage_comparison(task, n, make_scorer)`` takes any scoring function; ``engine_scorer`` is the
  one used here.
"""

from __future__ import annotations

import os

# One core: pin every numerical library to one thread before numpy is imported.
for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

from egoguide.common.geometry import matrix_to_quat  # noqa: E402
from egoguide.sim import TASKS, World  # noqa: E402
from egoguide.sim.demonstrator import (  # noqa: E402
    Collector,
    Episode,
    GuidedStarts,
    ScoreFn,
    ScriptedDemonstrator,
    StartCandidate,
    start_pose_spread,
)

RESULTS = Path(__file__).resolve().parent / "results" / "sim.json"
CAMERAS = ("wrist", "head", "ego")


def _states(task: str, n: int, seed: int = 0) -> list[dict]:
    """n render states spread over one demonstration of the task."""
    w = World(task, seed=seed)
    d = ScriptedDemonstrator()
    d.reset(w, np.random.default_rng(seed))
    states = []
    while not d.finished and w.t < 60:
        T, g = d.act(w, 0.05)
        w.step(T, g, 0.05)
        states.append(w.render_state())
    idx = np.linspace(0, len(states) - 1, n).astype(int)
    return [states[i] for i in idx]


def bench_render(quick: bool = False) -> dict[str, Any]:
    out: dict[str, Any] = {}
    frames = 150 if quick else 600
    for task in ("pick_cube", "sort"):
        states = _states(task, 30)
        w = World(task, seed=0)
        for cam in CAMERAS:
            for size in (96, 224):
                n = frames if size == 96 else frames // 4
                w.render(cam, size)  # builds the renderer (per-pixel rays) once, outside the timing
                t0, c0 = time.perf_counter(), time.process_time()
                for i in range(n):
                    w.apply_render_state(states[i % len(states)])  # a new scene every frame
                    w.render(cam, size)
                dt, dc = time.perf_counter() - t0, time.process_time() - c0
                out.setdefault(f"{cam}@{size}", {})[task] = {"fps_cpu": round(n / dc, 1), "fps_wall": round(n / dt, 1)}
    for v in out.values():
        v["mean_fps_cpu"] = round(float(np.mean([x["fps_cpu"] for x in v.values()])), 1)
        v["mean_fps_wall"] = round(float(np.mean([x["fps_wall"] for k, x in v.items() if k in TASKS])), 1)
    return out


class ConstantScorer:
    def __call__(self, world: World, cand: StartCandidate):
        world.render("wrist", 96)
        world.render("head", 96)
        return (50.0, 50.0, 50.0)


def bench_episodes(quick: bool = False) -> dict[str, Any]:
    out: dict[str, Any] = {}
    n_fast, n_img = (20, 4) if quick else (60, 12)
    for task in TASKS:
        row: dict[str, Any] = {}
        for label, kw, n in (("unguided_no_images", {"images": False}, n_fast),
                             ("unguided_images_96", {"images": True, "image_size": 96}, n_img),
                             ("guided_images_96", {"images": True, "image_size": 96,
                                                   "starts": GuidedStarts(ConstantScorer())}, n_img)):
            mode = "guided" if "starts" in kw else "unguided"
            c = Collector(task, mode, seed=1, **kw)
            t0, c0 = time.perf_counter(), time.process_time()
            eps = list(c.episodes(n))
            dt, dc = time.perf_counter() - t0, time.process_time() - c0
            row[label] = {"episodes_per_min": round(60 * n / dc, 1), "episodes_per_min_wall": round(60 * n / dt, 1),
                          "success": float(np.mean([e.success for e in eps])),
                          "mean_duration_s": round(float(np.mean([e.duration_s for e in eps])), 2),
                          "frames_per_episode": round(float(np.mean([len(e.recorded) for e in eps])), 1)}
        out[task] = row
    return out


# --- coverage ------------------------------------------------------------------------------------------

def episode_data(ep: Episode, ident: str):
    """A simulated episode as the guidance engine's ``EpisodeData`` (recorded frames only)."""
    from egoguide.workstation.guidance.engine import EpisodeData

    rec = ep.recorded
    poses = np.array([np.r_[s.wrist_pose[:3, 3], matrix_to_quat(s.wrist_pose[:3, :3])] for s in rec])
    return EpisodeData(id=ident, task=ep.task, t_ns=np.array([int(round(s.t * 1e9)) for s in rec], np.int64),
                       wrist_pose=poses, images={"wrist": [s.wrist_image for s in rec],
                                                  "head": [s.head_image for s in rec]})


class engine_scorer:  # noqa: N801 - used like a factory function
    """Scores candidate starts with a ``GuidanceEngine`` (built-in encoder, memories in RAM) and adds
    every finished episode to its memories, as the live system does after the static filter."""

    def __init__(self, image_size: int = 96) -> None:
        from egoguide.workstation.guidance.config import GuidanceConfig
        from egoguide.workstation.guidance.engine import GuidanceEngine

        self.engine = GuidanceEngine(GuidanceConfig(persist=False))
        self.size = image_size
        self.n = 0

    def __call__(self, world: World, cand: StartCandidate):
        T = world.tool
        s = self.engine.score(world.task.name, images={"wrist": world.render("wrist", self.size),
                                                       "head": world.render("head", self.size)},
                              wrist_pose=np.r_[T[:3, 3], matrix_to_quat(T[:3, :3])])
        return (s.wrist, s.head, s.pose)

    def add(self, ep: Episode) -> None:
        self.engine.add_episode(episode_data(ep, f"g{self.n}"), save=False)
        self.n += 1


def coverage_comparison(task: str, n: int, make_scorer: Callable[[], Any], image_size: int = 96, seed: int = 0,
                        partial: float = 0.0) -> dict[str, Any]:
    """Collect ``n`` unguided and ``n`` guided episodes of ``task`` (same seed, same demonstrator), the
    guided ones choosing their starts by ``make_scorer()`` — a ``ScoreFn`` (world, candidate) ->
    (wrist, head, pose) novelty; if it has ``add(episode)``, it is told about each episode after it is
    recorded — and compare their coverage with the guidance issue's analysis."""
    from egoguide.workstation.guidance.config import GuidanceConfig
    from egoguide.workstation.guidance.coverage import coverage_rows, dataset_features, format_table
    from egoguide.workstation.guidance.engine import GuidanceEngine

    scorer: ScoreFn = make_scorer()
    sets: dict[str, list[Episode]] = {}
    timing: dict[str, float] = {}
    for mode in ("unguided", "guided"):
        c = Collector(task, mode, seed=seed, images=True, image_size=image_size, partial=partial,
                      score_fn=scorer if mode == "guided" else None)
        t0 = time.perf_counter()
        eps = []
        for i in range(n):
            ep = c.run_episode(i)
            eps.append(ep)
            if mode == "guided" and hasattr(scorer, "add"):
                scorer.add(ep)  # type: ignore[attr-defined]
        timing[mode] = time.perf_counter() - t0
        sets[mode] = eps
    # One fresh engine (same encoder) measures both datasets in the same feature space.
    meter = GuidanceEngine(GuidanceConfig(persist=False))
    feats, poses = {}, {}
    for mode, eps in sets.items():
        feats[mode], poses[mode] = dataset_features([episode_data(e, f"{mode}{i}") for i, e in enumerate(eps)],
                                                    meter)
    rows = coverage_rows(feats, poses)
    starts = {m: start_pose_spread(e) for m, e in sets.items()}
    return {
        "task": task, "episodes_each": n, "image_size": image_size,
        "rows": rows, "table": format_table(rows),
        "start_pose_spread": starts,
        "start_position_rms_ratio": starts["guided"]["position_rms_m"] / max(starts["unguided"]["position_rms_m"], 1e-12),
        "success": {m: float(np.mean([e.success for e in eps])) for m, eps in sets.items()},
        "frames": {m: int(sum(len(e.recorded) for e in eps)) for m, eps in sets.items()},
        "collect_s": {m: round(v, 1) for m, v in timing.items()},
    }


def bench_coverage(quick: bool = False) -> dict[str, Any]:
    try:
        import egoguide.workstation.guidance.engine  # noqa: F401
    except ImportError as e:
        return {"skipped": f"the guidance engine is not importable here: {e}"}
    n = 30 if quick else 100
    return {task: coverage_comparison(task, n, engine_scorer) for task in ("pick_cube", "sort")}


def bench_collect(quick: bool = False) -> dict[str, Any]:
    """``egoguide sim collect`` end to end (simulator -> EdgeFrames with JPEGs -> recorder -> store ->
    filters; guided: every candidate start scored by the guidance engine, memories grown from the
    accepted episodes): episodes per minute in each mode, then the coverage of the two stored datasets
    (``egoguide.sim.collect.dataset_coverage``: one fresh engine measures both)."""
    import logging
    import tempfile

    from egoguide.sim.collect import CollectConfig, collect, dataset_coverage

    logging.getLogger("egoguide.workstation").setLevel(logging.WARNING)
    n = 8 if quick else 30
    out: dict[str, Any] = {"task": "pick_cube", "episodes_each": n, "image_size": 96}
    with tempfile.TemporaryDirectory(prefix="bench-sim-collect-") as tmp:
        stores = {}
        for mode in ("unguided", "guided"):
            root = Path(tmp) / mode
            t0, c0 = time.perf_counter(), time.process_time()
            r = collect(CollectConfig(task="pick_cube", mode=mode, episodes=n, out=str(root), seed=1, session=mode))
            dt, dc = time.perf_counter() - t0, time.process_time() - c0
            out[mode] = {"episodes_per_min": round(60 * n / dc, 1), "episodes_per_min_wall": round(60 * n / dt, 1),
                         "accepted": r.accepted, "frames": r.frames,
                         "success": float(np.mean([e.success for e in r.episodes]))}
            stores[mode] = root
        cov = dataset_coverage(stores)
    out["coverage_rows"] = cov["rows"]
    out["start_pose"] = cov["start_pose"]
    out["coverage_table"] = cov["table"]
    return out


FIGURES: dict[str, Callable[[bool], dict[str, Any]]] = {
    "render": bench_render, "episodes": bench_episodes, "coverage": bench_coverage, "collect": bench_collect,
}


def print_tables(res: dict[str, Any]) -> None:
    if "render" in res:
        r = res["render"]
        print("\nFrames rendered per second on one core (per CPU-second; wall-clock in brackets),"
              " mean over pick_cube and sort scenes, a new scene every frame")
        print(f"{'camera':<8} {'96×96':>16} {'224×224':>16}")
        for cam in CAMERAS:
            a, b = r[f"{cam}@96"], r[f"{cam}@224"]
            print(f"{cam:<8} {a['mean_fps_cpu']:>7.0f} ({a['mean_fps_wall']:>5.0f}) "
                  f"{b['mean_fps_cpu']:>8.0f} ({b['mean_fps_wall']:>5.0f})")
    if "episodes" in res:
        print("\nDemonstrations generated per minute on one core (per CPU-minute)")
        print(f"{'task':<10} {'unguided, no images':>20} {'unguided, 96² images':>21} {'guided, 96² images':>19}"
              f" {'success':>8} {'s/episode':>10}")
        for task, row in res["episodes"].items():
            print(f"{task:<10} {row['unguided_no_images']['episodes_per_min']:>20.0f} "
                  f"{row['unguided_images_96']['episodes_per_min']:>21.0f} "
                  f"{row['guided_images_96']['episodes_per_min']:>19.0f} "
                  f"{row['unguided_no_images']['success']:>8.2f} {row['unguided_no_images']['mean_duration_s']:>10.2f}")
    if "coverage" in res and "skipped" not in res["coverage"]:
        for task, c in res["coverage"].items():
            sp = c["start_pose_spread"]
            print(f"\nCoverage, {task}: {c['episodes_each']} guided vs {c['episodes_each']} unguided episodes "
                  f"({c['frames']['unguided']} / {c['frames']['guided']} frames)")
            print(c["table"])
            print(f"start-pose spread (position RMS): unguided {sp['unguided']['position_rms_m'] * 100:.1f} cm, "
                  f"guided {sp['guided']['position_rms_m'] * 100:.1f} cm (×{c['start_position_rms_ratio']:.2f}); "
                  f"success {c['success']['unguided']:.2f} / {c['success']['guided']:.2f}")
    if "collect" in res:
        c = res["collect"]
        print(f"\negoguide sim collect ({c['task']}, {c['episodes_each']} episodes per mode, 96² images, through "
              "recorder, filters and store): episodes per CPU-minute (per wall-minute)")
        for mode in ("unguided", "guided"):
            m = c[mode]
            print(f"{mode:<10} {m['episodes_per_min']:>6.0f} ({m['episodes_per_min_wall']:>4.0f})  accepted "
                  f"{m['accepted']}/{c['episodes_each']}, {m['frames']} frames, success {m['success']:.2f}")
        print(c["coverage_table"])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--only", action="append", choices=list(FIGURES))
    ap.add_argument("--out", default=str(RESULTS))
    a = ap.parse_args(argv)
    path = Path(a.out)
    res: dict[str, Any] = json.loads(path.read_text()) if path.exists() else {}
    for name in a.only or list(FIGURES):
        t0 = time.perf_counter()
        res[name] = FIGURES[name](a.quick)
        print(f"[{name}: {time.perf_counter() - t0:.0f} s]", flush=True)
    res["machine"] = {"python": platform.python_version(), "cpu": platform.processor() or platform.machine(),
                      "cores_used": 1, "quick": a.quick, "when": time.strftime("%Y-%m-%d %H:%M:%S")}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(res, indent=1, default=float))
    print_tables(res)
    print(f"\nwrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
