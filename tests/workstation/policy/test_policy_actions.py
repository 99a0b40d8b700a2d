"""Wrist-relative action chunks and normalisation: the conversions a deployed policy relies on."""

from __future__ import annotations

import numpy as np
import torch
from policy_support import random_poses

from egoguide.common.geometry import relative
from egoguide.workstation.policy import actions as A
from egoguide.workstation.policy.normalize import (
    FeatureStats,
    Normalizer,
    NormStats,
    normalize_np,
    unnormalize_np,
)


def test_absolute_relative_absolute_round_trip_is_exact(rng):
    poses = A.pose7_to_matrix(random_poses(rng, 5 * 17)).reshape(5, 17, 4, 4)
    widths = rng.uniform(0.0, 0.09, size=(5, 16))
    cur, fut = poses[:, 0], poses[:, 1:]
    rel = A.to_relative(cur, fut, widths)
    assert rel.shape == (5, 16, 10) and rel.dtype == np.float64
    back, w = A.to_absolute(cur, rel)
    np.testing.assert_allclose(back, fut, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(w, widths)
    # the relative pose is the future pose seen from the current wrist frame
    np.testing.assert_allclose(A.matrix_from_pose9(rel[..., :9]), relative(cur[:, None], fut), atol=1e-12)


def test_current_pose_is_the_identity_action(rng):
    t = A.pose7_to_matrix(random_poses(rng, 1))[0]
    rel = A.to_relative(t, t[None], np.array([0.05]))[0]
    np.testing.assert_allclose(rel, [0, 0, 0, 1, 0, 0, 0, 1, 0, 0.05], atol=1e-12)


def test_any_network_output_gives_a_valid_rotation(rng):
    raw = rng.normal(size=(64, 10))
    poses, _ = A.to_absolute(np.eye(4), raw)
    r = poses[:, :3, :3]
    np.testing.assert_allclose(r @ np.swapaxes(r, -1, -2), np.broadcast_to(np.eye(3), r.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-12)


def test_head_state_is_the_wrist_in_the_head_frame(rng):
    tw = A.pose7_to_matrix(random_poses(rng, 2))
    th = A.pose7_to_matrix(random_poses(rng, 2))
    s = A.head_state(th, tw, np.array([0.03, 0.04]))
    assert s.shape == (A.head_state_dim(2),)
    hw = np.linalg.inv(th) @ tw  # T^{H<-W} = (T^H)^-1 T^W
    np.testing.assert_allclose(s[:9], A.pose9(hw[0]), atol=1e-12)
    np.testing.assert_allclose(s[9:18], A.pose9(hw[1]), atol=1e-12)
    np.testing.assert_array_equal(s[18:], [0.03, 0.04])
    # the base state: world poses, the earlier frame relative to the current one, widths
    sw = A.wrist_state(tw, np.array([0.03, 0.04]))
    assert sw.shape == (A.wrist_state_dim(2),)
    np.testing.assert_allclose(sw[18:27], A.pose9(np.linalg.inv(tw[1]) @ tw[0]), atol=1e-12)
    # without the collection-frame pose (robots in another frame) the state is frame-independent
    moved = A.pose7_to_matrix(random_poses(rng, 1))[0] @ tw
    rel_only = A.wrist_state(tw, np.array([0.03, 0.04]), world=False)
    assert rel_only.shape == (A.wrist_state_dim(2, world=False),) == (11,)
    np.testing.assert_allclose(A.wrist_state(moved, np.array([0.03, 0.04]), world=False), rel_only, atol=1e-12)


def test_normalisation_round_trip_both_modes(rng):
    x = np.concatenate([rng.normal(3.0, 0.2, size=(500, 3)), np.full((500, 1), 0.08)], axis=1)  # one constant
    st = FeatureStats.compute(x)
    assert st.count == 500 and st.q01.shape == (4,) and st.q01[0] < st.q50[0] < st.q99[0]
    for mode in ("mean_std", "quantiles"):
        y = normalize_np(x, st, mode, 1e-4)
        assert np.isfinite(y).all() and np.allclose(y[:, 3], 0.0)
        np.testing.assert_allclose(unnormalize_np(y, st, mode, 1e-4), x, rtol=0, atol=1e-12)
        nt = Normalizer(st, mode, 1e-4)
        xt = torch.as_tensor(x, dtype=torch.float32)
        torch.testing.assert_close(nt.inverse(nt(xt)), xt, rtol=1e-6, atol=1e-6)
    y = normalize_np(x, st, "mean_std", 1e-4)
    np.testing.assert_allclose(y[:, :3].mean(0), 0, atol=1e-9)
    np.testing.assert_allclose(y[:, :3].std(0), 1, atol=1e-9)
    q = normalize_np(x, st, "quantiles", 1e-4)
    assert -1.05 < np.quantile(q[:, 0], 0.01) < -0.95 and 0.95 < np.quantile(q[:, 0], 0.99) < 1.05


def test_stats_survive_json(rng):
    st = NormStats(actions=FeatureStats.compute(rng.normal(size=(100, 10))))
    back = NormStats.from_dict(__import__("json").loads(__import__("json").dumps(st.to_dict())))
    for k in ("mean", "std", "q01", "q99", "min", "max"):
        np.testing.assert_array_equal(getattr(back["actions"], k), getattr(st["actions"], k))
