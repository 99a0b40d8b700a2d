"""The paper's two result tables, reproduced in simulation (issue 8).

    .venv/bin/python benchmarks/paper_tables.py --profile quick      # this machine (CPU), <= ~1 h
    .venv/bin/python benchmarks/paper_tables.py --profile full       # a GPU, many hours

(a) Data scaling (paper Tab. "data diversity scaling"): the same Wrist-Only policy trained on unguided
    vs EgoGuide-guided collections of increasing size, each evaluated with ``egoguide eval``.
    Collections grow by appending sessions to one store per (task, mode), as a user collects; the
    guided collector's memory grows with its own dataset (``egoguide sim collect``).
(b) Egocentric policies (paper Tab. "gerp_main"): Wrist-Only vs Wrist+Ego-Direct vs GERP on the
    occluded task (the occluder hides the target from the wrist camera half of the time), trained on
    one guided collection; plus the gate value α over a GERP rollout (the appendix figure), with the
    occlusion phases shaded.

Every evaluation uses the same layouts for every method (``--seed``). Collection (``cli.collect``),
training (``workstation.policy.train``) and evaluation (``sim.eval``) are the project's
own code paths; nothing here is specific to the benchmark except the schedule.

Results go to benchmarks/results/paper_tables.json (+ .md, + paper_tables_alpha.png) after every
finished cell, so an interrupted run leaves what it has; rerunning with the same ``--work`` folder
skips the collections, trainings and evaluations already done.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import sys
import time
import traceback
from pathlib import Path
from typing import Any

RESULTS = Path(__file__).resolve().parent / "results"
log = logging.getLogger("paper_tables")

PROFILES: dict[str, dict[str, Any]] = {
    # About an hour on a 2-core CPU shared with other work: one scaling task with two sizes, small
    # images, a small network, 1500 training steps, 10 trials per policy with a 20 s limit (the
    # scripted oracle needs ~7 s). One torch thread and no loader workers: on a loaded 2-core machine
    # more threads made training 20x and inference 15x slower (OpenMP threads waiting on each other).
    # Enough to run every stage end to end; far too little training for the policies to succeed
    # often: read the numbers as a check of the pipeline, not of the method.
    "quick": {
        "scaling_tasks": ["pick_cube"], "sizes": [10, 30], "ego_task": "occluded", "ego_size": 30,
        "trials": 10, "time_limit_s": 20.0, "image_size": 64, "steps": 1500, "gerp_steps": 1500,
        "batch_size": 32, "channels": (16, 32, 64), "hidden": 128, "blocks": 2, "workers": 0,
        "composed": "one_step", "control_hz": 25.0, "threads": 1, "val_batches": 2,
    },
    # The paper's scale (sizes 100..400, 20 trials, 30K steps) for a GPU machine.
    "full": {
        "scaling_tasks": ["pick_cube", "sort"], "sizes": [100, 200, 300, 400], "ego_task": "occluded",
        "ego_size": 200, "trials": 20, "time_limit_s": 0.0, "image_size": 96, "steps": 30000,
        "gerp_steps": 30000, "batch_size": 128, "channels": (32, 64, 128), "hidden": 256, "blocks": 3,
        "workers": 4, "composed": "sample", "control_hz": 50.0, "threads": 0, "val_batches": 8,
    },
}
METHODS = (("base", "Wrist Only"), ("direct", "Wrist+Ego Direct"), ("gerp", "GERP"))
REEVAL = False  # --reeval: evaluate the trained policies again (collections and trainings are kept)


class Tables:
    """The results document, written after every change."""

    def __init__(self, out: Path, profile: str, params: dict[str, Any], work: Path) -> None:
        self.out = out
        self.path_json = out / "paper_tables.json"
        self.path_md = out / "paper_tables.md"
        self.path_png = out / "paper_tables_alpha.png"
        self.doc: dict[str, Any] = {
            "benchmark": "paper_tables", "profile": profile, "params": params, "work": str(work),
            "host": platform.node(), "cpu_count": os.cpu_count(), "python": platform.python_version(),
            "started": time.strftime("%Y-%m-%dT%H:%M:%S"), "status": "running",
            "collections": {}, "trainings": {}, "scaling": {}, "ego": {}, "alpha_png": "", "errors": [],
            "timings_s": {},
        }
        self.t0 = time.perf_counter()

    def save(self) -> None:
        self.doc["elapsed_s"] = round(time.perf_counter() - self.t0, 1)
        self.out.mkdir(parents=True, exist_ok=True)
        tmp = self.path_json.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(self.doc, indent=1, default=str))
        os.replace(tmp, self.path_json)
        self.path_md.write_text(markdown(self.doc))


def cell(r: dict[str, Any] | None) -> str:
    if not r:
        return "…"
    return f"{100 * r['success_rate']:.0f}% / {100 * r['progress_score']:.1f}%"


def markdown(doc: dict[str, Any]) -> str:
    p = doc["params"]
    lines = [f"# Paper tables in simulation — profile `{doc['profile']}` ({doc['status']})", "",
             f"Host {doc['host']} ({doc['cpu_count']} CPUs), started {doc['started']}, "
             f"elapsed {doc.get('elapsed_s', 0) / 60:.1f} min. Each cell: success rate / task progress score "
             f"(SR / TPS) over {p['trials']} trials with the same layouts for every method (seed {p['seed']}); "
             f"training {p['steps']} steps, batch {p['batch_size']}, {p['image_size']} px images.", ""]
    lines += ["## (a) Data scaling: the same Wrist-Only policy on unguided vs guided collections", ""]
    sizes = p["sizes"]
    lines.append("| Task | EgoGuide | " + " | ".join(f"{n} Demos" for n in sizes) + " |")
    lines.append("|---|---|" + "---|" * len(sizes))
    for task in p["scaling_tasks"]:
        for mode, mark in (("unguided", "✗"), ("guided", "✓")):
            row = doc["scaling"].get(task, {}).get(mode, {})
            lines.append(f"| {task} | {mark} | " + " | ".join(cell(row.get(str(n))) for n in sizes) + " |")
    lines += ["", "Validation (held-out episodes) sampled-chunk MSE of each trained policy, normalised units:", ""]
    lines.append("| Task | EgoGuide | " + " | ".join(f"{n} Demos" for n in sizes) + " |")
    lines.append("|---|---|" + "---|" * len(sizes))
    for task in p["scaling_tasks"]:
        for mode, mark in (("unguided", "✗"), ("guided", "✓")):
            tr = [doc["trainings"].get(f"scaling-{task}-{mode}-{n}", {}) for n in sizes]
            lines.append(f"| {task} | {mark} | " + " | ".join(
                f"{t['val_action_mse']:.3f}" if isinstance(t.get("val_action_mse"), float) else "…" for t in tr) + " |")
    if any(isinstance(v, dict) and v.get("mean_closest_m") is not None
           for m in doc["scaling"].values() for by in m.values() for v in by.values()):
        lines += ["", "Closest approach of the tool point to the cube, mean over trials (cm; not in the paper):", ""]
        lines.append("| Task | EgoGuide | " + " | ".join(f"{n} Demos" for n in sizes) + " |")
        lines.append("|---|---|" + "---|" * len(sizes))
        for task in p["scaling_tasks"]:
            for mode, mark in (("unguided", "✗"), ("guided", "✓")):
                row = doc["scaling"].get(task, {}).get(mode, {})
                vals = [row.get(str(n), {}).get("mean_closest_m") for n in sizes]
                lines.append(f"| {task} | {mark} | " + " | ".join("…" if v is None else f"{100 * v:.1f}" for v in vals)
                             + " |")
    lines += ["", f"## (b) Egocentric policies on `{p['ego_task']}` ({p['ego_size']} guided demos)", ""]
    lines.append("| Task | #Demos | " + " | ".join(name for _, name in METHODS) + " |")
    lines.append("|---|---|" + "---|" * len(METHODS))
    lines.append(f"| {p['ego_task']} | {p['ego_size']} | "
                 + " | ".join(cell(doc["ego"].get(k)) for k, _ in METHODS) + " |")
    if any((doc["ego"].get(k) or {}).get("mean_closest_m") is not None for k, _ in METHODS):
        lines.append("| closest approach, cm | | " + " | ".join(
            "…" if (doc["ego"].get(k) or {}).get("mean_closest_m") is None
            else f"{100 * doc['ego'][k]['mean_closest_m']:.1f}" for k, _ in METHODS) + " |")
    tr = [doc["trainings"].get(f"ego-{p['ego_task']}-{k}", {}) for k, _ in METHODS]
    lines.append("| val. chunk MSE | | " + " | ".join(
        f"{t['val_action_mse']:.3f}" if isinstance(t.get("val_action_mse"), float) else "…" for t in tr) + " |")
    gt = doc["trainings"].get(f"ego-{p['ego_task']}-gerp", {})
    if isinstance(gt.get("val_alpha"), float):
        lines += ["", f"GERP on held-out episodes: base-branch MSE {gt.get('val_base_mse', float('nan')):.3f}, "
                  f"egocentric-branch MSE {gt.get('val_residual_mse', float('nan')):.3f}, fused "
                  f"{gt.get('val_action_mse', float('nan')):.3f}, mean gate {gt['val_alpha']:.3f}."]
    g = doc["ego"].get("gerp")
    if g and g.get("alpha_mean") is not None:
        lines += ["", f"GERP's mean gate value over its rollouts: α = {g['alpha_mean']:.3f}"
                  + (f"; while occluded {g['alpha_occluded']:.3f}, while not {g['alpha_clear']:.3f}"
                     if g.get("alpha_occluded") is not None else "") + "."]
    if doc.get("alpha_png"):
        lines += ["", f"![gate value over a GERP rollout]({Path(doc['alpha_png']).name})"]
    if doc.get("collections"):
        lines += ["", "## Collections", "", "| store | episodes | accepted | s |", "|---|---|---|---|"]
        for k, c in doc["collections"].items():
            lines.append(f"| {k} | {c.get('episodes')} | {c.get('accepted')} | {c.get('seconds', 0):.0f} |")
    if doc.get("errors"):
        lines += ["", "## Errors", ""] + [f"- {e}" for e in doc["errors"]]
    return "\n".join(lines) + "\n"


# --- stages ----------------------------------------------------------------------------------------
def collect_to(tables: Tables, work: Path, task: str, mode: str, n: int, p: dict[str, Any]) -> Path:
    """Grow the (task, mode) store to ``n`` episodes (appending a session)."""
    from egoguide.sim.collect import CollectConfig, collect
    from egoguide.workstation.store import Store

    out = work / "data" / f"{task}-{mode}"
    have = 0
    if (out / "catalog.sqlite").exists():
        s = Store(out, readonly=True)
        try:
            have = len(s.catalog.episodes(task=task))
        finally:
            s.close()
    key = f"{task}-{mode}"
    rec = tables.doc["collections"].setdefault(key, {"episodes": have, "accepted": 0, "seconds": 0.0})
    if have < n:
        t = time.perf_counter()
        log.info("collect %s %s: %d -> %d episodes", task, mode, have, n)
        collect(CollectConfig(task=task, mode=mode, episodes=n - have, out=str(out), seed=p["seed"],
                                  image_size=(p["image_size"], p["image_size"]),
                                  session=f"{mode}-{have:04d}"))
        rec["seconds"] = rec.get("seconds", 0.0) + time.perf_counter() - t
    s = Store(out, readonly=True)
    try:
        rows = s.catalog.episodes(task=task)
        rec["episodes"] = len(rows)
        rec["accepted"] = sum(1 for r in rows if r.accepted)
    finally:
        s.close()
    tables.save()
    return out


def policy_config(kind: str, p: dict[str, Any], steps: int) -> Any:
    from egoguide.workstation.policy.config import PolicyConfig

    cfg = PolicyConfig(kind=kind)
    d, m, t = cfg.data, cfg.model, cfg.train
    d.image_size = p["image_size"]
    d.num_workers = p["workers"]
    m.conv_channels = tuple(p["channels"])
    m.hidden, m.blocks = p["hidden"], p["blocks"]
    m.composed_estimate = p["composed"]
    t.steps = steps
    t.batch_size = p["batch_size"]
    t.seed = p["seed"]
    t.val_every = steps  # validate once, at the end (it samples chunks: costly on a CPU)
    t.save_every = steps
    t.val_batches = p["val_batches"]
    t.log_every = max(1, min(50, steps // 10))
    return cfg


def train_run(tables: Tables, key: str, kind: str, data: Path, run: Path, p: dict[str, Any], steps: int,
              base: Path | None = None) -> Path:
    from egoguide.workstation.policy.train import Trainer

    if (run / "final" / "config.json").exists():
        log.info("train %s: done before (%s)", key, run)
        return run
    if run.exists():  # an interrupted training: start it again from scratch (checkpoints are per run)
        import shutil

        shutil.rmtree(run)
    t = time.perf_counter()
    log.info("train %s (%s, %d steps) on %s", key, kind, steps, data)
    tr = Trainer(kind, str(data), run, policy_config(kind, p, steps), base=str(base) if base else None,
                 progress=False)
    res = tr.fit()
    tables.doc["trainings"][key] = {k: v for k, v in res.items() if isinstance(v, int | float | str)} | {
        "kind": kind, "seconds": round(time.perf_counter() - t, 1), "episodes": len(tr.split["train"]),
        "val_episodes": len(tr.split["val"])}
    tables.save()
    return run


def evaluate_run(run: Path, task: str, p: dict[str, Any], method: str, trace: bool = False) -> Any:
    from egoguide.sim.eval import EvalConfig, evaluate
    from egoguide.workstation.control.runner import load_policy_spec, policy_info

    cfg = EvalConfig(task=task, trials=p["trials"], seed=p["seed"], time_limit_s=p["time_limit_s"],
                     camera_size=p["image_size"], control_hz=p["control_hz"], store=p.get("rollout_store", ""))
    policy, _ = load_policy_spec(str(run), "cpu", p["seed"])
    return evaluate(policy, cfg, method, trace=trace, policy_meta=policy_info(policy, str(run)),
                    progress=lambda t: log.info("  %s trial %d: %s (progress %.2f, %.1f s wall)", method, t.index,
                                                t.termination, t.progress, t.wall_s))


def summary_of(r: Any) -> dict[str, Any]:
    d = r.summary()
    d["per_trial"] = [{"seed": t.seed, "success": t.success, "progress": t.progress, "termination": t.termination,
                       "duration_s": t.duration_s, "alpha_mean": t.alpha_mean, "episode_id": t.episode_id,
                       "clipped_commands": t.clipped_commands} for t in r.trials]
    d["layouts"] = [t.layout for t in r.trials]
    return d


def alpha_figure(trace: dict[str, list[Any]], path: Path, title: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    t = np.asarray(trace["t"], dtype=float)
    a = np.array([np.nan if x is None else float(x) for x in trace["alpha"]])
    occ = np.asarray(trace["occluding"], dtype=bool)
    stage = np.asarray(trace["stage"], dtype=float)
    fig, ax = plt.subplots(figsize=(8, 3.2))
    for i in range(len(t)):  # shade the occlusion phases
        if occ[i]:
            ax.axvspan(t[i], t[i] + (t[1] - t[0] if len(t) > 1 else 0.1), color="0.85", lw=0)
    ax.plot(t, a, color="tab:red", lw=1.6, label="gate α")
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("α")
    ax2 = ax.twinx()
    ax2.step(t, stage, where="post", color="tab:blue", lw=1.0, alpha=0.7, label="subgoals done")
    ax2.set_ylabel("subgoals done")
    ax2.set_ylim(-0.1, max(2.1, stage.max() + 0.1) if len(stage) else 2.1)
    ax.set_title(title)
    from matplotlib.patches import Patch

    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    fig.legend(h1 + h2 + [Patch(color="0.85")], l1 + l2 + ["target occluded in the wrist view"],
               loc="lower center", ncol=3, fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.08, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def alpha_by_occlusion(traces: list[dict[str, list[Any]]]) -> tuple[float | None, float | None]:
    occ, clear = [], []
    for tr in traces:
        for a, o in zip(tr["alpha"], tr["occluding"], strict=True):
            if a is None:
                continue
            (occ if o else clear).append(float(a))
    import numpy as np

    return (float(np.mean(occ)) if occ else None, float(np.mean(clear)) if clear else None)


def guarded(tables: Tables, what: str, fn: Any, *a: Any, **k: Any) -> Any:
    t = time.perf_counter()
    try:
        return fn(*a, **k)
    except Exception as e:  # one failing stage must not lose the others' results
        log.error("%s failed: %s", what, e)
        tables.doc["errors"].append(f"{what}: {type(e).__name__}: {e}")
        traceback.print_exc()
        tables.save()
        return None
    finally:
        tables.doc["timings_s"][what] = round(time.perf_counter() - t, 1)


def scaling_cell(tables: Tables, work: Path, task: str, mode: str, n: int, p: dict[str, Any]) -> None:
    done = tables.doc["scaling"].get(task, {}).get(mode, {}).get(str(n))
    if done and not REEVAL:
        return
    data = collect_to(tables, work, task, mode, n, p)
    key = f"scaling-{task}-{mode}-{n}"
    run = train_run(tables, key, "base", data, work / "runs" / key, p, p["steps"])
    r = evaluate_run(run, task, p, f"{mode}-{n}")
    tables.doc["scaling"].setdefault(task, {}).setdefault(mode, {})[str(n)] = summary_of(r)
    tables.save()


def ego_table(tables: Tables, work: Path, p: dict[str, Any]) -> None:
    task, n = p["ego_task"], p["ego_size"]
    data = collect_to(tables, work, task, "guided", n, p)
    runs: dict[str, Path] = {}
    base = runs["base"] = train_run(tables, f"ego-{task}-base", "base", data, work / "runs" / f"ego-{task}-base", p,
                                    p["steps"])
    runs["direct"] = train_run(tables, f"ego-{task}-direct", "direct", data, work / "runs" / f"ego-{task}-direct", p,
                               p["steps"])
    runs["gerp"] = train_run(tables, f"ego-{task}-gerp", "gerp", data, work / "runs" / f"ego-{task}-gerp", p,
                             p["gerp_steps"], base=base)
    results = {}
    for kind, name in METHODS:
        if tables.doc["ego"].get(kind) and not REEVAL:
            continue
        pp = dict(p, rollout_store=str(work / "rollouts")) if kind == "gerp" else p
        r = evaluate_run(runs[kind], task, pp, name, trace=kind == "gerp")
        results[kind] = r
        d = summary_of(r)
        if kind == "gerp":
            d["alpha_occluded"], d["alpha_clear"] = alpha_by_occlusion(r.traces)
            if r.traces:
                # The appendix figure: α over the rollout with the most ticks that have α (the longest).
                k = max(range(len(r.traces)), key=lambda i: len(r.traces[i]["t"]))
                tr = r.trials[k]
                alpha_figure(r.traces[k], tables.path_png,
                             f"GERP gate on {task}, trial {tr.index} ({tr.termination}, TPS {100 * tr.progress:.0f}%)")
                tables.doc["alpha_png"] = str(tables.path_png)
                d["alpha_trace"] = {"trial": tr.index, **r.traces[k]}
        tables.doc["ego"][kind] = d
        tables.save()
    from egoguide.sim.eval import same_layouts

    if len(results) == len(METHODS):
        tables.doc["ego"]["same_layouts"] = same_layouts(list(results.values()))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--profile", choices=sorted(PROFILES), default="quick")
    ap.add_argument("--work", help="datasets, runs and rollouts (default /tmp/egoguide-paper-tables-PROFILE)")
    ap.add_argument("--out", default=str(RESULTS), help="folder for paper_tables.json/.md/_alpha.png")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=JSON", help="override a profile value")
    ap.add_argument("--only", choices=["scaling", "ego"], help="run one table only")
    ap.add_argument("--render", action="store_true", help="only rebuild the .md and the PNG from the .json")
    ap.add_argument("--reeval", action="store_true",
                    help="evaluate the policies of a finished run again (same --work; nothing is retrained)")
    args = ap.parse_args(argv)
    global REEVAL
    REEVAL = args.reeval
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s", datefmt="%H:%M:%S")
    if args.render:
        path = Path(args.out) / "paper_tables.json"
        doc = json.loads(path.read_text())
        tr = doc.get("ego", {}).get("gerp", {}).get("alpha_trace")
        if tr:
            k = tr["trial"]
            t = doc["ego"]["gerp"]["per_trial"][k]
            alpha_figure(tr, Path(args.out) / "paper_tables_alpha.png",
                         f"GERP gate on {doc['params']['ego_task']}, trial {k} ({t['termination']}, "
                         f"TPS {100 * t['progress']:.0f}%)")
        (Path(args.out) / "paper_tables.md").write_text(markdown(doc))
        print(markdown(doc))
        return 0
    p = dict(PROFILES[args.profile])
    for kv in args.set:
        k, _, v = kv.partition("=")
        if k not in p:
            ap.error(f"--set: unknown key {k!r}; keys: {', '.join(p)}")
        p[k] = json.loads(v)
    p["seed"] = args.seed
    work = Path(args.work or f"/tmp/egoguide-paper-tables-{args.profile}")
    work.mkdir(parents=True, exist_ok=True)
    import torch

    if p["threads"]:
        torch.set_num_threads(int(p["threads"]))
    out = Path(args.out)
    tables = Tables(out, args.profile, p, work)
    prev = out / "paper_tables.json"
    if prev.exists():  # resume: keep the cells a previous run with the same work folder finished
        try:
            old = json.loads(prev.read_text())
            if old.get("work") == str(work) and old.get("profile") == args.profile and old.get("params") == json.loads(
                    json.dumps(p, default=str)):
                for k in ("collections", "trainings", "scaling", "ego", "alpha_png", "timings_s"):
                    tables.doc[k] = old.get(k, tables.doc[k])
                tables.doc["resumed_from"] = old.get("started")
        except (OSError, ValueError):
            pass
    tables.save()
    sizes = list(p["sizes"])
    # Order for useful partial results: the smallest scaling column, then the egocentric table, then
    # the larger scaling columns.
    if args.only != "ego":
        for task in p["scaling_tasks"]:
            for mode in ("unguided", "guided"):
                guarded(tables, f"scaling {task} {mode} {sizes[0]}", scaling_cell, tables, work, task, mode, sizes[0], p)
    if args.only != "scaling":
        guarded(tables, "ego table", ego_table, tables, work, p)
    if args.only != "ego":
        for n in sizes[1:]:
            for task in p["scaling_tasks"]:
                for mode in ("unguided", "guided"):
                    guarded(tables, f"scaling {task} {mode} {n}", scaling_cell, tables, work, task, mode, n, p)
    tables.doc["status"] = "done" if not tables.doc["errors"] else "done with errors"
    tables.doc["finished"] = time.strftime("%Y-%m-%dT%H:%M:%S")
    tables.save()
    print(tables.path_md.read_text())
    print(f"wrote {tables.path_json}", file=sys.stderr)
    return 0 if not tables.doc["errors"] else 1


if __name__ == "__main__":
    sys.exit(main())

