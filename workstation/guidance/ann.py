"""Optional approximate search (faiss) for very large feature memories.

Exact search reads every stored row per query, so at a few hundred thousand items it is bound by memory
bandwidth (see the benchmark). ``approx = "ivf"`` or ``"hnsw"`` in the config builds a faiss index over a
memory once it holds ``approx_min_items`` items and answers *query-time* k-NN from it; the leave-one-out
reference distribution is still updated exactly (one pass per accepted episode, not per frame). The
index keeps its own float32 copy of the rows (HNSW also its graph), so memory use roughly doubles.
Recall against exact search is measured by benchmarks/guidance.py. faiss is optional: ``pip install
faiss-cpu``.
"""

from __future__ import annotations

import logging
import math
from typing import Any

import numpy as np

log = logging.getLogger(__name__)


class ApproxIndex:
    def __init__(self, kind: str, dim: int, min_items: int = 200_000, *, nprobe: int = 16, hnsw_m: int = 32,
                 ef_search: int = 64, ef_construction: int = 40, train_iters: int = 10) -> None:
        try:
            import faiss
        except ImportError as e:
            raise RuntimeError("approximate search needs faiss: pip install faiss-cpu") from e
        if kind not in ("ivf", "hnsw"):
            raise ValueError("approx index kind must be 'ivf' or 'hnsw'")
        self.faiss = faiss
        self.kind, self.dim, self.min_items = kind, int(dim), int(min_items)
        self.nprobe, self.hnsw_m, self.ef_search = nprobe, hnsw_m, ef_search
        self.ef_construction, self.train_iters = ef_construction, train_iters
        self.index: Any = None
        self.count = 0

    @property
    def ready(self) -> bool:
        return self.index is not None

    def empty(self) -> ApproxIndex:
        return ApproxIndex(self.kind, self.dim, self.min_items, nprobe=self.nprobe, hnsw_m=self.hnsw_m,
                           ef_search=self.ef_search, ef_construction=self.ef_construction,
                           train_iters=self.train_iters)

    def describe(self) -> str:
        if self.kind == "ivf":
            nlist = getattr(self.index, "nlist", 0) if self.index is not None else 0
            return f"faiss IVF{nlist},Flat nprobe={self.nprobe}"
        return f"faiss HNSW{self.hnsw_m} efSearch={self.ef_search}"

    def build(self, rows: np.ndarray) -> None:
        faiss = self.faiss
        x = np.ascontiguousarray(rows, dtype=np.float32)
        if self.kind == "ivf":
            nlist = int(max(16, min(2 * math.sqrt(len(x)), len(x) // 39)))
            quant = faiss.IndexFlatIP(self.dim)
            index = faiss.IndexIVFFlat(quant, self.dim, nlist, faiss.METRIC_INNER_PRODUCT)
            index.cp.niter = self.train_iters
            # k-means on a sample (32 points per list): training cost stays seconds at 100k+ items
            sample = x if len(x) <= 32 * nlist else x[np.random.default_rng(0).choice(len(x), 32 * nlist, False)]
            index.train(sample)
            index.nprobe = self.nprobe
        else:
            index = faiss.IndexHNSWFlat(self.dim, self.hnsw_m, faiss.METRIC_INNER_PRODUCT)
            index.hnsw.efConstruction = self.ef_construction
            index.hnsw.efSearch = self.ef_search
        index.add(x)
        self.index, self.count = index, len(x)

    def add(self, rows: np.ndarray) -> None:
        self.index.add(np.ascontiguousarray(rows, dtype=np.float32))
        self.count += len(rows)

    def sync(self, mem: Any) -> None:
        """Bring the index up to the memory's rows (build it once the memory is large enough)."""
        n = mem.size
        if self.index is None:
            if n >= self.min_items:
                self.build(mem.rows.get(0, n).astype(np.float32))
                log.info("%s: built %s over %d items", mem.name, self.describe(), n)
            return
        if n > self.count:
            self.add(mem.rows.get(self.count, n).astype(np.float32))

    def search(self, queries: np.ndarray, k: int) -> np.ndarray:
        """(B, k) similarities of the approximate k nearest. A result faiss could not fill (too few
        candidates probed) counts as cosine -1, i.e. it can only make the state look more novel."""
        d, i = self.index.search(np.ascontiguousarray(queries, dtype=np.float32), k)
        d = d.astype(np.float32)
        d[i < 0] = -1.0  # too few candidates probed: count them as dissimilar (cosine floor)
        return d
