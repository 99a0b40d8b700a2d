"""Training for the three policies: ``base`` (Wrist-Only), ``direct`` (Wrist+Ego-Direct), ``gerp``.

AdamW, linear warm-up then cosine decay, gradient clipping, EMA weights, bf16 autocast on CUDA,
checkpoints that resume bit-exactly, a tqdm bar, metrics CSV + loss-curve PNG, validation loss.
Under ``torchrun --nproc_per_node=N`` the same code runs DistributedDataParallel (nccl on CUDA, gloo
on CPU) with a DistributedSampler; ``--batch-size`` is per process.

Determinism: the data order is a function of (seed, epoch), augmentations of (seed, epoch, sample), and
the flow noise and time of (seed, rank, step). Nothing random carries state across steps except the
weights, the optimizer and the EMA, which the checkpoint holds; so a resumed run equals the
uninterrupted one.
"""

from __future__ import annotations

import copy
import csv
import hashlib
import json
import logging
import math
import os
import platform
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import torch
import torch.distributed as dist
from torch import nn
from torch.utils.data import DistributedSampler

from egoguide.workstation.policy import checkpoint as ck
from egoguide.workstation.policy.config import PolicyConfig
from egoguide.workstation.policy.dataset import (
    PolicyDataset,
    SeededSampler,
    compute_stats,
    load_frames,
    make_loader,
    needed_for,
    split_episodes,
)
from egoguide.workstation.policy.models.policy import (
    GERP,
    VIEW_SETS,
    BasePolicy,
    FlowPolicy,
    euler_sample,
    masked_mse,
)
from egoguide.workstation.policy.normalize import NormStats
from egoguide.workstation.policy.sources import EpisodeSource, open_source

log = logging.getLogger(__name__)

METRIC_FIELDS = ["step", "epoch", "lr", "loss", "fm_loss", "act_loss", "lambda_act", "alpha", "grad_norm",
                 "samples_per_s", "val_loss", "val_action_mse", "val_base_mse", "val_residual_mse", "val_alpha"]


def _seed_for(*parts: Any) -> int:
    h = hashlib.blake2b(":".join(map(str, parts)).encode(), digest_size=8).digest()
    return int.from_bytes(h, "little") >> 1


@dataclass
class DistInfo:
    rank: int = 0
    world: int = 1
    local_rank: int = 0
    enabled: bool = False

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_distributed(device_pref: str | None) -> tuple[DistInfo, torch.device]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    cuda = torch.cuda.is_available() and device_pref in (None, "cuda", "auto")
    if world > 1:
        rank, local = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
        if not dist.is_initialized():
            dist.init_process_group(backend="nccl" if cuda else "gloo")
        info = DistInfo(rank, world, local, True)
    else:
        info = DistInfo()
    if device_pref not in (None, "auto", "cuda", "cpu") and not str(device_pref).startswith("cuda"):
        raise ValueError(f"unknown device {device_pref!r}")
    if cuda:
        device = torch.device("cuda", info.local_rank) if info.enabled or device_pref != "cuda" \
            else torch.device("cuda")
        torch.cuda.set_device(device)
    else:
        device = torch.device("cpu")
    return info, device


class EMA:
    """Shadow copy of the trainable weights; decay warms up as min(decay, (1+n)/(10+n))."""

    def __init__(self, named: dict[str, nn.Parameter], decay: float):
        self.decay = decay
        self.params = named
        self.shadow = {k: p.detach().clone() for k, p in named.items()}

    @torch.no_grad()
    def update(self, step: int) -> None:
        d = min(self.decay, (1 + step) / (10 + step))
        for k, p in self.params.items():
            self.shadow[k].lerp_(p.detach(), 1.0 - d)

    def load(self, tensors: dict[str, torch.Tensor]) -> None:
        for k in self.shadow:
            self.shadow[k].copy_(tensors[k])


def lr_at(step: int, cfg) -> float:
    w = cfg.warmup_steps()
    if w > 0 and step < w:
        return cfg.lr * (step + 1) / w
    span = max(1, cfg.steps - w)
    prog = min(1.0, (step - w) / span)
    lo = cfg.lr * cfg.min_lr_ratio
    return lo + (cfg.lr - lo) * 0.5 * (1 + math.cos(math.pi * prog))


