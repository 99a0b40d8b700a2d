"""``egoguide replay SESSION_LOG``: feed a recorded session through the real ingest, recorder, store and
filters — at the recorded pace (``--speed 1``), faster (``--speed 4``) or as fast as possible
(``--fast``). Time inside the pipeline is the log's own (each event's timestamp), so silence timeouts
and every other decision come out as they did live, whatever the playback speed.

What the session was comes from the log itself (its ``EGOGUIDE_SESSION`` notes, ``sessionlog.py``):
the recorder's settings (scene, operator, per-rig overrides, timeouts), the filters (unless
``filters_from_log=False``: the CLI's ``--config`` brings its own to re-filter a session), the
tool-point calibration in force (unless the config names one: a newer calibration applied to an old
session), and each episode's guided flag as the live recorder decided it. A log written before the
notes existed replays with the config's settings, unguided.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from egoguide.common.config import ConfigError
from egoguide.common.config import from_dict as config_from_dict
from egoguide.protocol import EdgeFrame, ProtocolError, decode_envelope, load_key
from egoguide.workstation.config import WorkstationConfig
from egoguide.workstation.consumers import FrameConsumer
from egoguide.workstation.filters import FilterConfig
from egoguide.workstation.ingest import Ingest
from egoguide.workstation.recorder import Recorder, RecorderConfig
from egoguide.workstation.sessionlog import (
    SESSION_CHANNEL,
    SessionNotes,
    read_events,
    read_session_notes,
    session_files,
    session_name,
)
from egoguide.workstation.store import Store
from egoguide.workstation.toolpoint import ToolPoint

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
    settings: str = "config"  # "log": the session's own settings came from its notes


class _LoggedGuided(FrameConsumer):
    """Answers the recorder's "is this rig guided?" with what the live recorder decided for the
    episode that starts on the frame being handed in (the notes, keyed by rig and first index)."""

    name = "logged-guided"

    def __init__(self, notes: SessionNotes) -> None:
        self.notes = notes
        self.current: dict[str, int] = {}

    def offer_frame(self, rig: str, frame: EdgeFrame) -> None:
        pass

    def guided(self, rig: str) -> bool:
        ep = self.notes.episode(rig, self.current.get(rig, -1))
        return bool(ep.get("guided")) if ep else False


def _settings(cfg: WorkstationConfig, notes: SessionNotes, filters_from_log: bool
              ) -> tuple[RecorderConfig, FilterConfig, ToolPoint | None]:
    d = notes.session
    rec, filt, tool = cfg.recorder, cfg.filters, None
    r = d.get("recorder")
    if isinstance(r, dict):
        keep = {k: v for k, v in r.items() if k in RecorderConfig.__dataclass_fields__}
        if keep.get("guided") == "auto":
            keep["guided"] = None
        try:
            rec = config_from_dict(RecorderConfig, keep, table="recorder", file="session log")
        except ConfigError as e:
            log.warning("replay: the log's recorder settings are not usable (%s); using the config's", e)
    if filters_from_log and isinstance(d.get("filters"), dict):
        try:
            filt = config_from_dict(FilterConfig, d["filters"], table="filters", file="session log")
        except ConfigError as e:
            log.warning("replay: the log's filter settings are not usable (%s); using the config's", e)
    if isinstance(d.get("tool_calibration"), dict) and not (cfg.ingest.tool_calibration
                                                             or cfg.ingest.tool_calibrations):
        tool = ToolPoint.from_identities(d["tool_calibration"])
    return rec, filt, tool


def replay(path: str | Path, cfg: WorkstationConfig, *, speed: float = 1.0, fast: bool = False,
           session: str | None = None, store: Store | None = None,
           progress: Callable[[int], None] | None = None, use_log_settings: bool = True,
           filters_from_log: bool = True) -> ReplayResult:
    files = session_files(path)
    if not files or not all(f.exists() for f in files):
        raise FileNotFoundError(f"no session log at {path}")
    if not fast and speed <= 0:
        raise ValueError("--speed must be > 0 (or use --fast)")
    key = load_key(cfg.key_file) if cfg.key_file else None
    own_store = store is None
    store = store or Store(cfg.store_path, cfg.store)
    notes = read_session_notes(files) if use_log_settings else SessionNotes()
    rec_cfg, filters, tool = _settings(cfg, notes, filters_from_log)
    if tool is None:
        tool = ToolPoint.from_files(cfg.ingest.tool_calibration, cfg.ingest.tool_calibrations)
    logged: dict[str, Any] = notes.session.get("recorder") or {}
    sess = session or str(logged.get("session") or "") or cfg.recorder.session or session_name(files[0])
    guided = _LoggedGuided(notes)
    if notes.episodes:  # the live recorder's decision, episode by episode
        rec_cfg = replace(rec_cfg, guided=None)
    now: dict[str, Any] = {"ns": 0, "wall": 0.0}  # the log's time: ns (int) and wall (float)
    recorder = Recorder(store, replace(rec_cfg, session=sess), filters, consumers=[guided],
                        clock_ns=lambda: now["ns"], wall=lambda: now["wall"], background=True,
                        episode_meta=tool.episode_meta)
    ingest = Ingest(recorder, own_name=cfg.name, tool_point=tool)
    res = ReplayResult(files, sess, settings="log" if notes.session else "config")
    t_start = time.monotonic()
    first_us: int | None = None
    last_us = 0
    before = {r.id for r in store.catalog.episodes(finalized=False)}
    for ts_us, channel, data in read_events(files):
        res.events += 1
        if channel == SESSION_CHANNEL:
            continue  # read above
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
        if isinstance(env.msg, EdgeFrame):
            guided.current[env.sender] = int(env.msg.index)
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
