"""Guidance benchmarks: scoring latency, memory update, half precision, approximate search, builtin
encoder throughput, and the workstation round trip.

    .venv/bin/python benchmarks/guidance.py [--quick] [--threads N]

Writes benchmarks/results/guidance.json and prints a table. Every comparison runs in this process on the
same data: our exact k-NN (numpy matrix-vector product + argpartition) against faiss-cpu's exact
IndexFlatIP, both with the same thread count.

Memories of 100k items are not built by adding 100k items one episode at a time (that is the O(n²·D)
leave-one-out computation, minutes of CPU); their k-best table is filled from a faiss IVF search
instead (a slightly *lower* k-th value than exact, so the update benchmark merges at least as many rows as
it would for real). Scoring does not depend on that table at all.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

_THREADS = "2"
for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, _THREADS)

import numpy as np  # noqa: E402

from egoguide.workstation.guidance.knn import KnnMemory, feature_memory, percentiles  # noqa: E402
from egoguide.workstation.guidance.pose import PoseMemory  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results" / "guidance.json"
K = 3
EP_LEN = 50  # items per synthetic episode


# --- synthetic data ---------------------------------------------------------------------------------
def synth_features(n: int, d: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit features shaped like a task's dataset: episodes are smooth walks in a 32-D latent space
    around a common centre, mapped to D dimensions, plus noise."""
    rng = np.random.default_rng(seed)
    n_eps = -(-n // EP_LEN)
    proj = rng.standard_normal((32, d)).astype(np.float32) / np.sqrt(32)
    centre = rng.standard_normal(32).astype(np.float32)
    offs = 0.7 * rng.standard_normal((n_eps, 1, 32)).astype(np.float32)
    walk = np.cumsum(0.08 * rng.standard_normal((n_eps, EP_LEN, 32)).astype(np.float32), axis=1)
    lat = (centre + offs + walk).reshape(-1, 32)[:n]
    x = lat @ proj + 0.25 * rng.standard_normal((n, d)).astype(np.float32)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    return x, np.repeat(np.arange(n_eps), EP_LEN)[:n]


def synth_poses(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    p = np.array([0.4, 0.0, 0.2]) + 0.08 * rng.standard_normal((n, 3))
    ang = 0.4 * rng.standard_normal(n)
    q = np.stack([np.zeros(n), np.zeros(n), np.sin(ang / 2), np.cos(ang / 2)], axis=1)
    return np.concatenate([p, q], axis=1), np.arange(n) // EP_LEN


def approx_top(x: np.ndarray, groups: np.ndarray, k: int) -> np.ndarray:
    """k best cross-episode similarities per item from a faiss IVF search (benchmark set-up only)."""
    import faiss

    n, d = x.shape
    nlist = max(16, int(2 * np.sqrt(n)))
    q = faiss.IndexFlatIP(d)
    index = faiss.IndexIVFFlat(q, d, nlist, faiss.METRIC_INNER_PRODUCT)
    index.cp.niter = 8
    index.train(x[np.random.default_rng(0).choice(n, min(n, 40 * nlist), replace=False)])
    index.add(x)
    index.nprobe = 4
    top = np.full((n, k), -np.inf, np.float32)
    for s in range(0, n, 8192):
        dist, idx = index.search(x[s:s + 8192], k + EP_LEN)
        same = (idx < 0) | (groups[np.maximum(idx, 0)] == groups[s:s + 8192, None])
        dist[same] = -np.inf
        top[s:s + 8192] = -np.sort(-dist, axis=1)[:, :k]
    top[~np.isfinite(top)] = np.nanmin(np.where(np.isfinite(top), top, np.nan))
    return top


def sample_top(x: np.ndarray, groups: np.ndarray, k: int, m: int = 200) -> np.ndarray:
    """A k-best table whose rows are the exact values of m sampled items, repeated: enough to shape the
    percentiles for a scoring benchmark (scoring reads only the sorted reference, not the table)."""
    idx = np.random.default_rng(0).choice(len(x), min(m, len(x)), replace=False)
    s = x[idx] @ x.T
    s[groups[idx][:, None] == groups[None, :]] = -np.inf
    t = np.sort(s, axis=1)[:, -k:]
    return np.resize(t, (len(x), k)).astype(np.float32)


def install(mem: KnnMemory, x: np.ndarray, groups: np.ndarray, top: np.ndarray) -> KnnMemory:
    """Put a precomputed state into an empty memory (benchmark set-up only)."""
    n = len(x)
    mem.rows.append(x)
    mem._ensure_capacity(n)
    mem._top[:n] = top
    mem._kth[:n] = top.min(axis=1)
    mem._groups[:n] = groups
    mem.group_names = [f"ep{g}" for g in range(int(groups.max()) + 1)]
    mem._group_ids = {g: i for i, g in enumerate(mem.group_names)}
    mem._loo[:n] = top.mean(axis=1)
    mem._publish(n)
    return mem


def pose_memory(n: int) -> PoseMemory:
    p, g = synth_poses(n, 5)
    pm = PoseMemory(k=1, min_items=20, scale_t=0.08, scale_r=0.4)
    assert pm.mem is not None
    pm.mem.rows.append(p)
    m = pm.mem
    m._ensure_capacity(n)
    m._top[:n] = 0.5
    m._kth[:n] = 0.5
    m._groups[:n] = g
    m.group_names = [f"ep{i}" for i in range(int(g.max()) + 1)]
    m._loo[:n] = np.random.default_rng(1).uniform(0.2, 0.9, n)
    m._publish(n)
    return pm


# --- timing helpers -------------------------------------------------------------------------------
def timeit(fn, reps: int, warm: int = 2) -> dict[str, float]:
    for _ in range(warm):
        fn()
    t = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        t.append(time.perf_counter() - t0)
    a = np.array(t) * 1e3
    return {"p50_ms": float(np.median(a)), "p99_ms": float(np.percentile(a, 99)), "reps": reps}


def read_bandwidth_gbs() -> float:
    """Best of a streaming reduction and a GEMV over 400 MB: the memory bandwidth one frame can use."""
    a = np.ones((100_000, 1000), np.float32)
    v = np.ones(1000, np.float32)
    best = 0.0
    for fn in (a.sum, lambda: a @ v):
        fn()
        t = min(_once(fn) for _ in range(5))
        best = max(best, a.nbytes / t / 1e9)
    return best


def _once(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


# --- benchmarks -----------------------------------------------------------------------------------
def bench_scoring(sizes: list[int], dims: list[int], bw: float, reps: int) -> list[dict]:
    import faiss

    rows = []
    for d in dims:
        for n in sizes:
            mems, idxs, refs = [], [], []
            for m in range(4):  # wrist/head × two encoders
                x, g = synth_features(n, d, seed=100 * d + m)
                top = sample_top(x, g, K)
                mems.append(install(feature_memory(d, k=K, min_items=20, name=f"m{m}", capacity=n), x, g, top))
                ix = faiss.IndexFlatIP(d)
                ix.add(x)
                idxs.append(ix)
                refs.append(mems[-1].reference())
            pm = pose_memory(n)
            qs = [synth_features(1, d, seed=999 + m)[0][0] for m in range(4)]
            pq = synth_poses(1, 77)[0][0]
            r = reps if n <= 10_000 else max(10, reps // 3)
            to, tf, tp = _time_scoring(mems, idxs, refs, qs, pm, pq, r)
            read_mb = 4 * n * d * 4 / 1e6
            # Below ~100k the rows stay in the last-level cache between frames, so the DRAM bound is moot.
            bound = read_mb / 1e3 / bw * 1e3 if n >= 100_000 else None
            rows.append({"dim": d, "items": n, "ours_ms": to["p50_ms"], "ours_p99_ms": to["p99_ms"],
                         "ours_min_ms": to["min_ms"], "faiss_min_ms": tf["min_ms"],
                         "ours_cpu1_ms": to["cpu1_ms"], "faiss_cpu1_ms": tf["cpu1_ms"],
                         "faiss_flat_ms": tf["p50_ms"], "ratio_vs_faiss": to["p50_ms"] / tf["p50_ms"],
                         "pose_ms": tp["p50_ms"], "read_mb": read_mb, "bandwidth_bound_ms": bound})
            print(f"  scoring D={d:<4} n={n:>7}: ours {to['p50_ms']:7.2f} ms (p99 {to['p99_ms']:.2f})  faiss flat "
                  f"{tf['p50_ms']:7.2f} ms  ratio {to['p50_ms'] / tf['p50_ms']:.2f}"
                  + (f"  DRAM bound {bound:.1f} ms" if bound else ""), flush=True)
    return rows


def _time_scoring(mems, idxs, refs, qs, pm, pq, reps):
    """One frame: 4 feature memories + the pose memory, ours vs faiss IndexFlatIP (same percentiles)."""

    def ours():
        out = [mem.score(q) for mem, q in zip(mems, qs, strict=True)]
        out.append(pm.score(pq))
        return out

    def theirs():
        out = []
        for ix, ref, q in zip(idxs, refs, qs, strict=True):
            dist, _ = ix.search(q[None], K)
            out.append(percentiles(ref, dist.mean(axis=1)))
        out.append(pm.score(pq))
        return out

    a, b = ours(), theirs()  # the two paths give the same novelty
    for sa, sb in zip(a[:4], b[:4], strict=True):
        assert abs(sa.novelty - float(sb[0])) < 1e-3, (sa, sb)
    wall = interleaved([ours, theirs, lambda: pm.score(pq)], reps)
    # The work itself, robust to other processes' load: one thread each (BLAS / OpenMP), CPU time.
    import faiss
    from threadpoolctl import threadpool_limits

    nthreads = faiss.omp_get_max_threads()
    faiss.omp_set_num_threads(1)
    try:
        with threadpool_limits(1, "blas"):
            cpu = interleaved([ours, theirs], max(5, reps // 3), clock=time.thread_time)
    finally:
        faiss.omp_set_num_threads(nthreads)
    wall[0]["cpu1_ms"], wall[1]["cpu1_ms"] = cpu[0]["p50_ms"], cpu[1]["p50_ms"]
    return wall


def interleaved(fns, reps: int, clock=time.perf_counter) -> list[dict[str, float]]:
    """Time several functions in turn, round after round, so that load from other processes on a
    shared machine hits them alike; medians and p99 per function."""
    for f in fns:
        f()
    t: list[list[float]] = [[] for _ in fns]
    for _ in range(reps):
        for i, f in enumerate(fns):
            t0 = clock()
            f()
            t[i].append(clock() - t0)
    out = []
    for ti in t:
        a = np.array(ti) * 1e3
        out.append({"p50_ms": float(np.median(a)), "p99_ms": float(np.percentile(a, 99)),
                    "min_ms": float(a.min()), "reps": reps})
    return out


def bench_half_and_approx(n: int, d: int, reps: int) -> list[dict]:
    import faiss

    from egoguide.workstation.guidance.ann import ApproxIndex

    x, g = synth_features(n, d, seed=4242)
    top = approx_top(x, g, K)
    rng = np.random.default_rng(3)
    qi = rng.choice(n, 200, replace=False)
    queries = x[qi] + 0.05 * rng.standard_normal((200, d)).astype(np.float32)
    queries /= np.linalg.norm(queries, axis=1, keepdims=True)
    out = []
    exact = install(feature_memory(d, k=K, capacity=n), x, g, top)
    ex_s = exact.similarity(queries)
    flat = faiss.IndexFlatIP(d)
    flat.add(x)
    _, ex_idx = flat.search(queries, K)
    t = timeit(lambda: exact.score(queries[0]), reps)
    out.append({"variant": "exact float32 (numpy)", "ms": t["p50_ms"], "recall": 1.0, "mean_abs_err": 0.0,
                "mb": n * d * 4 / 1e6})
    half = install(feature_memory(d, k=K, storage_dtype="float16", capacity=n), x, g, top)
    hs = half.similarity(queries)
    t = timeit(lambda: half.score(queries[0]), reps)
    out.append({"variant": "exact float16 storage (torch)", "ms": t["p50_ms"], "recall": float("nan"),
                "mean_abs_err": float(np.mean(np.abs(hs - ex_s))), "mb": n * d * 2 / 1e6})
    for kind, kw in (("ivf", {"nprobe": 16}), ("hnsw", {"hnsw_m": 16, "ef_search": 64, "ef_construction": 32})):
        if kind == "hnsw" and d > 384:
            continue  # building HNSW over 100k × 768 takes minutes on two cores
        ai = ApproxIndex(kind, d, min_items=1, **kw)
        t0 = time.perf_counter()
        ai.build(x)
        build_s = time.perf_counter() - t0
        mem = install(feature_memory(d, k=K, capacity=n), x, g, top)
        mem.approx = ai
        s = mem.similarity(queries)
        _, idx = ai.index.search(queries, K)
        recall = float(np.mean([len(set(a) & set(b)) / K for a, b in zip(idx, ex_idx, strict=True)]))
        t = timeit(lambda m=mem: m.score(queries[0]), reps)
        out.append({"variant": f"approx {ai.describe()}", "ms": t["p50_ms"], "recall": recall,
                    "mean_abs_err": float(np.mean(np.abs(s - ex_s))), "build_s": build_s,
                    "mb": n * d * 4 / 1e6})
    for r in out:
        print(f"  D={d} n={n} {r['variant']:<34} {r['ms']:7.2f} ms  recall@{K} {r['recall']:.3f}  "
              f"|Δs| {r['mean_abs_err']:.2e}  {r['mb']:.0f} MB", flush=True)
    return out


def bench_update(n: int, dims: list[int], episode_frames: int, memory_rate_frames: int) -> list[dict]:
    """Add one accepted episode (all its frames, and the default 2 Hz downsampling of a 20 Hz episode)."""
    out = []
    for d in dims:
        allx, allg = synth_features(n + episode_frames, d, seed=7 * d)  # the new episode: same distribution
        x, g = allx[:n], allg[:n]
        top = approx_top(x, g, K)
        for b in (episode_frames // memory_rate_frames, episode_frames):
            new = allx[n:n + episode_frames:episode_frames // b][:b]
            for dtype in ("float32", "float16") if b < episode_frames else ("float32",):
                times, merged = [], []
                for rep in range(3):
                    mem = install(feature_memory(d, k=K, storage_dtype=dtype, capacity=n + 4096), x, g, top)
                    t0 = time.perf_counter()
                    st = mem.add(new, f"new{rep}")
                    times.append(time.perf_counter() - t0)
                    merged.append(st.merged)
                    del mem
                cpu1 = []
                if dtype == "float32":  # the work itself: one BLAS thread, CPU time of this thread
                    from threadpoolctl import threadpool_limits

                    for rep in range(2):
                        mem = install(feature_memory(d, k=K, capacity=n + 4096), x, g, top)
                        with threadpool_limits(1, "blas"):
                            c0 = time.thread_time()
                            mem.add(new, f"cpu{rep}")
                            cpu1.append(time.thread_time() - c0)
                        del mem
                out.append({"dim": d, "items": n, "added": b, "dtype": dtype, "ms": 1e3 * float(np.median(times)),
                            "min_ms": 1e3 * float(np.min(times)), "merged_rows": int(np.median(merged)),
                            "cpu_1thread_ms": 1e3 * float(np.median(cpu1)) if cpu1 else None})
                c1 = f", 1-thread CPU {out[-1]['cpu_1thread_ms']:.1f} ms" if cpu1 else ""
                print(f"  update D={d} n={n} +{b:>3} items {dtype}: {out[-1]['ms']:7.1f} ms per memory (best "
                      f"{out[-1]['min_ms']:.1f}{c1}; {out[-1]['merged_rows']} stored items' reference changed)",
                      flush=True)
    pm_t = []
    for rep in range(3):
        pm = pose_memory(n)
        p, _ = synth_poses(episode_frames, 11)
        t0 = time.perf_counter()
        pm.add(p[:episode_frames // memory_rate_frames], f"new{rep}")
        pm_t.append(time.perf_counter() - t0)
    out.append({"dim": 7, "items": n, "added": episode_frames // memory_rate_frames, "dtype": "pose",
                "ms": 1e3 * float(np.median(pm_t)), "min_ms": 1e3 * float(np.min(pm_t)), "merged_rows": 0})
    print(f"  update pose n={n} +{episode_frames // memory_rate_frames} poses: {out[-1]['ms']:.1f} ms", flush=True)
    return out


def bench_builtin(reps: int) -> dict:
    import cv2

    from egoguide.workstation.guidance import create_encoder
    from egoguide.workstation.guidance.engine import _ImageSource

    enc = create_encoder("builtin")
    rng = np.random.default_rng(0)
    small = rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)
    img = cv2.resize(small, (640, 480), interpolation=cv2.INTER_CUBIC)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 85])
    jpg = buf.tobytes()
    batch = [img] * 16
    t = timeit(lambda: enc.encode(batch), reps)
    tj = timeit(lambda: enc.encode([_ImageSource(jpg).for_encoder(enc) for _ in range(16)]), reps)
    r = {"rgb_images_per_s": 16 / (t["p50_ms"] / 1e3), "jpeg_images_per_s": 16 / (tj["p50_ms"] / 1e3),
         "dim": enc.dim, "size": "640x480"}
    print(f"  builtin encoder 640x480: {r['rgb_images_per_s']:.0f} img/s from RGB, "
          f"{r['jpeg_images_per_s']:.0f} img/s from JPEG (reduced-size decode included)", flush=True)
    return r


def bench_round_trip(seconds: float = 6.0, rate_hz: float = 10.0) -> dict:
    """Frame leaves an 'edge' UDP socket -> the real workstation daemon (ingest, recorder, guidance
    service with the builtin encoder) -> Guidance back to the edge socket -> forwarded one more UDP hop
    to a 'headset' socket, all on loopback. Latency = headset arrival - frame send (one clock)."""
    import tempfile
    import threading

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "workstation" / "guidance"))
    from guidance_scenes import episode_frames, habitual_layout

    from egoguide.protocol import Guidance
    from egoguide.protocol.transport.udp import UdpTransport
    from egoguide.workstation.config import from_dict
    from egoguide.workstation.daemon import WorkstationDaemon
    from egoguide.workstation.guidance import EncoderSpec, GuidanceConfig
    from egoguide.workstation.guidance.service import GuidanceService

    with tempfile.TemporaryDirectory() as tmp:
        cfg = from_dict({"workstation": {"state_dir": tmp}, "ingest": {"urls": ["udp://?bind=127.0.0.1:0"]},
                         "session_log": {"enabled": False}})
        svc = GuidanceService(GuidanceConfig(encoders=[EncoderSpec("builtin")], rate_hz=rate_hz, min_items=5))
        daemon = WorkstationDaemon(cfg, consumers=[svc])
        daemon.start()
        stop = threading.Event()

        def loop():
            while not stop.is_set():
                daemon.step(0.01)

        th = threading.Thread(target=loop, daemon=True)
        th.start()
        edge = UdpTransport(peer=daemon.transports[0].local_addr, bind=("127.0.0.1", 0), sender="edge-1", clock="edge")
        headset = UdpTransport(bind=("127.0.0.1", 0), sender="headset", clock="headset")
        to_headset = UdpTransport(peer=headset.local_addr, bind=("127.0.0.1", 0), sender="edge-1", clock="edge")
        rng = np.random.default_rng(0)
        frames = [f for e in range(3) for f in episode_frames(habitual_layout(rng), (0.3, 0.2), seed=e,
                                                               recording=False, index0=1000 * e)]
        sent: dict[int, int] = {}
        lat: list[float] = []

        def receiver():
            while not stop.is_set():
                r = edge.recv(timeout=0.05)
                if r is not None and isinstance(r.msg, Guidance):
                    to_headset.send(r.msg)  # the edge forwards guidance to the headset
                h = headset.recv(timeout=0.0)
                while h is not None:
                    if isinstance(h.msg, Guidance) and h.msg.frame_index in sent:
                        lat.append((h.recv_t_ns - sent[h.msg.frame_index]) / 1e6)
                    h = headset.recv(timeout=0.0)

        rt = threading.Thread(target=receiver, daemon=True)
        rt.start()
        t_end = time.monotonic() + seconds
        i = 0
        while time.monotonic() < t_end:  # the edge sends at 20 Hz
            f = frames[i % len(frames)]
            f = type(f)(**{**f.__dict__, "index": i, "t_ns": time.monotonic_ns()})
            sent[i] = time.monotonic_ns()
            edge.send(f)
            i += 1
            time.sleep(0.05)
        time.sleep(0.3)
        stop.set()
        th.join()
        rt.join()
        daemon.stop()
        for t in (edge, headset, to_headset):
            t.close()
    a = np.array(lat) if lat else np.array([np.nan])
    r = {"frames_sent": i, "guidance_received": len(lat), "p50_ms": float(np.median(a)),
         "p99_ms": float(np.percentile(a, 99)), "rate_hz": rate_hz, "encoder": "builtin"}
    print(f"  round trip edge->workstation->edge->headset (loopback, builtin, {rate_hz:g} Hz): "
          f"{len(lat)} guidance for {i} frames, p50 {r['p50_ms']:.1f} ms, p99 {r['p99_ms']:.1f} ms", flush=True)
    return r


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="1k and 10k only (a few seconds)")
    ap.add_argument("--threads", type=int, default=int(os.environ["OMP_NUM_THREADS"]))
    args = ap.parse_args()
    import faiss
    import torch

    faiss.omp_set_num_threads(args.threads)
    torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    sizes = [1_000, 10_000] if args.quick else [1_000, 10_000, 100_000]
    print(f"guidance benchmark: {args.threads} threads, k={K}, 4 feature memories (2 views x 2 encoders) "
          f"+ pose memory", flush=True)
    bw = read_bandwidth_gbs()
    print(f"  memory read bandwidth: {bw:.1f} GB/s", flush=True)
    res: dict = {"threads": args.threads, "k": K, "read_bandwidth_gbs": bw, "cpus": os.cpu_count(),
                 "loadavg_start": os.getloadavg()[0]}
    print(f"  load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs (other processes share them)")
    res["scoring"] = bench_scoring(sizes, [384, 768], bw, reps=60)
    big = sizes[-1]
    res["half_and_approx"] = bench_half_and_approx(big, 384, reps=20) + bench_half_and_approx(big, 768, reps=20)
    res["update"] = bench_update(big, [384, 768], episode_frames=200, memory_rate_frames=10)
    res["builtin_encoder"] = bench_builtin(reps=10)
    try:
        res["round_trip"] = bench_round_trip()
    except Exception as e:  # noqa: BLE001 - the daemon is another part; report, do not hide the rest
        print(f"  round trip: not measured ({e})", flush=True)
        res["round_trip"] = {"error": str(e)}
    res["seconds"] = time.perf_counter() - t0
    res["loadavg_end"] = os.getloadavg()[0]
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(res, indent=1))

    print()
    print("scoring one frame (4 feature memories + pose; wall: 2 threads, medians; CPU: 1 thread, CPU time)")
    print(f"{'D':>4} {'items':>7} | {'ours ms':>8} {'faiss ms':>9} {'ratio':>6} {'goal':>5} | {'best ours':>9} "
          f"{'best faiss':>10} | {'CPU ours':>8} {'CPU faiss':>9} | {'pose ms':>7} | {'reads MB':>8} "
          f"{'bw bound ms':>11}")
    for r in res["scoring"]:
        ok = "ok" if r["ratio_vs_faiss"] <= 1.5 and (r["items"] != 10_000 or r["ours_ms"] <= 20) else "MISS"
        bound = f"{r['bandwidth_bound_ms']:>11.1f}" if r["bandwidth_bound_ms"] else f"{'(cached)':>11}"
        print(f"{r['dim']:>4} {r['items']:>7} | {r['ours_ms']:>8.2f} {r['faiss_flat_ms']:>9.2f} "
              f"{r['ratio_vs_faiss']:>6.2f} {ok:>5} | {r['ours_min_ms']:>9.2f} {r['faiss_min_ms']:>10.2f} | "
              f"{r['ours_cpu1_ms']:>8.2f} {r['faiss_cpu1_ms']:>9.2f} | {r['pose_ms']:>7.2f} | {r['read_mb']:>8.0f} "
              f"{bound}")
    print()
    print(f"{'update at ' + str(big) + ' items':<28} {'added':>5} {'ms/memory':>10} {'best':>7} {'1-thr CPU':>9} "
          f"{'merged':>7}")
    for r in res["update"]:
        c1 = f"{r['cpu_1thread_ms']:>9.1f}" if r.get("cpu_1thread_ms") else f"{'':>9}"
        print(f"  D={r['dim']:<4} {r['dtype']:<18} {r['added']:>5} {r['ms']:>10.1f} {r['min_ms']:>7.1f} {c1} "
              f"{r['merged_rows']:>7}")
    upd = {(r["dim"], r["added"], r["dtype"]): r["ms"] for r in res["update"]}
    pose_ms = res["update"][-1]["ms"]
    for d in (384, 768):
        for b in (20, 200):
            tot = 4 * upd[(d, b, "float32")] + pose_ms  # medians
            res.setdefault("update_episode_total_ms", {})[f"D{d}_{b}items"] = tot
            print(f"  whole episode, 4 memories D={d} + pose, +{b} items: {tot:.0f} ms"
                  + ("  (200 frames downsampled to the default 2 Hz)" if b == 20 else "  (every frame)"))
    RESULTS.write_text(json.dumps(res, indent=1))
    print(f"\nwritten {RESULTS} in {res['seconds']:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
