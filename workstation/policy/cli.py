"""``egoguide train {base,direct,gerp}``: train a policy (also under ``torchrun --nproc_per_node=N``)."""

from __future__ import annotations

import argparse
import json
import logging
import sys

log = logging.getLogger(__name__)

EPILOG = """\
examples:
  egoguide train base   --data ~/egoguide/store --steps 30000 --out runs/base
  egoguide train gerp   --data ~/egoguide/store --base runs/base --steps 30000 --out runs/gerp
  egoguide train direct --data exports/lerobot --steps 30000 --out runs/direct
  egoguide train base   --data 'synthetic:gate?episodes=64&size=64' --image-size 64 --steps 500 --out /tmp/b
  torchrun --nproc_per_node=4 -m egoguide.cli.main train base --data ... --out runs/base
--data is a store folder, a LeRobot v3.0 export, or synthetic:NAME?... (see workstation/policy/README.md).
"""


def _frac_or_steps(v: str) -> float:
    x = float(v)
    if x < 0:
        raise argparse.ArgumentTypeError("must be >= 0")
    return x


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train a policy: base (Wrist-Only), direct (Wrist+Ego-Direct) or gerp",
                       description="Train a flow-matching policy on recorded (or synthetic) episodes.",
                       epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("kind", choices=["base", "direct", "gerp"])
    p.add_argument("--data", required=True, help="store folder, LeRobot v3.0 folder, or synthetic:NAME?...")
    p.add_argument("--out", "-o", required=True, metavar="DIR", help="run folder (checkpoints/, final/, metrics.csv, loss_curve.png)")
    p.add_argument("--steps", type=int, default=30_000)
    p.add_argument("--base", help="gerp: the trained base run or checkpoint (frozen)")
    p.add_argument("--base-factory", help="gerp: an external base policy, 'package.module:callable'")
    p.add_argument("--base-kwargs", default="{}", help="gerp: JSON keyword arguments for --base-factory")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its latest checkpoint")
    p.add_argument("--config", "-c", metavar="FILE",
                   help="a PolicyConfig to start from, TOML (kind, [data], [model], [train]) or JSON (a saved "
                        "config or a checkpoint's config.json); the flags below override it")
    g = p.add_argument_group("data")
    g.add_argument("--image-size", type=int, help="square model input (default 96; 224 for real data)")
    g.add_argument("--resize", choices=["pad", "stretch"])
    g.add_argument("--chunk", type=int, help="action steps K (default 16)")
    g.add_argument("--val-fraction", type=float, help="episode-level validation share (default 0.03)")
    g.add_argument("--norm", choices=["mean_std", "quantiles"])
    g.add_argument("--no-augment", action="store_true")
    g.add_argument("--no-world-pose", action="store_true",
                   help="leave T^W in the collection frame out of the base's state (only the relative history and "
                        "widths): for robots whose base frame is not the collection frame")
    g.add_argument("--workers", type=int, help="DataLoader workers per process (default 2)")
    g = p.add_argument_group("model")
    g.add_argument("--encoder", choices=["conv", "dinov2", "clip", "pretrained"])
    g.add_argument("--encoder-path", help="local folder / hub id of the frozen DINOv2 or CLIP encoder, or the "
                                          "folder of `egoguide sim pretrain-encoder` for --encoder pretrained")
    g.add_argument("--task-encoder", choices=["embedding", "clip"])
    g.add_argument("--task-model", help="local CLIP folder for --task-encoder clip")
    g.add_argument("--channels", help="wrist-view conv encoder channels, one stride-2 stage each, e.g. 32,64,128,128")
    g.add_argument("--head-channels", help="egocentric-view conv encoder channels (default 16,32,64,128)")
    g.add_argument("--hidden", type=int)
    g.add_argument("--blocks", type=int)
    g.add_argument("--residual-hidden", type=int, help="gerp: the egocentric branch's width (default 128; 0: --hidden)")
    g.add_argument("--residual-blocks", type=int, help="gerp: the branch's depth (default 3; 0: --blocks)")
    g.add_argument("--noise-samples", type=int, help="flow-matching draws per observation (default 1)")
    g.add_argument("--gate", choices=["scalar", "per_step"])
    g.add_argument("--composed", choices=["sample", "one_step"], help="A^r in GERP's composed loss (README)")
    g = p.add_argument_group("optimisation")
    g.add_argument("--batch-size", type=int, help="per process (default 32)")
    g.add_argument("--lr", type=float)
    g.add_argument("--weight-decay", type=float)
    g.add_argument("--ema-decay", type=float)
    g.add_argument("--gate-lr-scale", type=float)
    g.add_argument("--act-warmup", type=_frac_or_steps,
                   help="gerp: steps (>1) or fraction (<=1) with lambda_act = 0 (default 0.5 = 15K of 30K)")
    g.add_argument("--act-ramp", type=_frac_or_steps,
                   help="gerp: steps or fraction of the linear ramp to 1 (default 1/3 = 10K of 30K)")
    g.add_argument("--amp", choices=["auto", "bf16", "off"])
    g.add_argument("--seed", type=int)
    g.add_argument("--device", choices=["auto", "cpu", "cuda"], default="auto")
    g.add_argument("--threads", type=int, help="torch intra-op threads (a loaded CPU runs faster with 1)")
    g = p.add_argument_group("logging")
    g.add_argument("--log-every", type=int)
    g.add_argument("--val-every", type=int)
    g.add_argument("--save-every", type=int)
    g.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=run)


