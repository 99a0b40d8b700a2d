"""k-NN memories with a leave-one-out reference distribution, kept up to date incrementally.

A memory holds items (unit feature vectors, or wrist poses) and answers, for a query q,

    s(q) = (1/k) · Σ_{j ∈ NN_k(q, M)} sim(q, m_j)                      (paper §3.2)

and turns s(q) into a novelty percentile against the memory's own distribution: every stored item i has
a reference value r_i, the same mean-of-k-nearest similarity computed with i left out, and

    novelty(q) = 100 · ( #{i : r_i > s(q)} + ½ · #{i : r_i = s(q)} ) / #{i : r_i defined}

i.e. the share of stored states that are more redundant than the query (higher = more novel, 0..100).
With ``loo = "episode"`` (default) the whole episode of i is left out, not just i: consecutive frames of
one episode are near duplicates, so a plain leave-one-out would measure "similarity to my own neighbours
in time" and make every live state look novel. Leaving the episode out measures what a live state also
faces: similarity to *other* demonstrations. ``loo = "item"`` is the literal variant.

Incremental update (``add``: b new items into a memory of n):
1. the b×n similarities S between new and stored items are computed in row chunks (one matrix product
   per chunk; same-episode pairs masked in episode mode);
2. stored item i keeps its k best similarities ``top[i]`` (values only) and their minimum ``kth[i]``; a
   new item can only raise r_i if max_j S[j, i] > kth[i], so only those columns are merged
   (concatenate k + b values, partial sort) — typically a small fraction;
3. each new item's k best come from per-chunk partial sorts of its row of S plus the b×b block among
   the new items (diagonal, and same-episode pairs in episode mode, excluded);
4. r changes only for the merged rows and the new rows; the sorted reference array is rebuilt with one
   ``np.sort`` of n + b floats.
Cost: O(b·n·D) for the products (the dominant term: one pass over the stored rows), O(b·n) for the
maxima and partial sorts, O(h·(k+b)) for the h merged rows, O(n log n) for the sort (~0.5 ms at 100k).
The result equals a from-scratch computation (tested against brute force).

Concurrency: one writer (``add``/``save``), any number of readers. Rows are appended past the
published count and the count/reference are published last as one tuple, so a reader never sees a
half-added episode and never waits for a writer.
"""

from __future__ import annotations

import abc
import contextlib
import json
import logging
import os
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

FORMAT = 1
_CHUNK_ELEMS = 1 << 20  # similarities computed per chunk (b × rows): 4 MB temporaries at most


# A single-query search over a small memory is a GEMV of a few MB: multi-threaded BLAS gains nothing
# there, and when the cores are busy (encoders, ingest, other processes) its spinning worker threads turn
# a 0.1 ms product into tens of milliseconds (measured: benchmarks/guidance.py). Such searches run on one
# BLAS thread; large ones keep the pool, where it buys bandwidth.
_SMALL_SEARCH_ELEMS = 8 << 20
try:
    from threadpoolctl import ThreadpoolController

    _POOLS: Any = ThreadpoolController()
except Exception:  # noqa: BLE001 - optional: without it searches simply use the default pool
    _POOLS = None


def _blas_threads_for(elems: int) -> Any:
    if _POOLS is None or elems >= _SMALL_SEARCH_ELEMS:
        return contextlib.nullcontext()
    return _POOLS.limit(limits=1, user_api="blas")


class MemoryFormatError(RuntimeError):
    """A saved memory is missing, inconsistent or from another encoder/configuration."""


