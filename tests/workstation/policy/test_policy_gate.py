"""GERP's gate opens where only the egocentric view knows where to go, and stays lower where the wrist
view does (paper §4; the data set is built for it: see sources/synthetic.py, mode ``gate``)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from policy_support import collate_all, tiny_cfg

from egoguide.hw.testing import one_thread
from egoguide.workstation.policy.checkpoint import load_model
from egoguide.workstation.policy.dataset import PolicyDataset, load_frames
from egoguide.workstation.policy.models.policy import masked_mse
from egoguide.workstation.policy.sources import open_source
from egoguide.workstation.policy.train import Trainer

# Every episode starts from one wrist pose and lifts for 10 frames before heading to its target, so during
# the lead-in only a camera that sees the target can tell the chunk. Even episodes: the wrist camera sees
# it and the head camera does not; odd episodes: the other way round.
GATE = "synthetic:gate?length=28&size=16&rotate=0&start=fixed&dwell=10"
LEAD = 9  # frames whose chunk is decided by the target alone


@pytest.mark.slow
def test_gate_opens_where_only_the_egocentric_view_informs(tmp_path):
    with one_thread():
        base_cfg = tiny_cfg(steps=300, batch_size=32)
        base_cfg.model.noise_samples = 4
        base_cfg.data.val_fraction = 0.0
        Trainer("base", f"{GATE}&episodes=128", tmp_path / "base", base_cfg, progress=False).fit()
        g = tiny_cfg(steps=400, batch_size=32, act_warmup_frac=0.25, act_ramp_frac=0.15, gate_lr_scale=5.0)
        g.model.noise_samples = 4
        g.data.val_fraction = 0.0
        Trainer("gerp", f"{GATE}&episodes=128", tmp_path / "gerp", g, base=str(tmp_path / "base"),
                progress=False).fit()

        model, _, _ = load_model(tmp_path / "gerp")
        src = open_source(f"{GATE}&episodes=32&seed=99")  # episodes never seen in training
        ds = PolicyDataset(src, load_frames(src, src.episodes()), model.dcfg, model.tasks, ("wrist", "head"),
                           train=False)
        b = collate_all(ds)
        gen = torch.Generator().manual_seed(0)
        n = len(ds)
        out = model.sample(b, torch.randn(n, 16, 10, generator=gen), torch.randn(n, 16, 10, generator=gen))
    alpha = out["alpha"].flatten().numpy()
    target = model.action_norm(b["actions"])
    ego_informs = b["episode"].numpy() % 2 == 1
    lead = b["frame"].numpy() < LEAD

    def err(which, sel):
        s = torch.from_numpy(sel)
        return float(masked_mse(out[which][s], target[s], b["action_mask"][s]))

    a_wrist, a_ego = alpha[lead & ~ego_informs].mean(), alpha[lead & ego_informs].mean()
    assert a_ego - a_wrist > 0.08, (a_wrist, a_ego)
    # and the blend does better than the branch that cannot see the target
    assert err("fused", lead & ego_informs) < err("base", lead & ego_informs)
    assert err("fused", lead & ~ego_informs) < err("residual", lead & ~ego_informs)
    # sanity of the construction: each branch is better where its camera sees the target
    assert err("base", lead & ~ego_informs) < err("base", lead & ego_informs)
    assert err("residual", lead & ego_informs) < err("residual", lead & ~ego_informs)
    assert np.all((alpha > 0) & (alpha < 1))
