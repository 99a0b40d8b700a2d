"""The wrist-pose memory: distance properties, the batched kernel against the reference distance, scale
estimation, novelty behaviour and persistence."""

from __future__ import annotations

import math

import numpy as np
import pytest

from egoguide.common.geometry import quat_mul, quat_normalize
from egoguide.workstation.guidance.pose import PoseMemory, PoseRows, estimate_scales, pose_distance


def yaw_quat(a: float) -> np.ndarray:
    return np.array([0.0, 0.0, math.sin(a / 2), math.cos(a / 2)])


def random_poses(rng, n, centre=(0.4, 0.0, 0.2), spread_m=0.05, spread_rad=0.3):
    p = np.asarray(centre) + spread_m * rng.standard_normal((n, 3))
    axis = rng.standard_normal((n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    ang = spread_rad * rng.standard_normal(n)
    q = np.concatenate([axis * np.sin(ang / 2)[:, None], np.cos(ang / 2)[:, None]], axis=1)
    return np.concatenate([p, q], axis=1)


def trajectory(rng, start, n=15):
    """A smooth reach from a start pose: what one episode's downsampled wrist poses look like."""
    s = np.asarray(start, float)
    out = []
    for i in range(n):
        u = i / (n - 1)
        p = s[:3] + u * np.array([0.1, 0.02, -0.08]) + 0.002 * rng.standard_normal(3)
        q = quat_mul(s[3:], yaw_quat(0.3 * u))
        out.append(np.concatenate([p, quat_normalize(q)]))
    return np.array(out)


def test_distance_properties(rng):
    a, b, c = random_poses(rng, 3)
    st, sr = 0.05, math.radians(20)
    assert pose_distance(a, a, st, sr) == pytest.approx(0.0, abs=1e-6)
    assert pose_distance(a, b, st, sr) == pytest.approx(pose_distance(b, a, st, sr))
    assert pose_distance(a, c, st, sr) <= pose_distance(a, b, st, sr) + pose_distance(b, c, st, sr) + 1e-9
    # q and -q are the same rotation
    b_neg = b.copy()
    b_neg[3:] *= -1
    assert pose_distance(a, b_neg, st, sr) == pytest.approx(pose_distance(a, b, st, sr))
    # normalisation: one translation scale away = one rotation scale away = distance 1
    o = np.array([0, 0, 0, 0, 0, 0, 1.0])
    assert pose_distance(o, np.array([st, 0, 0, 0, 0, 0, 1.0]), st, sr) == pytest.approx(1.0)
    assert pose_distance(o, np.concatenate([[0, 0, 0], yaw_quat(sr)]), st, sr) == pytest.approx(1.0)
    # the rotation term uses the geodesic angle: a 170° and a 190° yaw are both 170° away
    assert pose_distance(o, np.concatenate([[0, 0, 0], yaw_quat(math.radians(190))]), 1, 1) == \
        pytest.approx(math.radians(170))


def test_batched_kernel_matches_reference_distance(rng):
    rows = PoseRows(0.04, math.radians(15), origin=(2.0, -1.0, 0.8))
    stored = random_poses(rng, 50, centre=(2.0, -1.0, 0.8))
    rows.append(stored)
    q = random_poses(rng, 7, centre=(2.0, -1.0, 0.8))
    sims = rows.sims(rows.prepare(q), 0, 50)
    want = np.array([[math.exp(-pose_distance(a, b, 0.04, math.radians(15))) for b in stored] for a in q])
    np.testing.assert_allclose(sims, want, atol=2e-3)
    # stored rows come back in world coordinates
    np.testing.assert_allclose(rows.get(0, 50)[:, :3], stored[:, :3], atol=1e-5)


def test_scales_estimated_from_the_data(rng):
    p = random_poses(rng, 2000, spread_m=0.05, spread_rad=0.2)
    st, sr = estimate_scales(p)
    assert st == pytest.approx(0.05 * math.sqrt(3), rel=0.1)  # RMS of a 3-D isotropic spread
    assert 0.15 < sr < 0.35
    same = np.repeat(p[:1], 30, axis=0)
    assert estimate_scales(same) == (pytest.approx(0.01), pytest.approx(math.radians(2)))


def test_pose_memory_estimates_then_scores(rng):
    pm = PoseMemory(k=1, min_items=20)
    starts = random_poses(rng, 6, spread_m=0.08, spread_rad=0.4)
    s0 = pm.score(starts[0])
    assert s0.novelty is None and "estimating" in s0.status
    for e, st in enumerate(starts):
        pm.add(trajectory(rng, st), f"ep{e}")
    assert pm.scales is not None and pm.size == 90
    repeated = pm.score(trajectory(rng, starts[2])[5])
    assert repeated.novelty is not None and repeated.novelty < 15
    far = starts[0].copy()
    far[:3] += 0.6
    assert pm.score(far).novelty == 100.0
    # adding an episode lowers the novelty of its own states
    new_start = random_poses(rng, 1, centre=(0.6, 0.2, 0.3))[0]
    traj = trajectory(rng, new_start)
    before = pm.novelty(traj)
    pm.add(traj, "new")
    after = pm.novelty(traj)
    assert np.all(after <= before) and after.mean() < before.mean() - 20


def test_configured_scales_are_used_and_checked_on_reload(tmp_path, rng):
    pm = PoseMemory(k=1, min_items=5, scale_t=0.03, scale_r=0.2)
    assert pm.scales == (0.03, 0.2)
    for e in range(3):
        pm.add(trajectory(rng, random_poses(rng, 1)[0], n=6), f"e{e}")
    pm.save(tmp_path / "pose")
    back = PoseMemory.load(tmp_path / "pose", k=1, min_items=5, scale_t=0.03, scale_r=0.2)
    q = random_poses(rng, 5)
    np.testing.assert_array_equal(back.novelty(q), pm.novelty(q))
    assert back.groups() == ["e0", "e1", "e2"]
    from egoguide.workstation.guidance.knn import MemoryFormatError

    with pytest.raises(MemoryFormatError, match="translation scale"):
        PoseMemory.load(tmp_path / "pose", k=1, min_items=5, scale_t=0.05, scale_r=0.2)


def test_pending_poses_survive_a_restart(tmp_path, rng):
    pm = PoseMemory(k=1, min_items=50)
    pm.add(trajectory(rng, random_poses(rng, 1)[0]), "a")
    pm.save(tmp_path / "pose")
    back = PoseMemory.load(tmp_path / "pose", k=1, min_items=50)
    assert back.size == 15 and back.scales is None and back.groups() == ["a"]
    for e in range(3):
        back.add(trajectory(rng, random_poses(rng, 1)[0]), f"b{e}")
    assert back.scales is not None and back.size == 60


def test_bad_poses_are_refused(rng):
    pm = PoseMemory(k=1, min_items=5)
    with pytest.raises(ValueError, match="NaN"):
        pm.add(np.full((3, 7), np.nan), "x")
    with pytest.raises(ValueError, match="zero length"):
        pm.add(np.zeros((3, 7)), "x")
    with pytest.raises(ValueError, match=r"\(B, 7\)"):
        pm.add(np.zeros((3, 6)), "x")