# --- row storage -----------------------------------------------------------------------------------
class RowStore(abc.ABC):
    """Append-only rows in a preallocated buffer whose capacity doubles. One writer."""

    kind = ""
    width = 0
    dtype_name = "float32"

    def __init__(self, capacity: int = 1024) -> None:
        self.count = 0  # rows written (the memory publishes how many readers may use)
        self.capacity = max(16, int(capacity))

    @abc.abstractmethod
    def append(self, rows: np.ndarray) -> None: ...

    @abc.abstractmethod
    def sims(self, queries: Any, start: int, stop: int) -> np.ndarray:
        """Similarities (len(queries), stop - start) float32 between queries and rows[start:stop]."""

    @abc.abstractmethod
    def prepare(self, items: np.ndarray) -> Any:
        """Validated queries in the form ``sims`` takes."""

    @abc.abstractmethod
    def get(self, start: int, stop: int) -> np.ndarray:
        """Rows as stored-precision numpy (for saving)."""

    def nbytes(self) -> int:
        return self.count * self.width * np.dtype(self.dtype_name).itemsize

    def params(self) -> dict[str, Any]:
        return {}

    @abc.abstractmethod
    def empty(self) -> RowStore:
        """A new, empty store with the same settings."""

    def _grow_to(self, need: int) -> int:
        cap = self.capacity
        while cap < need:
            cap *= 2
        return cap


class NumpyFeatureRows(RowStore):
    """float32 rows in numpy; sims are dot products (cosine for unit rows), one BLAS call per chunk."""

    kind = "feature"

    def __init__(self, dim: int, capacity: int = 1024) -> None:
        super().__init__(capacity)
        self.width = int(dim)
        self._buf = np.zeros((self.capacity, self.width), np.float32)

    def prepare(self, items: np.ndarray) -> np.ndarray:
        q = np.asarray(items, dtype=np.float32)
        if q.ndim == 1:
            q = q[None]
        if q.ndim != 2 or q.shape[1] != self.width:
            raise ValueError(f"features must be (B, {self.width}), got {q.shape}")
        if not np.all(np.isfinite(q)):
            raise ValueError("features contain NaN or infinity")
        return np.ascontiguousarray(q)

    def append(self, rows: np.ndarray) -> None:
        rows = self.prepare(rows)
        need = self.count + len(rows)
        if need > self.capacity:
            cap = self._grow_to(need)
            buf = np.zeros((cap, self.width), np.float32)
            buf[:self.count] = self._buf[:self.count]
            self._buf, self.capacity = buf, cap  # readers holding the old buffer still see valid rows
        self._buf[self.count:need] = rows
        self.count = need

    def sims(self, queries: np.ndarray, start: int, stop: int) -> np.ndarray:
        buf = self._buf
        return queries @ buf[start:stop].T

    def get(self, start: int, stop: int) -> np.ndarray:
        return self._buf[start:stop].copy()

    def empty(self) -> NumpyFeatureRows:
        return NumpyFeatureRows(self.width)


class TorchFeatureRows(RowStore):
    """Rows in a torch tensor: float16 storage (half the RAM) and/or on a CUDA device."""

    kind = "feature"

    def __init__(self, dim: int, dtype: str = "float16", device: str = "cpu", capacity: int = 1024) -> None:
        import torch

        super().__init__(capacity)
        self.torch = torch
        self.width = int(dim)
        self.dtype_name = dtype
        self.tdtype = getattr(torch, dtype)
        self.device = torch.device(device)
        self._buf = torch.zeros((self.capacity, self.width), dtype=self.tdtype, device=self.device)

    def prepare(self, items: np.ndarray) -> Any:
        q = NumpyFeatureRows.prepare(self, items)  # type: ignore[arg-type]  # its checks, on self's width and dtype: not a subclass
        return self.torch.from_numpy(q).to(self.device, self.tdtype)

    def append(self, rows: np.ndarray) -> None:
        t = self.prepare(rows)
        need = self.count + len(t)
        if need > self.capacity:
            cap = self._grow_to(need)
            buf = self.torch.zeros((cap, self.width), dtype=self.tdtype, device=self.device)
            buf[:self.count] = self._buf[:self.count]
            self._buf, self.capacity = buf, cap
        self._buf[self.count:need] = t
        self.count = need

    def sims(self, queries: Any, start: int, stop: int) -> np.ndarray:
        buf = self._buf
        with self.torch.inference_mode():
            s = self.torch.mm(queries, buf[start:stop].T)
        return s.float().cpu().numpy()

    def get(self, start: int, stop: int) -> np.ndarray:
        return self._buf[start:stop].cpu().numpy().copy()

    def empty(self) -> TorchFeatureRows:
        return TorchFeatureRows(self.width, self.dtype_name, str(self.device))


