"""torchrun + DistributedDataParallel (gloo, two CPU processes): the same command trains, and the
gradients equal one process's on the concatenated batch."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import torch
from safetensors.torch import load_file

DATA = "synthetic:gate?episodes=4&length=16&size=16"


def _torchrun(args, tmp_path, timeout=240):
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    r = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", *args],
                       capture_output=True, text=True, timeout=timeout, env=env, cwd=tmp_path)
    assert r.returncode == 0, (r.stdout[-2000:], r.stderr[-4000:])
    return r


def test_torchrun_runs_the_train_command_on_two_processes(tmp_path):
    out = tmp_path / "run"
    _torchrun(["-m", "egoguide.cli.main", "train", "base", "--data", DATA, "--out", str(out), "--steps", "3",
               "--image-size", "16", "--batch-size", "4", "--channels", "8,16", "--head-channels", "8,16", "--hidden", "32", "--blocks", "1",
               "--workers", "0", "--threads", "1", "--device", "cpu", "--no-progress", "--log-every", "1"], tmp_path)
    meta = json.loads((out / "final" / "config.json").read_text())
    assert meta["world_size"] == 2 and meta["step"] == 3
    rows = (out / "metrics.csv").read_text().splitlines()
    assert len(rows) == 4  # header + one row per step, written once (rank 0)
    assert not list(out.glob("checkpoints/.tmp-*"))


SCRIPT = textwrap.dedent('''
    import os, sys, torch, torch.distributed as dist
    from torch.utils.data import default_collate
    from safetensors.torch import save_file
    from egoguide.workstation.policy import DataConfig, ModelConfig
    from egoguide.workstation.policy.dataset import PolicyDataset, compute_stats, load_frames
    from egoguide.workstation.policy.models.policy import GERP, FlowPolicy
    from egoguide.workstation.policy.sources import open_source


    def grads(kind, n, rank, world):
        """Gradients of one fixed batch of n samples; under DDP each process takes its shard."""
        src = open_source("synthetic:gate?episodes=4&length=16&size=16")
        dc = DataConfig(image_size=16, augment=False)
        mc = ModelConfig(conv_channels=(8, 16), head_channels=(8, 16), residual_hidden=0, keypoints=8, feature_dim=16, hidden=32, blocks=1, state_hidden=16,
                         task_dim=8, time_dim=16, gate_hidden=16, composed_estimate="one_step")
        frames = load_frames(src, src.episodes())
        stats = compute_stats(frames, dc)
        tasks = ["reach the red target"]
        torch.manual_seed(0)
        base = FlowPolicy("base", mc, dc, tasks, stats)
        model = base if kind == "base" else GERP(base, mc, dc, tasks, stats)
        ds = PolicyDataset(src, frames, dc, tasks, ("wrist", "head"), train=False)
        batch = default_collate(ds.__getitems__(list(range(0, 2 * n, 2))))
        g = torch.Generator().manual_seed(7)
        noise, t = torch.randn(n, 16, 10, generator=g), torch.rand(n, generator=g) * 0.999 + 0.001
        a_base = torch.randn(n, 16, 10, generator=g)
        lo, hi = rank * n // world, (rank + 1) * n // world
        shard = {k: v[lo:hi] for k, v in batch.items()}
        net = torch.nn.parallel.DistributedDataParallel(model) if world > 1 else model
        kw = {} if kind == "base" else {"lambda_act": 0.7, "a_base": a_base[lo:hi]}
        loss, _ = net(shard, noise=noise[lo:hi], t=t[lo:hi], **kw)
        loss.backward()
        return {k: p.grad.contiguous() for k, p in model.named_parameters() if p.grad is not None}


    if __name__ == "__main__":
        torch.set_num_threads(1)
        world, rank = int(os.environ["WORLD_SIZE"]), int(os.environ["RANK"])
        dist.init_process_group("gloo")
        for kind in ("base", "gerp"):
            g = grads(kind, 8, rank, world)
            if rank == 0:
                save_file(g, os.path.join(sys.argv[1], f"ddp_{kind}.safetensors"))
        dist.destroy_process_group()
''')


def test_ddp_gradients_equal_one_process_on_the_whole_batch(tmp_path):
    script = tmp_path / "grads.py"
    script.write_text(SCRIPT)
    _torchrun([str(script), str(tmp_path)], tmp_path)
    ns: dict = {}
    exec(compile(SCRIPT, str(script), "exec"), ns)  # the same code, one process, the whole batch
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        for kind in ("base", "gerp"):
            one = ns["grads"](kind, 8, 0, 1)
            ddp = load_file(str(tmp_path / f"ddp_{kind}.safetensors"))
            assert ddp.keys() == one.keys() and len(one) > 10
            if kind == "gerp":
                assert not any(k.startswith("base.") for k in one) and any(k.startswith("gate.") for k in one)
            for k in one:
                torch.testing.assert_close(ddp[k], one[k], rtol=1e-4, atol=1e-6, msg=k)
            assert any(one[k].abs().max() > 0 for k in one)
    finally:
        torch.set_num_threads(n)
