"""Training samples: the split, chunk padding, missing data, loaders, and the three episode sources."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from policy_support import collate_all, tiny_cfg, write_store
from torch.utils.data import DistributedSampler

from egoguide.hw.testing import one_thread
from egoguide.workstation.policy import actions as A
from egoguide.workstation.policy.config import DataConfig
from egoguide.workstation.policy.dataset import (
    EpisodeFrames,
    PolicyDataset,
    SeededSampler,
    compute_stats,
    load_frames,
    make_loader,
    split_episodes,
)
from egoguide.workstation.policy.sources import open_source
from egoguide.workstation.policy.sources.synthetic import SyntheticSource
from egoguide.workstation.policy.train import train

TASK = ["reach the red target"]


def test_split_is_episode_level_seeded_and_never_empty():
    ids = [f"e{i:03d}" for i in range(200)]
    tr, va = split_episodes(ids, 0.03, seed=0)
    assert len(va) == 6 and not set(tr) & set(va) and sorted(tr + va) == sorted(ids)
    assert split_episodes(list(reversed(ids)), 0.03, seed=0) == (tr, va)  # order of listing does not matter
    assert split_episodes(ids, 0.03, seed=1)[1] != va
    assert len(split_episodes(ids[:2], 0.03)[1]) == 1  # at least one validation episode from two
    assert split_episodes(ids[:1], 0.03) == (ids[:1], [])
    assert split_episodes(ids[:5], 0.0)[1] == []


def test_chunk_padding_past_the_episode_end():
    src = SyntheticSource("both", episodes=1, length=20, size=16)
    cfg = DataConfig(chunk=16, action_offset=1)
    (ep,) = load_frames(src, src.episodes())
    frames = ep.frames(cfg)
    assert frames[-1] == 18  # the last frame has no next step to predict
    f = ep.features(np.array([0, 10, 18]), cfg)
    mask, actions = f["action_mask"], f["actions"]
    assert mask[0].all() and mask[1].sum() == 9 and mask[2].sum() == 1  # steps t+1..t+16 inside 0..19
    a = src.arrays(src.episodes()[0].id)
    t = A.pose7_to_matrix(a.wrist_pose)
    # steps past the end repeat the last pose (and are masked out of the loss)
    np.testing.assert_allclose(actions[1, 9:], np.broadcast_to(A.to_relative(t[10], t[19:20], a.gripper_width[19:20]),
                                                            (7, 1, 10))[:, 0], atol=1e-12)
    np.testing.assert_allclose(actions[1, 3], A.to_relative(t[10], t[14:15], a.gripper_width[14:15])[0], atol=1e-12)
    # the first frame's history repeats the frame itself (no earlier frame)
    np.testing.assert_allclose(f["wrist_pose"][0, 0], f["wrist_pose"][0, 1])


def test_frames_with_missing_modalities_are_not_samples_and_their_poses_not_targets():
    src = SyntheticSource("both", episodes=1, length=30, size=16, drop=0.3, seed=3)
    cfg = DataConfig()
    (ep,) = load_frames(src, src.episodes())
    bad = np.flatnonzero(src.arrays(src.episodes()[0].id).missing)
    assert len(bad) > 3
    assert not set(ep.frames(cfg)) & set(bad)
    t0 = ep.frames(cfg)[0]
    f = ep.features(np.array([t0]), cfg)
    steps = t0 + 1 + np.arange(16)
    expect = ~np.isin(steps, bad) & (steps < 30)
    np.testing.assert_array_equal(f["action_mask"][0], expect)


def test_stats_come_from_the_training_episodes_only():
    src = SyntheticSource("both", episodes=10, length=20, size=16)
    infos = src.episodes()
    tr, va = split_episodes([i.id for i in infos], 0.2, 0)
    cfg = DataConfig()
    st_tr = compute_stats(load_frames(src, [i for i in infos if i.id in tr]), cfg)
    st_all = compute_stats(load_frames(src, infos), cfg)
    assert st_tr["actions"].count < st_all["actions"].count
    assert not np.allclose(st_tr["actions"].mean, st_all["actions"].mean)
    assert st_tr["actions"].mean.shape == (10,) and st_tr["state_head"].mean.shape == (20,)


def test_loader_with_workers_yields_exactly_what_one_process_does():
    src = SyntheticSource("both", episodes=4, length=20, size=24, jpeg=True)
    cfg = DataConfig(image_size=24, augment=True)
    eps = load_frames(src, src.episodes())
    ds = PolicyDataset(src, eps, cfg, TASK, ("wrist", "head"), train=True)

    def batches(workers):
        inner = DistributedSampler(ds, num_replicas=1, rank=0, shuffle=True, seed=5, drop_last=True)
        s = SeededSampler(inner, 5)
        s.set_epoch(1)
        return list(make_loader(ds, 8, s, workers))[:3]

    with one_thread():
        a, b = batches(0), batches(2)
    for x, y in zip(a, b, strict=True):
        for k in ("wrist_image", "head_image", "actions", "state_wrist", "frame"):
            assert torch.equal(x[k], y[k]), k
    # augmentation really happens in training, and never at evaluation
    ev = PolicyDataset(src, eps, cfg, TASK, ("wrist",), train=False)
    i = int(a[0]["frame"][0])
    e = int(a[0]["episode"][0])
    j = int(np.flatnonzero((ds.index[:, 0] == e) & (ds.index[:, 1] == i))[0])
    assert not torch.equal(ds[(j, 1)]["wrist_image"], ds[(j, 2)]["wrist_image"])
    assert torch.equal(ev[(j, 1)]["wrist_image"], ev[(j, 2)]["wrist_image"])


def test_resume_skips_into_an_epoch():
    src = SyntheticSource("both", episodes=3, length=20, size=16)
    ds = PolicyDataset(src, load_frames(src, src.episodes()), DataConfig(), TASK, ("wrist",))
    inner = DistributedSampler(ds, num_replicas=1, rank=0, shuffle=True, seed=0, drop_last=True)
    s = SeededSampler(inner, 0)
    s.set_epoch(2)
    full = list(s)
    s.set_epoch(2, skip=10)
    assert list(s) == full[10:]


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """The same synthetic episodes as a real store and as its LeRobot v3.0 export."""
    from egoguide.workstation.dataset.lerobot import export_lerobot

    root = tmp_path_factory.mktemp("policy_sources")
    src = SyntheticSource("gate", episodes=3, length=18, size=32, seed=4)
    store = write_store(src, root / "store")
    export_lerobot(store, root / "lerobot")
    store.close()
    return src, root


@pytest.mark.parametrize("kind", ["store", "lerobot"])
def test_sources_read_back_what_was_recorded(recorded, kind):
    src, root = recorded
    other = open_source(root / kind)
    assert [i.id for i in other.episodes()] == [i.id for i in src.episodes()]
    assert {i.task for i in other.episodes()} == set(TASK) and other.episodes()[0].fps == 20.0
    tol = 1e-12 if kind == "store" else 1e-6  # the export holds float32 columns
    for info in src.episodes():
        a, b = src.arrays(info.id), other.arrays(info.id)
        np.testing.assert_allclose(b.wrist_pose, a.wrist_pose, atol=tol)
        np.testing.assert_allclose(b.head_pose, a.head_pose, atol=tol)
        np.testing.assert_allclose(b.gripper_width, a.gripper_width, atol=tol)
        np.testing.assert_array_equal(b.t_ns, a.t_ns)
        for i in (0, 7, info.length - 1):
            for view in ("wrist", "head"):
                x, y = src.image(info.id, view, i).astype(float), other.image(info.id, view, i).astype(float)
                assert y.shape == x.shape
                assert np.abs(x - y).mean() < 6, (kind, view, i)  # JPEG / AV1 are lossy, but this frame
    # the samples the policy trains on agree between sources
    cfg = DataConfig(image_size=16, augment=False)
    fa = load_frames(src, src.episodes())
    fb = load_frames(other, other.episodes())
    da = collate_all(PolicyDataset(src, fa, cfg, TASK, ("wrist", "head"), train=False))
    db = collate_all(PolicyDataset(other, fb, cfg, TASK, ("wrist", "head"), train=False))
    torch.testing.assert_close(db["actions"], da["actions"], atol=2e-5, rtol=0)
    torch.testing.assert_close(db["state_head"], da["state_head"], atol=2e-5, rtol=0)


@pytest.mark.parametrize("kind", ["store", "lerobot"])
def test_training_runs_on_recorded_data(recorded, kind, tmp_path):
    _, root = recorded
    with one_thread():
        r = train("base", str(root / kind), tmp_path / "run", tiny_cfg(steps=4, batch_size=8), progress=False)
    assert r["step"] == 4 and np.isfinite(r["loss"]) and (tmp_path / "run" / "final" / "model.safetensors").is_file()


def test_store_status_filter(tmp_path):
    src = SyntheticSource("both", episodes=2, length=12, size=16)
    write_store(src, tmp_path / "s", accept=False).close()
    with pytest.raises(ValueError, match="no accepted episodes.*status=usable"):
        open_source(tmp_path / "s").episodes()
    assert len(open_source(f"{tmp_path / 's'}?status=rejected").episodes()) == 2
    with pytest.raises(ValueError, match="unknown store option"):
        open_source(f"{tmp_path / 's'}?colour=red")


def test_bad_specs_say_what_is_wrong(tmp_path):
    with pytest.raises(FileNotFoundError, match="no dataset"):
        open_source(tmp_path / "nothing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="neither a LeRobot"):
        open_source(tmp_path / "empty")
    with pytest.raises(ValueError, match="unknown synthetic"):
        open_source("synthetic:gate?episodez=3")
    with pytest.raises(ValueError, match="unknown synthetic data set"):
        open_source("synthetic:nope")


def test_episode_frames_handles_absent_poses():
    """Rows of NaN (the store's marker for an absent pose) are neither samples nor targets."""
    src = SyntheticSource("both", episodes=1, length=20, size=16)
    info = src.episodes()[0]
    a = src.arrays(info.id)
    a.wrist_pose[5] = np.nan
    a.missing[5] |= 4

    class One:
        def arrays(self, _):
            return a

    ep = EpisodeFrames.load(One(), info)
    assert 5 not in ep.frames(DataConfig()) and not ep.pose_ok[5]
    f = ep.features(np.array([0]), DataConfig())
    assert not f["action_mask"][0, 4] and np.isfinite(f["actions"]).all()


def test_simulated_world_episodes_train(tmp_path):
    src = open_source("sim:pick_cube?episodes=2&size=32&seed=3")
    infos = src.episodes()
    assert len(infos) == 2 and all(i.length > 20 and i.fps == 20.0 for i in infos)
    a = src.arrays(infos[0].id)
    assert np.isfinite(a.wrist_pose).all() and np.all(np.diff(a.t_ns) > 0)
    assert src.image(infos[0].id, "head", 5).shape == (32, 32, 3)
    with one_thread():
        r = train("direct", src, tmp_path / "run", tiny_cfg(steps=2, batch_size=8, image=32), progress=False)
    assert r["step"] == 2 and np.isfinite(r["loss"])


def test_data_without_a_headset_trains_the_base_only(tmp_path):
    class NoHeadset(SyntheticSource):
        def arrays(self, episode_id):
            a = super().arrays(episode_id)
            a.missing |= 2 | 8  # Missing.HEAD_IMAGE | Missing.HEAD_POSE on every frame
            a.head_pose[:] = np.nan
            return a

    src = NoHeadset("wrist", episodes=3, length=16, size=16)
    with one_thread():
        r = train("base", src, tmp_path / "base", tiny_cfg(steps=2, batch_size=8), progress=False)
        assert r["step"] == 2 and np.isfinite(r["loss"])
        with pytest.raises(ValueError, match="no usable frames"):
            train("direct", src, tmp_path / "direct", tiny_cfg(steps=2, batch_size=8), progress=False)