# --- the memory ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class MemoryScore:
    name: str
    size: int  # items stored
    reference: int  # items with a defined leave-one-out value (the percentile's denominator)
    similarity: float | None
    novelty: float | None  # 0..100, higher = more novel; None when the memory cannot score yet
    status: str  # "ok" or why there is no number


@dataclass
class AddStats:
    added: int = 0
    merged: int = 0  # stored items whose reference value changed
    seconds: float = 0.0


@dataclass(frozen=True)
class _Snapshot:
    n: int
    reference: np.ndarray  # sorted defined LOO values
    groups: int


def topk_rows(a: np.ndarray, k: int) -> np.ndarray:
    """The k largest values of each row (unordered), padded with -inf when a row is shorter."""
    m = a.shape[1]
    if m == k:
        return a
    if m < k:
        pad = np.full((a.shape[0], k - m), -np.inf, dtype=a.dtype)
        return np.concatenate([a, pad], axis=1)
    return np.partition(a, m - k, axis=1)[:, m - k:]


def percentiles(reference: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Novelty in 0..100 of similarities ``s`` against the sorted reference values (ties count half)."""
    m = len(reference)
    lo = np.searchsorted(reference, s, side="left")
    hi = np.searchsorted(reference, s, side="right")
    return 100.0 * ((m - hi) + 0.5 * (hi - lo)) / m


@dataclass
class KnnMemory:
    """Mean-of-k-nearest similarity memory with an incremental leave-one-out reference distribution."""

    rows: RowStore
    k: int = 10
    min_items: int = 20
    loo: str = "episode"
    name: str = ""
    params: dict[str, Any] = field(default_factory=dict)  # saved with it (e.g. the encoder fingerprint)

    def __post_init__(self) -> None:
        if self.loo not in ("episode", "item"):
            raise ValueError("loo must be 'episode' or 'item'")
        cap = self.rows.capacity
        self._top = np.full((cap, self.k), -np.inf, np.float32)
        self._kth = np.full(cap, -np.inf, np.float32)
        self._loo = np.full(cap, np.nan, np.float32)
        self._groups = np.zeros(cap, np.int32)
        self.group_names: list[str] = []
        self._group_ids: dict[str, int] = {}
        self._snap = _Snapshot(0, np.zeros(0, np.float32), 0)
        self._saved_rows = 0
        self._gen = 0
        self._write_lock = threading.Lock()  # serialises writers; readers never take it
        self.approx: Any = None  # optional ApproxIndex for query search (ann.py)

    # -- reading -------------------------------------------------------------------------------
    @property
    def size(self) -> int:
        return self._snap.n

    @property
    def reference_size(self) -> int:
        return len(self._snap.reference)

    def reference(self) -> np.ndarray:
        """Sorted defined leave-one-out values (a copy-free, read-only snapshot)."""
        return self._snap.reference

    def loo_values(self) -> np.ndarray:
        """Leave-one-out value per stored item (NaN where fewer than k eligible neighbours exist)."""
        return self._loo[:self._snap.n].copy()

    def groups(self) -> list[str]:
        return list(self.group_names)

    def status(self) -> str:
        snap = self._snap
        if snap.n < self.k:
            return f"{self.name}: {snap.n} items, needs at least k={self.k}"
        if len(snap.reference) < self.min_items:
            extra = (" in other episodes" if self.loo == "episode" else "")
            return (f"{self.name}: {snap.n} items in {snap.groups} episode(s), only {len(snap.reference)} "
                    f"with {self.k} neighbours{extra}; needs {self.min_items}")
        return "ok"

    def similarity(self, queries: np.ndarray, n: int | None = None) -> np.ndarray:
        """Mean similarity of each query to its k nearest stored items, (B,) float32."""
        if n is None:
            n = self._snap.n
        q = self.rows.prepare(queries)
        b = len(q)
        if n < self.k:
            raise ValueError(f"{self.name}: {n} items < k={self.k}")
        if self.approx is not None and self.approx.ready and n == self.approx.count:
            return self.approx.search(np.asarray(queries, np.float32).reshape(b, -1), self.k).mean(axis=1)
        best = np.full((b, self.k), -np.inf, np.float32)
        step = max(4096, _CHUNK_ELEMS // max(b, 1))
        with _blas_threads_for(b * n * self.rows.width):
            for s in range(0, n, step):
                e = min(n, s + step)
                part = topk_rows(self.rows.sims(q, s, e), self.k)
                best = part if s == 0 else topk_rows(np.concatenate([best, part], axis=1), self.k)
        return best.mean(axis=1, dtype=np.float64).astype(np.float32)

    def score(self, query: np.ndarray) -> MemoryScore:
        snap = self._snap
        st = self.status()
        if st != "ok":
            return MemoryScore(self.name, snap.n, len(snap.reference), None, None, st)
        s = float(self.similarity(query, snap.n)[0])
        nov = float(percentiles(snap.reference, np.array([s], np.float32))[0])
        return MemoryScore(self.name, snap.n, len(snap.reference), s, nov, "ok")

    def novelty(self, queries: np.ndarray) -> np.ndarray | None:
        """Novelty percentiles (B,) of several queries, or None when the memory cannot score yet."""
        snap = self._snap
        if self.status() != "ok":
            return None
        return percentiles(snap.reference, self.similarity(queries, snap.n))

    # -- writing -------------------------------------------------------------------------------
    def _group_index(self, name: str) -> tuple[int, bool]:
        gid = self._group_ids.get(name)
        if gid is not None:
            return gid, True
        gid = len(self.group_names)
        self.group_names.append(name)
        self._group_ids[name] = gid
        return gid, False

    def _ensure_capacity(self, need: int) -> None:
        cap = len(self._top)
        if need <= cap:
            return
        while cap < need:
            cap *= 2
        for attr, fill in (("_top", -np.inf), ("_kth", -np.inf), ("_loo", np.nan), ("_groups", 0)):
            old = getattr(self, attr)
            new = np.full((cap,) + old.shape[1:], fill, old.dtype)
            new[:len(old)] = old
            setattr(self, attr, new)

    def add(self, items: np.ndarray, groups: str | Sequence[str]) -> AddStats:
        """Add items (B, width) belonging to episode(s) ``groups`` (one name, or one per item)."""
        with self._write_lock:
            return self._add(items, groups)

    def _add(self, items: np.ndarray, groups: str | Sequence[str]) -> AddStats:
        t0 = time.perf_counter()
        q = self.rows.prepare(items)
        b = len(q)
        if b == 0:
            return AddStats()
        names = [groups] * b if isinstance(groups, str) else list(groups)
        if len(names) != b:
            raise ValueError("one group name per item, or a single name")
        gids = np.empty(b, np.int32)
        seen_before = False
        for i, nm in enumerate(names):
            gids[i], old = self._group_index(str(nm))
            seen_before |= old
        n = self.rows.count
        k = self.k
        self._ensure_capacity(n + b)
        mask_groups = self.loo == "episode" and seen_before
        new_top = np.full((b, k), -np.inf, np.float32)
        merged_rows: list[np.ndarray] = []
        step = max(1024, _CHUNK_ELEMS // b)
        for s in range(0, n, step):
            e = min(n, s + step)
            S = self.rows.sims(q, s, e)  # (b, c)
            if mask_groups:
                S[gids[:, None] == self._groups[None, s:e]] = -np.inf
            # stored items whose k-th best is beaten by some new item
            hit = np.nonzero(S.max(axis=0) > self._kth[s:e])[0]
            if hit.size:
                rows = s + hit
                top = topk_rows(np.concatenate([self._top[rows], S[:, hit].T], axis=1), k)
                self._top[rows] = top
                self._kth[rows] = top.min(axis=1)
                merged_rows.append(rows)
            new_top = topk_rows(np.concatenate([new_top, topk_rows(S, k)], axis=1), k)
        # among the new items themselves
        self.rows.append(np.asarray(items).reshape(b, -1))
        W = self.rows.sims(q, n, n + b)
        np.fill_diagonal(W, -np.inf)
        if self.loo == "episode":
            W[gids[:, None] == gids[None, :]] = -np.inf
        new_top = topk_rows(np.concatenate([new_top, W], axis=1), k)
        self._top[n:n + b] = new_top
        self._kth[n:n + b] = new_top.min(axis=1)
        self._groups[n:n + b] = gids
        touched = np.concatenate(merged_rows + [np.arange(n, n + b)])
        top = self._top[touched]
        ok = np.isfinite(top).all(axis=1)
        self._loo[touched] = np.where(ok, top.mean(axis=1, dtype=np.float64), np.nan).astype(np.float32)
        self._publish(n + b)
        if self.approx is not None:
            self.approx.sync(self)
        merged = int(sum(len(r) for r in merged_rows))
        return AddStats(b, merged, time.perf_counter() - t0)

    def _publish(self, n: int) -> None:
        v = self._loo[:n]
        ref = np.sort(v[~np.isnan(v)])
        ref.flags.writeable = False
        self._snap = _Snapshot(n, ref, len(self.group_names))

    def clear(self) -> None:
        with self._write_lock:
            self.rows = self.rows.empty()
            approx, self.approx = self.approx, None
            lock = self._write_lock
            self.__post_init__()
            self._write_lock = lock
            if approx is not None:
                self.approx = approx.empty()

    # -- persistence ---------------------------------------------------------------------------
    def meta(self) -> dict[str, Any]:
        return {"format": FORMAT, "name": self.name, "kind": self.rows.kind, "width": self.rows.width,
                "dtype": self.rows.dtype_name, "k": self.k, "loo": self.loo, "min_items": self.min_items,
                "n": self._snap.n, "gen": self._gen, "groups": list(self.group_names),
                "params": self.params, "rows_params": self.rows.params()}

    def save(self, folder: str | Path) -> None:
        """Crash-safe save: rows are appended to ``rows.bin``; the k-best table goes to a new generation
        file; ``meta.json`` (written last, atomically) names the row count and generation in force."""
        with self._write_lock:
            folder = Path(folder)
            folder.mkdir(parents=True, exist_ok=True)
            n = self._snap.n
            itemsize = np.dtype(self.rows.dtype_name).itemsize * self.rows.width
            rows_path = folder / "rows.bin"
            if self._saved_rows == 0 and rows_path.exists() and not (folder / "meta.json").exists():
                rows_path.unlink()
            with open(rows_path, "ab+") as fh:
                fh.truncate(self._saved_rows * itemsize)  # drop a torn tail from an interrupted save
                fh.seek(self._saved_rows * itemsize)
                for s in range(self._saved_rows, n, 65536):
                    part = self.rows.get(s, min(n, s + 65536)).astype(self.rows.dtype_name, copy=False)
                    fh.write(np.ascontiguousarray(part).tobytes())
                fh.flush()
                os.fsync(fh.fileno())
            gen = self._gen + 1
            state = folder / f"state-{gen}.npz"
            tmp = folder / f".state-{gen}.npz.tmp"
            with open(tmp, "wb") as fh:
                np.savez(fh, top=self._top[:n], groups=self._groups[:n])
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, state)
            self._gen = gen
            self._saved_rows = n
            _atomic_json(folder / "meta.json", self.meta())
            for old in folder.glob("state-*.npz"):
                if old != state:
                    old.unlink(missing_ok=True)

    @classmethod
    def load(cls, folder: str | Path, rows: RowStore, *, expect: dict[str, Any] | None = None) -> KnnMemory:
        """Load a saved memory into the (empty) ``rows`` store. ``expect`` lists meta values that must
        match (k, loo, width, params such as the encoder fingerprint); a mismatch raises MemoryFormatError."""
        folder = Path(folder)
        try:
            meta = json.loads((folder / "meta.json").read_text())
        except (OSError, ValueError) as e:
            raise MemoryFormatError(f"{folder}: no readable meta.json ({e})") from None
        if meta.get("format") != FORMAT:
            raise MemoryFormatError(f"{folder}: memory format {meta.get('format')} (this version reads {FORMAT})")
        for key, want in (expect or {}).items():
            have = meta.get(key) if key != "params" else meta.get("params", {})
            if key == "params":
                bad = {pk: (have.get(pk), pv) for pk, pv in want.items() if have.get(pk) != pv}
                if bad:
                    raise MemoryFormatError(f"{folder}: saved with different settings {bad} (saved, now)")
            elif have != want:
                raise MemoryFormatError(f"{folder}: saved with {key}={have!r}, configured {want!r}")
        if meta["width"] != rows.width or meta["dtype"] != rows.dtype_name:
            raise MemoryFormatError(f"{folder}: rows {meta['width']}×{meta['dtype']}, store is "
                                    f"{rows.width}×{rows.dtype_name}")
        n = int(meta["n"])
        dt = np.dtype(meta["dtype"])
        raw = np.fromfile(folder / "rows.bin", dtype=dt, count=n * rows.width)
        if raw.size != n * rows.width:
            raise MemoryFormatError(f"{folder}: rows.bin holds {raw.size // max(rows.width, 1)} rows, meta says {n}")
        try:
            with np.load(folder / f"state-{meta['gen']}.npz") as z:
                top, groups = z["top"], z["groups"]
        except (OSError, KeyError, ValueError) as e:
            raise MemoryFormatError(f"{folder}: state file for generation {meta['gen']} unreadable ({e})") from None
        if top.shape != (n, meta["k"]) or groups.shape != (n,):
            raise MemoryFormatError(f"{folder}: state arrays do not match {n} rows")
        mem = cls(rows=rows, k=int(meta["k"]), min_items=int(meta.get("min_items", 20)), loo=meta["loo"],
                  name=meta.get("name", ""), params=dict(meta.get("params", {})))
        if n:
            rows.append(raw.reshape(n, rows.width))
        mem._ensure_capacity(n)
        mem._top[:n] = top
        mem._kth[:n] = top.min(axis=1)
        mem._groups[:n] = groups
        mem.group_names = list(meta["groups"])
        mem._group_ids = {g: i for i, g in enumerate(mem.group_names)}
        ok = np.isfinite(top).all(axis=1)
        mem._loo[:n] = np.where(ok, top.mean(axis=1, dtype=np.float64), np.nan).astype(np.float32)
        mem._gen, mem._saved_rows = int(meta["gen"]), n
        mem._publish(n)
        return mem


def _atomic_json(path: Path, obj: Any) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "w") as fh:
        json.dump(obj, fh)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    fd = os.open(path.parent, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def make_feature_rows(dim: int, storage_dtype: str = "float32", device: str = "cpu",
                      capacity: int = 1024) -> RowStore:
    """float32 on the CPU uses numpy (fastest there); float16 or a CUDA device use torch."""
    if storage_dtype == "float32" and device == "cpu":
        return NumpyFeatureRows(dim, capacity)
    return TorchFeatureRows(dim, storage_dtype, device, capacity)


def feature_memory(dim: int, *, k: int = 10, min_items: int = 20, loo: str = "episode", name: str = "",
                   storage_dtype: str = "float32", device: str = "cpu", params: dict[str, Any] | None = None,
                   capacity: int = 1024) -> KnnMemory:
    return KnnMemory(make_feature_rows(dim, storage_dtype, device, capacity), k=k, min_items=min_items, loo=loo,
                     name=name, params=dict(params or {}))
