"""Feature memories: mean-of-k-nearest similarity, the incrementally kept leave-one-out reference
distribution (checked against brute force), percentiles, persistence, half precision, faiss."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from egoguide.workstation.guidance.knn import KnnMemory, MemoryFormatError, feature_memory, percentiles


def unit(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, np.float32)
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def episodes(rng, n_eps=8, per=12, dim=24, spread=0.35):
    """Clustered, temporally correlated features: one drifting cluster per episode, the clusters spread
    around a common centre (one task, one scene)."""
    out = []
    base = rng.standard_normal(dim)
    for _ in range(n_eps):
        c = base + 0.6 * rng.standard_normal(dim)
        walk = np.cumsum(rng.standard_normal((per, dim)) * 0.15, axis=0)
        out.append(unit(c + spread * walk + 0.05 * rng.standard_normal((per, dim))))
    return out


def brute_force_loo(x: np.ndarray, groups: np.ndarray, k: int, mode: str) -> np.ndarray:
    g = x.astype(np.float64) @ x.astype(np.float64).T
    np.fill_diagonal(g, -np.inf)
    if mode == "episode":
        g[groups[:, None] == groups[None, :]] = -np.inf
    out = np.full(len(x), np.nan)
    for i in range(len(x)):
        row = g[i][np.isfinite(g[i])]
        if len(row) >= k:
            out[i] = np.sort(row)[-k:].mean()
    return out


@pytest.mark.parametrize("mode", ["episode", "item"])
@pytest.mark.parametrize("k", [1, 5])
def test_incremental_loo_equals_brute_force(rng, mode, k):
    mem = feature_memory(24, k=k, min_items=5, loo=mode, capacity=16)  # small capacity: exercises growth
    xs, gs = [], []
    eps = episodes(rng, n_eps=7, per=11)
    for e, x in enumerate(eps):
        mem.add(x, f"ep{e}")
        xs.append(x)
        gs.extend([e] * len(x))
        allx, allg = np.concatenate(xs), np.array(gs)
        want = brute_force_loo(allx, allg, k, mode)
        got = mem.loo_values()
        assert np.array_equal(np.isnan(got), np.isnan(want))
        ok = ~np.isnan(want)
        np.testing.assert_allclose(got[ok], want[ok], atol=2e-6)
        assert mem.reference_size == int(ok.sum())
    # more frames of an episode already in the memory (a group seen before) and items of several groups
    extra = unit(eps[2][:3] + 0.01 * rng.standard_normal((3, 24)))
    mem.add(extra, "ep2")
    mixed = unit(rng.standard_normal((4, 24)))
    mem.add(mixed, ["ep0", "ep9", "ep9", "ep10"])
    allx = np.concatenate(xs + [extra, mixed])
    allg = np.array(gs + [2] * 3 + [0, 9, 9, 10])
    want = brute_force_loo(allx, allg, k, mode)
    got = mem.loo_values()
    ok = ~np.isnan(want)
    assert np.array_equal(np.isnan(got), ~ok)
    np.testing.assert_allclose(got[ok], want[ok], atol=2e-6)
    np.testing.assert_array_equal(mem.reference(), np.sort(got[ok]))


def test_similarity_is_mean_of_k_nearest_cosines(rng):
    mem = feature_memory(16, k=4, min_items=3)
    x = unit(rng.standard_normal((300, 16)))
    mem.add(x[:150], "a")
    mem.add(x[150:], "b")
    q = unit(rng.standard_normal((5, 16)))
    want = np.sort(q @ x.T, axis=1)[:, -4:].mean(axis=1)
    np.testing.assert_allclose(mem.similarity(q), want, atol=1e-6)


def test_repeated_state_scores_low_and_new_state_high(rng):
    mem = feature_memory(24, k=5, min_items=20)
    eps = episodes(rng, n_eps=10, per=15)
    for e, x in enumerate(eps):
        mem.add(x, f"ep{e}")
    repeated = mem.score(eps[3][7])
    assert repeated.status == "ok" and repeated.novelty is not None and repeated.novelty <= 5
    new = mem.score(unit(rng.standard_normal(24)))
    assert new.novelty is not None and new.novelty >= 95
    # a fresh sample from a stored episode's neighbourhood is in between and everything stays in range
    qs = unit(np.concatenate([eps[1] + 0.3 * rng.standard_normal(eps[1].shape), rng.standard_normal((20, 24))]))
    nov = mem.novelty(qs)
    assert nov is not None and np.all((nov >= 0) & (nov <= 100))


def test_accepting_an_episode_lowers_the_novelty_of_its_states(rng):
    mem = feature_memory(24, k=5, min_items=20)
    eps = episodes(rng, n_eps=9, per=15)
    for e, x in enumerate(eps[:8]):
        mem.add(x, f"ep{e}")
    before = mem.novelty(eps[8])
    mem.add(eps[8], "ep8")
    after = mem.novelty(eps[8])
    assert before is not None and after is not None
    assert np.all(after < before)
    assert after.mean() < 10 < before.mean()


def test_percentile_ties_and_range():
    ref = np.array([0.1, 0.2, 0.2, 0.3], np.float32)
    np.testing.assert_allclose(percentiles(ref, np.array([0.0, 0.2, 0.25, 1.0], np.float32)),
                               [100.0, 50.0, 25.0, 0.0])


def test_too_small_memory_says_so_instead_of_a_number(rng):
    mem = feature_memory(8, k=5, min_items=20, name="wrist.builtin")
    s = mem.score(unit(rng.standard_normal(8)))
    assert s.novelty is None and s.similarity is None and "needs at least k=5" in s.status
    mem.add(unit(rng.standard_normal((30, 8))), "only-episode")
    s = mem.score(unit(rng.standard_normal(8)))
    # 30 items but all from one episode: no item has neighbours in another episode yet
    assert s.novelty is None and "1 episode" in s.status and "needs 20" in s.status
    assert mem.novelty(unit(rng.standard_normal((2, 8)))) is None
    mem.add(unit(rng.standard_normal((30, 8))), "second")
    assert mem.score(unit(rng.standard_normal(8))).status == "ok"


def test_save_and_reload_are_equal(tmp_path, rng):
    mem = feature_memory(24, k=5, min_items=10, name="head.builtin", params={"encoder": "abc"})
    eps = episodes(rng, n_eps=5, per=10)
    for e, x in enumerate(eps[:3]):
        mem.add(x, f"ep{e}")
    mem.save(tmp_path / "m")
    for e, x in enumerate(eps[3:], start=3):  # incremental saves append rows and bump the generation
        mem.add(x, f"ep{e}")
        mem.save(tmp_path / "m")
    assert len(list((tmp_path / "m").glob("state-*.npz"))) == 1
    back = KnnMemory.load(tmp_path / "m", feature_memory(24).rows, expect={"k": 5, "params": {"encoder": "abc"}})
    assert back.size == mem.size and back.groups() == mem.groups() and back.name == "head.builtin"
    np.testing.assert_array_equal(back.loo_values(), mem.loo_values())
    q = unit(rng.standard_normal((6, 24)))
    np.testing.assert_array_equal(back.novelty(q), mem.novelty(q))
    # it keeps growing exactly like the original
    x = unit(rng.standard_normal((7, 24)))
    mem.add(x, "late")
    back.add(x, "late")
    np.testing.assert_allclose(back.loo_values(), mem.loo_values(), atol=1e-7)


def test_reload_refuses_another_encoder_and_a_torn_save(tmp_path, rng):
    mem = feature_memory(8, k=3, params={"encoder": "aaa"})
    mem.add(unit(rng.standard_normal((10, 8))), "a")
    mem.save(tmp_path / "m")
    with pytest.raises(MemoryFormatError, match="different settings"):
        KnnMemory.load(tmp_path / "m", feature_memory(8).rows, expect={"params": {"encoder": "bbb"}})
    with pytest.raises(MemoryFormatError, match="k=3"):
        KnnMemory.load(tmp_path / "m", feature_memory(8).rows, expect={"k": 5})
    with pytest.raises(MemoryFormatError, match="rows"):
        KnnMemory.load(tmp_path / "m", feature_memory(16).rows)
    # rows appended past the committed count (a crash after the append, before meta.json) are ignored
    with open(tmp_path / "m" / "rows.bin", "ab") as fh:
        fh.write(b"\x00" * 8 * 4 * 3)
    back = KnnMemory.load(tmp_path / "m", feature_memory(8).rows)
    assert back.size == 10
    (tmp_path / "m" / "rows.bin").write_bytes(b"\x00" * 16)
    with pytest.raises(MemoryFormatError, match="rows.bin holds"):
        KnnMemory.load(tmp_path / "m", feature_memory(8).rows)


def test_float16_storage_is_close_to_float32(rng):
    m32 = feature_memory(64, k=5, min_items=10)
    m16 = feature_memory(64, k=5, min_items=10, storage_dtype="float16")
    for e, x in enumerate(episodes(rng, n_eps=6, per=20, dim=64)):
        m32.add(x, f"ep{e}")
        m16.add(x, f"ep{e}")
    q = unit(rng.standard_normal((50, 64)) + 0.2)
    np.testing.assert_allclose(m16.similarity(q), m32.similarity(q), atol=2e-3)
    np.testing.assert_allclose(m16.loo_values(), m32.loo_values(), atol=2e-3)
    assert np.abs(m16.novelty(q) - m32.novelty(q)).max() <= 5.0
    assert m16.rows.nbytes() * 2 == m32.rows.nbytes()


def test_float16_memory_save_reload(tmp_path, rng):
    m16 = feature_memory(32, k=3, min_items=5, storage_dtype="float16")
    for e, x in enumerate(episodes(rng, n_eps=3, per=8, dim=32)):
        m16.add(x, f"e{e}")
    m16.save(tmp_path / "h")
    back = KnnMemory.load(tmp_path / "h", feature_memory(32, storage_dtype="float16").rows)
    q = unit(rng.standard_normal((4, 32)))
    np.testing.assert_array_equal(back.similarity(q), m16.similarity(q))


def test_readers_never_see_a_half_added_episode(rng):
    """Scoring runs while another thread adds: every read sees a whole number of episodes."""
    mem = feature_memory(32, k=3, min_items=3, capacity=16)
    eps = episodes(rng, n_eps=40, per=25, dim=32)
    mem.add(eps[0], "ep0")
    seen: list[int] = []
    stop = threading.Event()

    def reader():
        q = unit(rng.standard_normal((1, 32)))
        while not stop.is_set():
            n = mem.size
            seen.append(n)
            mem.similarity(q, n)  # must not fail while rows grow underneath

    t = threading.Thread(target=reader)
    t.start()
    for e, x in enumerate(eps[1:], start=1):
        mem.add(x, f"ep{e}")
    stop.set()
    t.join()
    assert seen and all(n % 25 == 0 for n in seen)
    assert mem.size == 40 * 25


def test_faiss_approximate_index_recall(rng):
    pytest.importorskip("faiss")
    from egoguide.workstation.guidance.ann import ApproxIndex

    mem = feature_memory(32, k=10, min_items=10)
    exact = feature_memory(32, k=10, min_items=10)
    mem.approx = ApproxIndex("ivf", 32, min_items=2000, nprobe=8)
    for e, x in enumerate(episodes(rng, n_eps=60, per=50, dim=32)):
        mem.add(x, f"ep{e}")
        exact.add(x, f"ep{e}")
    assert mem.approx.ready and mem.approx.count == mem.size
    q = unit(rng.standard_normal((40, 32)) * 0.2 + mem.rows.get(0, 40))
    approx_s, exact_s = mem.similarity(q), exact.similarity(q)
    assert np.all(approx_s <= exact_s + 1e-5)  # an approximate top-k can only miss better neighbours
    err = exact_s - approx_s
    assert err.mean() < 0.005 and err.max() < 0.05
    np.testing.assert_array_equal(mem.loo_values(), exact.loo_values())  # reference stays exact
