"""``egoguide replay SESSION_LOG``: feed a recorded session through the real ingest, recorder, store and
filters — at the recorded pace (``--speed 1``), faster (``--speed 4``) or as fast as possible
(``--fast``). Time inside the pipeline is the log's own (each event's timestamp), so silence timeouts
and every other decision come out as they did live, whatever the playback speed.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

from egoguide.protocol import ProtocolError, decode_envelope, load_key
from egoguide.workstation.config import WorkstationConfig
from egoguide.workstation.ingest import Ingest
from egoguide.workstation.recorder import Recorder
from egoguide.workstation.sessionlog import read_events, session_files, session_name
from egoguide.workstation.store import Store

log = logging.getLogger(__name__)


@dataclass
class ReplayResult:
    files: list[Path]
    session: str
    events: int = 0
    messages: int = 0
    bad: int = 0
    by_type: dict[str, int] = field(default_factory=dict)
    episodes: list[str] = field(default_factory=list)
    log_span_s: float = 0.0
    wall_s: float = 0.0


def replay(path: str | Path, cfg: WorkstationConfig, *, speed: float = 1.0, fast: bool = False,
           session: str | None = None, store: Store | None = None,
           progress: Callable[[int], None] | None = None) -> ReplayResult:
    files = session_files(path)
    if not files or not all(f.exists() for f in files):
        raise FileNotFoundError(f"no session log at {path}")
    if not fast and speed <= 0:
        raise ValueError("--speed must be > 0 (or use --fast)")
    key = load_key(cfg.key_file) if cfg.key_file else None
    own_store = store is None
    store = store or Store(cfg.store_path, cfg.store)
    sess = session or cfg.recorder.session or session_name(files[0])
    now = {"ns": 0, "wall": 0.0}
    recorder = Recorder(store, replace(cfg.recorder, session=sess), cfg.filters,
                        clock_ns=lambda: now["ns"], wall=lambda: now["wall"], background=True)
    ingest = Ingest(recorder, own_name=cfg.name)
    res = ReplayResult(files, sess)
    t_start = time.monotonic()
    first_us: int | None = None
    last_us = 0
    before = {r.id for r in store.catalog.episodes(finalized=False)}
    for ts_us, _channel, data in read_events(files):
        res.events += 1
        try:
            env = decode_envelope(data, key)
        except ProtocolError as e:
            res.bad += 1
            log.debug("replay: skipped a bad event: %s", e)
            continue
        if first_us is None:
            first_us = ts_us
        if not fast:
            due = t_start + (ts_us - first_us) / 1e6 / speed
            wait = due - time.monotonic()
            if wait > 0:
                time.sleep(wait)
        last_us = max(last_us, ts_us)
        now["ns"], now["wall"] = ts_us * 1000, ts_us / 1e6
        ingest.handle(env, now["ns"], now["wall"], log_it=False)
        res.messages += 1
        if progress is not None:
            progress(res.events)
    recorder.close("end_of_log")  # an episode still open when the log ends is kept, marked interrupted
    res.by_type = dict(ingest.stats.by_type)
    res.episodes = [r.id for r in store.catalog.episodes() if r.id not in before]
    res.log_span_s = (last_us - (first_us or last_us)) / 1e6
    res.wall_s = time.monotonic() - t_start
    if own_store:
        store.close()
    return res