def build_config(args: argparse.Namespace):
    from egoguide.workstation.policy.config import PolicyConfig

    cfg = PolicyConfig(kind=args.kind)
    if args.config:
        cfg = PolicyConfig.load(args.config)
        cfg.kind = args.kind
    d, m, t = cfg.data, cfg.model, cfg.train
    t.steps = args.steps
    for attr, obj, key in (("image_size", d, "image_size"), ("resize", d, "resize"), ("chunk", d, "chunk"),
                           ("val_fraction", d, "val_fraction"), ("norm", d, "norm_mode"),
                           ("workers", d, "num_workers"), ("encoder", m, "encoder"),
                           ("encoder_path", m, "encoder_path"), ("task_encoder", m, "task_encoder"),
                           ("task_model", m, "task_model"), ("hidden", m, "hidden"), ("blocks", m, "blocks"),
                           ("residual_hidden", m, "residual_hidden"), ("residual_blocks", m, "residual_blocks"),
                           ("noise_samples", m, "noise_samples"), ("gate", m, "gate"),
                           ("composed", m, "composed_estimate"), ("batch_size", t, "batch_size"),
                           ("lr", t, "lr"), ("weight_decay", t, "weight_decay"), ("ema_decay", t, "ema_decay"),
                           ("gate_lr_scale", t, "gate_lr_scale"), ("amp", t, "amp"), ("seed", t, "seed"),
                           ("log_every", t, "log_every"), ("val_every", t, "val_every"),
                           ("save_every", t, "save_every")):
        v = getattr(args, attr)
        if v is not None:
            setattr(obj, key, v)
    if args.no_augment:
        d.augment = False
    if args.no_world_pose:
        d.world_pose_in_state = False
    if args.channels:
        m.conv_channels = tuple(int(c) for c in args.channels.split(","))
    if args.head_channels:
        m.head_channels = tuple(int(c) for c in args.head_channels.split(","))
    for attr, key in (("act_warmup", "act_warmup_frac"), ("act_ramp", "act_ramp_frac")):
        v = getattr(args, attr)
        if v is not None:
            setattr(t, key, v / args.steps if v > 1 else v)
    return cfg


def run(args: argparse.Namespace) -> int:
    import torch

    if args.threads:
        torch.set_num_threads(args.threads)
    from egoguide.workstation.policy.train import Trainer

    try:
        cfg = build_config(args)
        kwargs = json.loads(args.base_kwargs)
        trainer = Trainer(args.kind, args.data, args.out, cfg, base=args.base, base_factory=args.base_factory,
                          base_kwargs=kwargs, resume=args.resume, progress=not args.no_progress,
                          device=None if args.device == "auto" else args.device)
        result = trainer.fit()
    except (ValueError, FileNotFoundError, FileExistsError, RuntimeError, json.JSONDecodeError) as e:
        print(f"egoguide train: {e}", file=sys.stderr)
        return 2
    if trainer.dist.main:
        keys = ("step", "loss", "val_loss", "val_action_mse", "val_alpha")
        print("done: " + ", ".join(f"{k} {result[k]:.4g}" if isinstance(result.get(k), float) else f"{k} {result[k]}"
                                   for k in keys if k in result) + f"; checkpoint {args.out}/final")
    return 0
