"""Policy benchmarks (issue 7): training throughput and batch-1 inference latency on this CPU.

    .venv/bin/python benchmarks/policy.py            # everything (a few minutes on a quiet 2-core box)
    .venv/bin/python benchmarks/policy.py --quick    # fewer steps and iterations

Figures (benchmarks/results/policy.json):

- ``train``: samples/s of one optimisation step (forward, backward, AdamW, EMA) at batch 32 with the
  default model (conv encoder 32-64-128, expert 256 x 3 blocks, K = 16) at the simulated image size, for
  the base policy and for GERP both in its warm-up (λ_act = 0) and once the composed loss is on (which
  adds the frozen base's 10-step sample and the branch's own sample per step); and the end-to-end rate
  through the DataLoader (2 workers, synthetic episodes rendered and prepared in the workers).
- ``latency``: ``Policy.predict`` at batch 1 — observation in (images at the model's input size, pose
  history), absolute targets out — for Wrist-Only, Wrist+Ego-Direct and GERP, at the simulated image
  size and at 224 x 224, p50 / p99 over interleaved calls (the three policies take turns, so machine
  noise hits them alike). GERP runs with its default, lighter egocentric branch (expert 128 wide), and
  for comparison with a branch as big as the base, whose two experts are stacked into one module, and
  the same with the two flows run apart. Goal at the simulated size: GERP p99 <= 50 ms and <= 1.6 x Wrist-Only.
- ``gate``: not speed — the gate test's training run with both composed-loss estimates (``sample``, the
  default, and ``one_step``), α and errors where only one view informs (the README's table).

Models are randomly initialised: speed does not depend on the weights. One intra-op thread by default
(``--threads``): on a shared 2-core machine more threads only wait on each other.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from egoguide.workstation.policy import DataConfig, ModelConfig, PolicyConfig, TrainConfig
from egoguide.workstation.policy.checkpoint import save_checkpoint
from egoguide.workstation.policy.dataset import PolicyDataset, compute_stats, load_frames
from egoguide.workstation.policy.inference import Observation, Policy
from egoguide.workstation.policy.models.policy import GERP, FlowPolicy
from egoguide.workstation.policy.sources import open_source
from egoguide.workstation.policy.train import Trainer

RESULTS = Path(__file__).resolve().parent / "results" / "policy.json"
TASK = "reach the red target"


def _data(size: int):
    src = open_source(f"synthetic:gate?episodes=8&length=40&size={size}")
    dc = DataConfig(image_size=size, augment=True, num_workers=0)
    frames = load_frames(src, src.episodes())
    return src, dc, frames, compute_stats(frames, dc)


def _models(size: int):
    src, dc, frames, stats = _data(size)
    mc = ModelConfig()
    full = ModelConfig(residual_hidden=0, residual_blocks=0)  # a branch as big as the base
    torch.manual_seed(0)
    base = FlowPolicy("base", mc, dc, [TASK], stats)
    direct = FlowPolicy("direct", mc, dc, [TASK], stats)
    gerp = GERP(FlowPolicy("base", mc, dc, [TASK], stats), mc, dc, [TASK], stats)
    gerp_full = GERP(FlowPolicy("base", mc, dc, [TASK], stats), full, dc, [TASK], stats)
    return src, dc, frames, stats, {"base": (base, mc), "direct": (direct, mc), "gerp": (gerp, mc),
                                    "gerp_full": (gerp_full, full)}


def bench_train(size: int, steps: int, batch: int = 32) -> dict[str, Any]:
    src, dc, frames, stats, models = _models(size)
    ds = PolicyDataset(src, frames, dc, [TASK], ("wrist", "head"), train=True)
    items = [(i, i) for i in range(batch)]
    from torch.utils.data import default_collate

    b = default_collate(ds.__getitems__(items))
    out: dict[str, Any] = {"image_size": size, "batch": batch, "steps": steps}
    for name, model, kw in (("base", models["base"][0], {}), ("gerp_warmup", models["gerp"][0], {"lambda_act": 0.0}),
                            ("gerp_composed", models["gerp"][0], {"lambda_act": 1.0})):
        model.train()
        params = [p for n, p in model.named_parameters() if p.requires_grad and not n.startswith("base.")]
        opt = torch.optim.AdamW(params, lr=1e-4)
        ema = [p.detach().clone() for p in params]
        g = torch.Generator().manual_seed(0)

        def step(model=model, params=params, opt=opt, ema=ema, g=g, kw=kw):
            loss, _ = model(b, generator=g, **kw)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, 1.0)
            opt.step()
            with torch.no_grad():
                for e, p in zip(ema, params, strict=True):
                    e.lerp_(p, 0.001)

        for _ in range(3):
            step()
        t = time.perf_counter()
        for _ in range(steps):
            step()
        dt = time.perf_counter() - t
        out[name] = {"samples_per_s": steps * batch / dt, "ms_per_step": dt / steps * 1e3}
    return out


def bench_train_e2e(size: int, steps: int, workers: int = 2) -> dict[str, Any]:
    """The real Trainer (DataLoader with workers, checkpoints off) on the base policy."""
    cfg = PolicyConfig(data=DataConfig(image_size=size, num_workers=workers, val_fraction=0.0),
                       train=TrainConfig(steps=steps + 5, batch_size=32, log_every=5, save_every=10**9,
                                         val_every=10**9))
    with tempfile.TemporaryDirectory() as tmp:
        tr = Trainer("base", f"synthetic:gate?episodes=16&length=40&size={size}", tmp, cfg, progress=False)
        tr.save = lambda final=False: None  # type: ignore[method-assign]  # time training, not disk
        tr.fit()
        rates = [h["samples_per_s"] for h in tr.history[1:]]  # the first interval holds worker start-up
    return {"image_size": size, "workers": workers, "samples_per_s": float(np.median(rates))}


def _policy(model, mc: ModelConfig, dc: DataConfig, stats, name: str, tmp: Path) -> Policy:
    kind = "gerp" if name.startswith("gerp") else name
    cfg = PolicyConfig(kind=kind, data=dc, model=mc)
    meta = {"kind": kind, "config": cfg.to_dict(), "tasks": [TASK], "fps": 20.0, "step": 0, "task_feature_dim": None,
            "base": {"kind": "internal", "meta": {"kind": "base", "config": PolicyConfig(kind="base", data=dc).to_dict(),
                                                  "tasks": [TASK], "format": "egoguide-policy"},
                     "stats": stats.to_dict()} if kind == "gerp" else None}
    save_checkpoint(tmp / name, model=model, meta=meta, stats=stats)
    return Policy.load(tmp / name)  # through the same loading path as deployment


def bench_latency(size: int, iters: int) -> dict[str, Any]:
    src, dc, frames, stats, models = _models(size)
    dc.augment = False
    ep = src.episodes()[1].id
    a = src.arrays(ep)
    obs = Observation(wrist_image=src.image(ep, "wrist", 10), wrist_pose=a.wrist_pose[9:11],
                      gripper_width=a.gripper_width[9:11], head_image=src.image(ep, "head", 10),
                      head_pose=a.head_pose[10], task=TASK)
    with tempfile.TemporaryDirectory() as tmp:
        pols = {k: _policy(m, mc, dc, stats, k, Path(tmp)) for k, (m, mc) in models.items()}
    unfused = Policy(pols["gerp_full"].model, pols["gerp_full"].meta)
    unfused._stacked = None
    pols["gerp_full_unstacked"] = unfused
    names = ["base", "direct", "gerp", "gerp_full", "gerp_full_unstacked"]
    times: dict[str, list[float]] = {k: [] for k in names}
    cpu: dict[str, list[float]] = {k: [] for k in names}
    for i in range(iters + 20):
        for k in names:
            c, t = time.thread_time(), time.perf_counter()
            pols[k].predict(obs)
            if i >= 20:
                times[k].append(time.perf_counter() - t)
                cpu[k].append(time.thread_time() - c)
    out: dict[str, Any] = {"image_size": size, "iters": iters}
    for k in names:
        ms, cms = np.array(times[k]) * 1e3, np.array(cpu[k]) * 1e3
        # wall time is what the runner sees; CPU time of the calling thread is the policy's own cost
        # (the same on a quiet machine, lower than wall where other processes take the cores)
        out[k] = {"p50_ms": float(np.percentile(ms, 50)), "p99_ms": float(np.percentile(ms, 99)),
                  "mean_ms": float(ms.mean()), "cpu_p50_ms": float(np.percentile(cms, 50)),
                  "cpu_p99_ms": float(np.percentile(cms, 99))}
    out["gerp_over_base_p50"] = out["gerp"]["p50_ms"] / out["base"]["p50_ms"]
    out["gerp_over_base_p99"] = out["gerp"]["p99_ms"] / out["base"]["p99_ms"]
    out["gerp_over_base_cpu_p50"] = out["gerp"]["cpu_p50_ms"] / out["base"]["cpu_p50_ms"]
    return out


GATE = "synthetic:gate?length=28&size=16&rotate=0&start=fixed&dwell=10"


def bench_gate() -> dict[str, Any]:
    """The gate test's data set, trained as the test trains it, with both composed-loss estimates: α and
    the chunk errors (normalised units) on held-out episodes, during the lead-in where only one camera
    sees the target. Not a speed figure: what the README's table comes from."""
    from torch.utils.data import default_collate

    from egoguide.workstation.policy.checkpoint import load_model
    from egoguide.workstation.policy.models.policy import masked_mse

    def cfg(steps: int, **kw) -> PolicyConfig:
        return PolicyConfig(
            data=DataConfig(image_size=16, augment=False, num_workers=0, val_fraction=0.0),
            model=ModelConfig(conv_channels=(8, 16), head_channels=(8, 16), conv_refine=True, keypoints=16,
                              feature_dim=32, hidden=64, blocks=2, state_hidden=32, task_dim=8, time_dim=32,
                              gate_hidden=32, noise_samples=4, residual_hidden=0, residual_blocks=0),
            train=TrainConfig(steps=steps, batch_size=32, lr=2e-3, log_every=50, ema_decay=0.99, warmup_frac=0.03,
                              weight_decay=0.0, save_every=steps, val_every=steps, **kw))

    out: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(tmp) / "base"
        Trainer("base", f"{GATE}&episodes=128", base, cfg(300), progress=False).fit()
        src = open_source(f"{GATE}&episodes=32&seed=99")
        for est in ("sample", "one_step"):
            c = cfg(400, act_warmup_frac=0.25, act_ramp_frac=0.15, gate_lr_scale=5.0)
            c.model.composed_estimate = est
            Trainer("gerp", f"{GATE}&episodes=128", Path(tmp) / est, c, base=str(base), progress=False).fit()
            model, _, _ = load_model(Path(tmp) / est)
            ds = PolicyDataset(src, load_frames(src, src.episodes()), model.dcfg, model.tasks, ("wrist", "head"),
                               train=False)
            b = default_collate(ds.__getitems__(list(range(len(ds)))))
            g = torch.Generator().manual_seed(0)
            n = len(ds)
            with torch.inference_mode():
                r = model.sample(b, torch.randn(n, 16, 10, generator=g), torch.randn(n, 16, 10, generator=g))
            target = model.action_norm(b["actions"])
            ego = b["episode"].numpy() % 2 == 1
            lead = b["frame"].numpy() < 9
            alpha = r["alpha"].flatten().numpy()
            row: dict[str, Any] = {}
            for name, sel in (("wrist_informs", lead & ~ego), ("ego_informs", lead & ego)):
                m = torch.from_numpy(sel)
                row[name] = {"alpha": float(alpha[sel].mean()),
                             **{f"{k}_mse": float(masked_mse(r[k][m], target[m], b["action_mask"][m]))
                                for k in ("base", "residual", "fused")}}
            out[est] = row
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--sim-size", type=int, default=96)
    ap.add_argument("--skip-gate", action="store_true", help="leave out the gate-calibration study (a minute)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)
    steps, iters = (10, 100) if args.quick else (30, 400)
    load0 = os.getloadavg()
    res: dict[str, Any] = {
        "machine": {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
                    "torch": torch.__version__, "threads": args.threads, "loadavg_at_start": load0},
        "train": bench_train(args.sim_size, steps),
        "train_e2e": bench_train_e2e(args.sim_size, steps),
        "latency": [bench_latency(args.sim_size, iters), bench_latency(224, iters // 2)],
    }
    if not args.skip_gate:
        res["gate"] = bench_gate()
    res["machine"]["loadavg_at_end"] = os.getloadavg()
    sim = res["latency"][0]
    res["goals"] = {"gerp_p99_ms_at_sim_size": sim["gerp"]["p99_ms"], "gerp_p99_le_50ms": sim["gerp"]["p99_ms"] <= 50,
                    "gerp_over_base_p99": sim["gerp_over_base_p99"],
                    "gerp_le_1.6x_base": sim["gerp_over_base_p99"] <= 1.6}
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(res, indent=1))

    tr = res["train"]
    print(f"policy benchmarks (torch {torch.__version__}, {args.threads} thread(s), load {load0[0]:.1f} at start)")
    print(f"\ntraining, batch {tr['batch']}, {tr['image_size']}x{tr['image_size']}, default model:")
    print(f"  {'':22s} {'samples/s':>10s} {'ms/step':>9s}")
    for k, label in (("base", "base (Wrist-Only)"), ("gerp_warmup", "GERP, warm-up"),
                     ("gerp_composed", "GERP, composed loss")):
        print(f"  {label:22s} {tr[k]['samples_per_s']:10.1f} {tr[k]['ms_per_step']:9.1f}")
    e2e = res["train_e2e"]
    print(f"  base end to end (DataLoader, {e2e['workers']} workers): {e2e['samples_per_s']:.1f} samples/s")
    print("\ninference, batch 1, Policy.predict (ms; wall p50/p99, then CPU time of the call):")
    heads_wall = []
    for r in res["latency"]:
        heads_wall += [f"{r['image_size']}px p50", f"{r['image_size']}px p99"]
    heads = []
    for r in res["latency"]:
        heads += [f"{r['image_size']}px cpu50"]
    print(f"  {'':18s} " + " ".join(f"{h:>10s}" for h in [*heads_wall, *heads]))  # noqa: E501
    for k, label in (("base", "Wrist-Only"), ("direct", "Wrist+Ego-Direct"), ("gerp", "GERP"),
                     ("gerp_full", "GERP, full branch"), ("gerp_full_unstacked", "  same, unstacked")):
        print(f"  {label:18s} " + " ".join(f"{r[k]['p50_ms']:10.2f} {r[k]['p99_ms']:10.2f}" for r in res["latency"])
              + " " + " ".join(f"{r[k]['cpu_p50_ms']:10.2f}" for r in res["latency"]))
    print("  GERP / Wrist-Only: " + ", ".join(f"{r['image_size']}px p50 {r['gerp_over_base_p50']:.2f}x "
                                            f"p99 {r['gerp_over_base_p99']:.2f}x cpu {r['gerp_over_base_cpu_p50']:.2f}x"
                                            for r in res["latency"]))
    g = res["goals"]
    print(f"\ngoal (sim size): GERP p99 {g['gerp_p99_ms_at_sim_size']:.1f} ms <= 50 ms: {g['gerp_p99_le_50ms']}; "
          f"GERP/Wrist-Only p99 {g['gerp_over_base_p99']:.2f} <= 1.6: {g['gerp_le_1.6x_base']}")
    if "gate" in res:
        print("\ngate on the gate data set, lead-in frames of held-out episodes (errors: normalised MSE):")
        print(f"  {'composed estimate':18s} {'where':14s} {'alpha':>6s} {'fused':>7s} {'base':>7s} {'branch':>7s}")
        for est, row in res["gate"].items():
            for where, v in row.items():
                print(f"  {est:18s} {where:14s} {v['alpha']:6.2f} {v['fused_mse']:7.3f} {v['base_mse']:7.3f} "
                      f"{v['residual_mse']:7.3f}")
    print(f"wrote {RESULTS}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