def to_device(batch: dict, device: torch.device) -> dict:
    return {k: (v.to(device, non_blocking=True) if torch.is_tensor(v) else v) for k, v in batch.items()}


def views_for(kind: str) -> tuple[str, ...]:
    return ("wrist", "head") if kind in ("direct", "gerp") else VIEW_SETS["base"]


class Trainer:
    def __init__(self, kind: str, data: str | EpisodeSource, out: str | Path, cfg: PolicyConfig | None = None,
                 base: str | None = None, base_factory: str | None = None, base_kwargs: dict | None = None,
                 resume: bool = False, progress: bool = True, device: str | None = None):
        if kind not in ("base", "direct", "gerp"):
            raise ValueError(f"unknown policy kind {kind!r} (base, direct, gerp)")
        if kind == "gerp" and not (base or base_factory):
            raise ValueError("gerp trains on top of a frozen base: pass --base CKPT (or --base-factory)")
        self.kind, self.out = kind, Path(out)
        self.dist, self.device = init_distributed(device)
        self.progress = progress
        self.source = open_source(data) if isinstance(data, (str, Path)) else data
        self.ckpt_dir = self.out / "checkpoints"
        start = None
        if resume:
            try:
                start = ck.resolve(self.ckpt_dir)
            except FileNotFoundError:
                start = None
                log.warning("--resume: no checkpoint in %s yet, starting fresh", self.ckpt_dir)
        elif self.ckpt_dir.exists() and any(self.ckpt_dir.glob("step_*")):
            raise FileExistsError(f"{self.out} already holds checkpoints: pass --resume to continue that run, "
                                  f"or choose another --out")
        self.start_ckpt = start
        if start is not None:
            meta = ck.read_meta(start)
            saved = PolicyConfig.from_dict(meta["config"])
            if cfg is not None and cfg.train.steps != saved.train.steps:
                saved.train.steps = cfg.train.steps  # extending a run is allowed; the rest comes from the run
            cfg = saved
        self.cfg = cfg or PolicyConfig(kind=kind)
        self.cfg.kind = kind
        self._setup_data()
        self._setup_model(base, base_factory, base_kwargs)
        self.history: list[dict[str, Any]] = []

    # --- setup -------------------------------------------------------------------------------------
    def _setup_data(self) -> None:
        dc = self.cfg.data
        infos = self.source.episodes()
        if not infos:
            raise ValueError("the data set holds no episodes")
        fps = {round(i.fps, 3) for i in infos}
        if len(fps) > 1:
            raise ValueError(f"episodes recorded at different rates {sorted(fps)}: the chunk's timing would "
                             f"differ between samples")
        self.fps = fps.pop()
        train_ids, val_ids = split_episodes([i.id for i in infos], dc.val_fraction, dc.split_seed)
        by_id = {i.id: i for i in infos}
        need = needed_for(self.kind)
        self.train_frames = load_frames(self.source, [by_id[i] for i in train_ids], need)
        self.val_frames = load_frames(self.source, [by_id[i] for i in val_ids], need)
        self.split = {"train": train_ids, "val": val_ids}
        self.data_tasks = sorted({i.task for i in infos})

    def _setup_model(self, base_path: str | None, base_factory: str | None, base_kwargs: dict | None) -> None:
        cfg, dev = self.cfg, self.device
        base_desc: dict[str, Any] | None = None
        base: BasePolicy | None = None
        if self.start_ckpt is not None:
            meta = ck.read_meta(self.start_ckpt)
            self.stats = NormStats.from_dict(json.loads((self.start_ckpt / "norm_stats.json").read_text()))
            self.tasks = meta["tasks"]
            self.task_feature_dim = meta.get("task_feature_dim")
            base_desc = meta.get("base")
            model = ck.build_model(meta, self.stats)
            ck.load_weights(model, self.start_ckpt, use_ema=False)
        else:
            stats = compute_stats(self.train_frames, cfg.data)
            tasks = self.data_tasks
            if self.kind == "gerp":
                if base_path:
                    base, bmeta, bstats = ck.load_base_policy(base_path)
                    bcfg = PolicyConfig.from_dict(bmeta["config"]).data
                    # what the frozen base was trained on must not change under it
                    for name in ("chunk", "action_offset", "state_frames", "norm_mode", "min_std",
                                 "world_pose_in_state", "image_size", "resize", "crop_frac"):
                        if getattr(bcfg, name) != getattr(cfg.data, name):
                            log.info("gerp: data.%s = %r taken from the base", name, getattr(bcfg, name))
                            setattr(cfg.data, name, getattr(bcfg, name))
                    stats = compute_stats(self.train_frames, cfg.data)
                    unknown = sorted(set(tasks) - set(base.tasks))
                    if unknown:
                        raise ValueError(f"the base was not trained on tasks {unknown}")
                    tasks = base.tasks
                    stats["actions"] = bstats["actions"]  # one action space for A^b and A^r
                    base_desc = {"kind": "internal", "path": str(base_path), "meta": bmeta,
                                 "stats": bstats.to_dict()}
                else:
                    assert base_factory  # __init__: gerp needs a base path or a base factory
                    base = ck.resolve_factory(base_factory)(**(base_kwargs or {}))
                    base_desc = {"kind": "external", "factory": base_factory, "kwargs": base_kwargs or {}}
            self.stats, self.tasks = stats, tasks
            torch.manual_seed(cfg.train.seed)
            if self.kind == "gerp":
                assert base is not None  # set by either branch above
                model = GERP(base, cfg.model, cfg.data, tasks, stats)
            else:
                model = FlowPolicy(self.kind, cfg.model, cfg.data, tasks, stats)
            feats = getattr(self._task_encoder(model), "features", None)
            self.task_feature_dim = int(feats.shape[1]) if feats is not None else None
        self.base_desc = base_desc
        self.model = model.to(dev)
        self.model.train()
        if isinstance(model, GERP):
            named = {n: p for n, p in model.named_parameters() if not n.startswith("base.") and p.requires_grad}
        else:
            named = {n: p for n, p in model.named_parameters() if p.requires_grad}
        self.named_params = named
        tc = cfg.train
        # Two groups: the gate may learn faster than the rest (gate_lr_scale); both follow one schedule.
        gate = [p for n, p in named.items() if n.startswith("gate.")]
        rest = [p for n, p in named.items() if not n.startswith("gate.")]
        groups = [{"params": rest, "lr_scale": 1.0}]
        if gate:
            groups.append({"params": gate, "lr_scale": tc.gate_lr_scale})
        self.opt = torch.optim.AdamW(groups, lr=tc.lr, betas=cast(tuple[float, float], tuple(tc.betas)), weight_decay=tc.weight_decay)
        self.ema = EMA(named, tc.ema_decay)
        self.step = 0
        if self.start_ckpt is not None:
            from safetensors.torch import load_file

            st = json.loads((self.start_ckpt / "trainer_state.json").read_text())
            # CPU tensors: Optimizer.load_state_dict moves moments to their parameters' device and keeps
            # the step counters where AdamW wants them (on the CPU unless capturable/fused)
            ck.load_optimizer(self.opt, load_file(str(self.start_ckpt / "optimizer.safetensors")), st["optimizer"])
            self.ema.load({k: v.to(dev) for k, v in load_file(str(self.start_ckpt / "ema.safetensors")).items()})
            self.step = int(st["step"])
        self.ddp: nn.Module = self.model
        if self.dist.enabled:
            self.ddp = nn.parallel.DistributedDataParallel(
                self.model, device_ids=[dev.index] if dev.type == "cuda" else None)
        self.amp = tc.amp == "bf16" or (tc.amp == "auto" and dev.type == "cuda")

    @staticmethod
    def _task_encoder(model: FlowPolicy | GERP) -> nn.Module:
        return model.residual.obs.task if isinstance(model, GERP) else model.obs.task

    def meta(self) -> dict[str, Any]:
        return {"kind": self.kind, "config": self.cfg.to_dict(), "tasks": list(self.tasks), "step": self.step,
                "fps": self.fps, "task_feature_dim": self.task_feature_dim, "base": self.base_desc,
                "split": self.split, "world_size": self.dist.world, "torch": torch.__version__,
                "host": platform.node()}

    # --- loops -------------------------------------------------------------------------------------
    def frozen_encoders(self) -> dict[str, nn.Module]:
        """view -> the frozen, cacheable image encoder that reads it (features.py), for every view whose
        encoder is one: the trained policy's own, and for GERP the internal base's wrist encoder."""
        from egoguide.workstation.policy.features import cacheable

        m = self.model
        owners = ([m.residual.obs, *([cast(FlowPolicy, m.base).obs] if m.internal_base else [])]
                  if isinstance(m, GERP) else [m.obs])
        out: dict[str, nn.Module] = {}
        for obs in owners:
            for v, enc in obs.images.items():
                if cacheable(enc):
                    out[v] = enc
        return out

    def _feature_cache(self):
        dc = self.cfg.data
        if not dc.feature_cache:
            return None
        encs = self.frozen_encoders()
        if not encs:
            return None
        from egoguide.workstation.policy.features import build_cache

        c0 = time.process_time()
        cache = build_cache(self.source, self.train_frames + self.val_frames, dc, encs, self.out / "features",
                            self.device, write=self.dist.main)
        self.cache_cpu_s = time.process_time() - c0
        return cache

    def _loaders(self):
        dc, tc = self.cfg.data, self.cfg.train
        views = views_for(self.kind)
        cache = self._feature_cache()
        workers = dc.num_workers
        if cache is not None and all(cache.has(v) for v in views) and workers:
            log.info("every view comes from the feature cache: loading in the main process (no workers)")
            workers = 0
        train_ds = PolicyDataset(self.source, self.train_frames, dc, self.tasks, views, train=True, features=cache)
        if len(train_ds) == 0:
            raise ValueError("no training samples (episodes too short for one action step, or missing data)")
        bs = tc.batch_size
        per_rank = len(train_ds) // self.dist.world
        if per_rank < bs:
            log.warning("only %d samples per process: batch size %d -> %d", per_rank, bs, max(1, per_rank))
            bs = max(1, per_rank)
        self.batch_size = bs
        inner = DistributedSampler(train_ds, num_replicas=self.dist.world, rank=self.dist.rank, shuffle=True,
                                   seed=tc.seed, drop_last=True)
        self.sampler = SeededSampler(inner, tc.seed)
        pin = self.device.type == "cuda"
        self.train_loader = make_loader(train_ds, bs, self.sampler, workers, pin)
        self.batches_per_epoch = len(inner) // bs
        self.val_loader = None
        if self.val_frames:
            val_ds = PolicyDataset(self.source, self.val_frames, dc, self.tasks, views, train=False, features=cache)
            if len(val_ds):
                vs = DistributedSampler(val_ds, num_replicas=self.dist.world, rank=self.dist.rank, shuffle=False)
                self.val_loader = make_loader(val_ds, bs, vs, workers, pin, drop_last=False)

    def _loss_kwargs(self, step: int) -> dict[str, Any]:
        if self.kind != "gerp":
            return {}
        return {"lambda_act": self.cfg.train.lambda_act(step), "lambda_res": self.cfg.train.lambda_res}

    def train_step(self, batch: dict, gen: torch.Generator) -> dict[str, torch.Tensor]:
        tc = self.cfg.train
        lr = lr_at(self.step, tc)
        for g in self.opt.param_groups:
            g["lr"] = lr * g.get("lr_scale", 1.0)
        with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.amp):
            loss, metrics = self.ddp(batch, generator=gen, **self._loss_kwargs(self.step))
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        gn = torch.nn.utils.clip_grad_norm_(list(self.named_params.values()), tc.grad_clip)
        self.opt.step()
        self.ema.update(self.step)
        return {"loss": loss.detach(), "grad_norm": gn.detach(), "lr": torch.tensor(lr), **metrics}

    def generator(self, step: int) -> torch.Generator:
        g = torch.Generator(device=self.device)
        g.manual_seed(_seed_for(self.cfg.train.seed, self.dist.rank, step))
        return g

    @torch.no_grad()
    def validate(self) -> dict[str, float]:
        """FM loss at fixed noise, and the sampled chunk's error (normalised units), with EMA weights."""
        if self.val_loader is None:
            return {}
        model = self.model
        backup = {k: p.detach().clone() for k, p in self.named_params.items()}
        for k, p in self.named_params.items():
            p.copy_(self.ema.shadow[k])
        model.eval()
        sums = torch.zeros(6, dtype=torch.float64, device=self.device)
        try:
            for i, batch in enumerate(self.val_loader):
                if i >= self.cfg.train.val_batches:
                    break
                batch = to_device(batch, self.device)
                b = batch["actions"].shape[0]
                g = torch.Generator(device=self.device)
                g.manual_seed(_seed_for("val", self.cfg.train.seed, self.dist.rank, i))
                with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.amp):
                    if isinstance(model, GERP):
                        loss, _ = model.loss(batch, generator=g, lambda_act=1.0, lambda_res=self.cfg.train.lambda_res)
                        nb = torch.randn(b, model.chunk, model.action_dim, generator=g, device=self.device)
                        nr = torch.randn(b, model.chunk, model.action_dim, generator=g, device=self.device)
                        out = model.sample(batch, nb, nr)
                        a_star = model.action_norm(batch["actions"])
                        m = batch["action_mask"]
                        mse = masked_mse(out["fused"], a_star, m)
                        bm, rm = masked_mse(out["base"], a_star, m), masked_mse(out["residual"], a_star, m)
                        alpha = out["alpha"].float().mean()
                    else:
                        loss, _ = model.loss(batch, generator=g)
                        noise = torch.randn(b, model.chunk, model.action_dim, generator=g, device=self.device)
                        a = euler_sample([model], [model.obs(batch)], noise[None], model.mcfg.flow_steps)[0]
                        mse = masked_mse(a, model.action_norm(batch["actions"]), batch["action_mask"])
                        bm = rm = alpha = torch.tensor(float("nan"))
                sums += torch.stack([loss.double() * b, mse.double() * b, bm.double().to(self.device) * b,
                                     rm.double().to(self.device) * b, torch.as_tensor(alpha).double().to(self.device) * b,
                                     torch.tensor(float(b), dtype=torch.float64, device=self.device)])
        finally:
            for k, p in self.named_params.items():
                p.copy_(backup[k])
            model.train()
        if self.dist.enabled:
            dist.all_reduce(sums)
        n = max(float(sums[5]), 1.0)
        res = {"val_loss": float(sums[0]) / n, "val_action_mse": float(sums[1]) / n}
        if self.kind == "gerp":
            res.update(val_base_mse=float(sums[2]) / n, val_residual_mse=float(sums[3]) / n,
                       val_alpha=float(sums[4]) / n)
        return res

    def save(self, final: bool = False) -> Path | None:
        if not self.dist.main:
            return None
        ema = {k: v for k, v in self.ema.shadow.items()}
        meta = self.meta()
        name = f"step_{self.step:07d}"
        path = ck.save_checkpoint(self.ckpt_dir / name, model=self.model, meta=meta, stats=self.stats, ema=ema,
                                  optimizer=self.opt, trainer_state={"step": self.step})
        tmp = self.ckpt_dir / ".latest.tmp"
        tmp.write_text(name + "\n")
        os.replace(tmp, self.ckpt_dir / "latest")
        old = sorted(p for p in self.ckpt_dir.glob("step_*") if p.is_dir())
        for p in old[: max(0, len(old) - max(1, self.cfg.train.keep))]:
            import shutil

            shutil.rmtree(p, ignore_errors=True)
        if final:
            ck.save_checkpoint(self.out / "final", model=self.model, meta=meta, stats=self.stats, ema=ema)
        return path

    def _keep_best(self, v: dict[str, float]) -> None:
        """``train.select``: RUN/best/ holds the checkpoint with the lowest value of that metric so far
        (its config.json's ``selected`` says which step and value)."""
        key = self.cfg.train.select
        if not key or key not in v or not self.dist.main or not math.isfinite(v[key]):
            return
        best = getattr(self, "_best", None)
        if best is None and (self.out / "best" / "config.json").is_file():  # a resumed run
            best = ck.read_meta(self.out / "best").get("selected", {}).get("value")
        if best is not None and v[key] >= best:
            return
        self._best = v[key]
        meta = {**self.meta(), "selected": {"metric": key, "value": v[key], "step": self.step}}
        ck.save_checkpoint(self.out / "best", model=self.model, meta=meta, stats=self.stats,
                           ema=dict(self.ema.shadow))

    def _write_metrics(self, row: dict[str, Any]) -> None:
        if not self.dist.main:
            return
        path = self.out / "metrics.csv"
        new = not path.exists()
        with open(path, "a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=METRIC_FIELDS, extrasaction="ignore")
            if new:
                w.writeheader()
            w.writerow({k: row.get(k, "") for k in METRIC_FIELDS})

    def _trim_metrics(self) -> None:
        """On resume, forget rows logged after the checkpoint (they will be redone identically)."""
        path = self.out / "metrics.csv"
        if not (self.dist.main and path.exists()):
            return
        with open(path, newline="") as f:
            rows = [r for r in csv.DictReader(f) if int(r["step"]) <= self.step]
        with open(path, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=METRIC_FIELDS)
            w.writeheader()
            w.writerows(rows)
        self.history = [{k: (float(v) if v not in ("", None) else None) for k, v in r.items()} for r in rows]

    def plot(self) -> Path | None:
        if not self.dist.main or not self.history:
            return None
        from egoguide.workstation.policy.plots import loss_curves

        return loss_curves(self.history, self.out / "loss_curve.png", self.kind)

    def fit(self) -> dict[str, Any]:
        tc = self.cfg.train
        self.out.mkdir(parents=True, exist_ok=True)
        self._loaders()
        if self.dist.main:
            (self.out / "run.json").write_text(json.dumps(self.meta(), indent=1))
        self._trim_metrics()
        val_every = tc.val_every or max(1, tc.steps // 10)
        save_every = tc.save_every or max(1, tc.steps // 10)
        from tqdm import tqdm

        bar = tqdm(total=tc.steps, initial=self.step, disable=not (self.progress and self.dist.main),
                   desc=f"train {self.kind}", unit="step", dynamic_ncols=True)
        last_t, last_step, last_metrics = time.perf_counter(), self.step, {}
        try:
            while self.step < tc.steps:
                epoch, pos = divmod(self.step, max(1, self.batches_per_epoch))
                self.sampler.set_epoch(epoch, skip=pos * self.batch_size)
                for batch in self.train_loader:
                    if self.step >= tc.steps:
                        break
                    m = self.train_step(to_device(batch, self.device), self.generator(self.step))
                    self.step += 1
                    bar.update(1)
                    row = None
                    if self.step % tc.log_every == 0 or self.step == tc.steps:
                        now = time.perf_counter()
                        sps = (self.step - last_step) * self.batch_size * self.dist.world / max(now - last_t, 1e-9)
                        last_t, last_step = now, self.step
                        row = {k: float(v) for k, v in m.items()}
                        row.update(step=self.step, epoch=epoch, samples_per_s=sps)
                        extra: dict[str, Any] = {"alpha": f"{row['alpha']:.2f}"} if "alpha" in row else {}
                        bar.set_postfix(loss=f"{row['loss']:.4f}", lr=f"{row['lr']:.1e}", **extra)
                    if self.step % val_every == 0 or self.step == tc.steps:
                        v = self.validate()
                        if v:
                            row = row or {"step": self.step, "epoch": epoch, **{k: float(x) for k, x in m.items()}}
                            row.update(v)
                            log.info("step %d: %s", self.step, ", ".join(f"{k} {x:.4g}" for k, x in v.items()))
                            self._keep_best(v)
                    if row is not None:
                        self.history.append(row)
                        self._write_metrics(row)
                        last_metrics = row
                    if self.step % save_every == 0 and self.step < tc.steps:
                        self.save()
                        self.plot()
            self.save(final=True)
            self.plot()
        finally:
            bar.close()
        if self.dist.enabled:
            dist.barrier()
        return {"step": self.step, "out": str(self.out), **last_metrics}


def train(kind: str, data: str | EpisodeSource, out: str | Path, cfg: PolicyConfig | None = None, **kw) -> dict:
    """One call for scripts and tests: build a Trainer and run it."""
    t = Trainer(kind, data, out, copy.deepcopy(cfg) if cfg else None, **kw)
    return t.fit()
