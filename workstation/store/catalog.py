"""The SQLite catalog: one row per episode, with versioned schema migrations.

The schema version is SQLite's ``user_version``; ``MIGRATIONS[i]`` takes a database from version i
to i + 1 inside one transaction, so an interrupted upgrade leaves the old version intact. A catalog
newer than this code is refused rather than guessed at.

WAL mode lets other processes (the dashboard, ``egoguide dataset ...``) read while the daemon writes.
"""

from __future__ import annotations

import json
import sqlite3
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

# Version i -> i+1. Never edit a released entry: append a new one.
MIGRATIONS: list[str] = [
    # 1: episodes and sessions
    """
    CREATE TABLE episodes (
        id TEXT PRIMARY KEY,
        rig TEXT NOT NULL DEFAULT '',
        task TEXT NOT NULL DEFAULT '',
        session TEXT NOT NULL DEFAULT '',
        scene TEXT NOT NULL DEFAULT '',
        operator TEXT NOT NULL DEFAULT '',
        partial INTEGER NOT NULL DEFAULT 0,
        status TEXT NOT NULL DEFAULT 'recording',   -- recording | pending | accepted | rejected
        reasons TEXT NOT NULL DEFAULT '[]',         -- JSON list of {code, detail, frames}
        end_reason TEXT NOT NULL DEFAULT '',        -- stopped | interrupted | disk_full | shutdown | ...
        interrupted INTEGER NOT NULL DEFAULT 0,
        recovered INTEGER NOT NULL DEFAULT 0,
        note TEXT NOT NULL DEFAULT '',
        frames INTEGER NOT NULL DEFAULT 0,
        duration_s REAL NOT NULL DEFAULT 0,
        first_t_ns INTEGER,
        last_t_ns INTEGER,
        started_at REAL,                            -- unix seconds, workstation clock
        ended_at REAL,
        path TEXT NOT NULL DEFAULT '',              -- relative to the store root
        bytes INTEGER NOT NULL DEFAULT 0,
        sha256 TEXT NOT NULL DEFAULT '',
        filter_config TEXT NOT NULL DEFAULT '',     -- JSON of the thresholds of the last decision
        filtered_at REAL
    );
    CREATE INDEX episodes_task ON episodes(task, status);
    CREATE INDEX episodes_session ON episodes(session);
    CREATE TABLE sessions (
        id TEXT PRIMARY KEY,
        started_at REAL,
        host TEXT NOT NULL DEFAULT '',
        config TEXT NOT NULL DEFAULT '{}'
    );
    """,
    # 2: guidance (filled in by the guidance service) and the memory's downsampled frames
    """
    ALTER TABLE episodes ADD COLUMN guided INTEGER NOT NULL DEFAULT 0;
    ALTER TABLE episodes ADD COLUMN novelty_wrist REAL;
    ALTER TABLE episodes ADD COLUMN novelty_head REAL;
    ALTER TABLE episodes ADD COLUMN novelty_pose REAL;
    ALTER TABLE episodes ADD COLUMN memory_frames INTEGER NOT NULL DEFAULT 0;
    CREATE INDEX episodes_guided ON episodes(guided, task);
    """,
    # 3: how the episode started: 'pressed' (the recorder saw recording go on), 'joined' (it came in
    # on a recording already under way: a daemon restart, an edge back after the silence timeout or
    # restarted, a recording cut at max_episode_s and going on), '' (catalogued before this column)
    """
    ALTER TABLE episodes ADD COLUMN start TEXT NOT NULL DEFAULT '';
    """,
    # 4: the hand-eye calibration the wrist pose was made with (JSON: sha256, created, path, T of
    # handeye.json; '{}' or '' = none, the wrist pose is the Quest controller's; workstation/toolpoint.py)
    """
    ALTER TABLE episodes ADD COLUMN tool_calibration TEXT NOT NULL DEFAULT '';
    """,
]
SCHEMA_VERSION = len(MIGRATIONS)


class CatalogError(RuntimeError):
    pass


@dataclass(frozen=True)
class EpisodeRow:
    id: str
    rig: str
    task: str
    session: str
    scene: str
    operator: str
    partial: bool
    guided: bool
    status: str
    reasons: list[dict[str, Any]]
    end_reason: str
    interrupted: bool
    recovered: bool
    note: str
    frames: int
    duration_s: float
    first_t_ns: int | None
    last_t_ns: int | None
    started_at: float | None
    ended_at: float | None
    path: str
    bytes: int
    sha256: str
    filter_config: dict[str, Any] = field(default_factory=dict)
    filtered_at: float | None = None
    novelty_wrist: float | None = None
    novelty_head: float | None = None
    novelty_pose: float | None = None
    memory_frames: int = 0
    start: str = ""  # pressed | joined | "" (before schema 3)
    tool_calibration: dict[str, Any] = field(default_factory=dict)  # {} = wrist pose is the controller's

    @property
    def fragment(self) -> bool:
        """The recorder did not see this episode start: it holds the rest of a demonstration, not a
        whole one (nor a deliberate partial one)."""
        return self.start == "joined"

    @property
    def accepted(self) -> bool | None:
        return True if self.status == "accepted" else False if self.status == "rejected" else None

    @property
    def novelty_at_start(self) -> dict[str, float | None] | None:
        if self.novelty_wrist is None and self.novelty_head is None and self.novelty_pose is None:
            return None
        return {"wrist": self.novelty_wrist, "head": self.novelty_head, "pose": self.novelty_pose}

    @property
    def reason_codes(self) -> list[str]:
        return [r.get("code", "") for r in self.reasons]


_BOOL = {"partial", "guided", "interrupted", "recovered"}
_JSON = {"reasons": list, "filter_config": dict, "tool_calibration": dict}
_COLUMNS = [f for f in EpisodeRow.__dataclass_fields__]


_DEFAULTS = {k: f.default for k, f in EpisodeRow.__dataclass_fields__.items()}


def _row(r: sqlite3.Row) -> EpisodeRow:
    kw: dict[str, Any] = {}
    have = set(r.keys())
    for k in _COLUMNS:
        if k not in have:  # a column of a later schema, in an older catalog opened read-only
            kw[k] = _DEFAULTS[k] if k not in _JSON else _JSON[k]()
            continue
        v = r[k]
        if k in _BOOL:
            v = bool(v)
        elif k in _JSON:
            v = json.loads(v) if v else _JSON[k]()
        kw[k] = v
    return EpisodeRow(**kw)


class Catalog:
    """Thread-safe access to ``catalog.sqlite``. Every write is its own short transaction."""

    def __init__(self, path: str | Path, readonly: bool = False) -> None:
        self.path = Path(path)
        self._lock = threading.RLock()
        if readonly:
            self.db = sqlite3.connect(f"file:{self.path}?mode=ro", uri=True, check_same_thread=False,
                                      timeout=10)
        else:
            self.db = sqlite3.connect(self.path, check_same_thread=False, timeout=10, isolation_level=None)
        self.db.row_factory = sqlite3.Row
        if not readonly:
            self.db.execute("PRAGMA journal_mode=WAL")
            self.db.execute("PRAGMA synchronous=FULL")
            self.migrate()
        else:
            v = self.version
            # An older catalog reads as is (its missing columns read as their defaults: every
            # migration only adds columns with one), so a reader need not upgrade a store it
            # may not write; a newer one is refused.
            if v > SCHEMA_VERSION or v < 1:
                raise CatalogError(f"catalog {self.path} is at schema {v}, this code reads 1..{SCHEMA_VERSION}"
                                   + ("; upgrade egoguide to read it" if v > SCHEMA_VERSION else ""))

    @property
    def version(self) -> int:
        return int(self.db.execute("PRAGMA user_version").fetchone()[0])

    def migrate(self, target: int = SCHEMA_VERSION) -> int:
        """Apply the migrations from the current version up to ``target``; returns the new version."""
        with self._lock:
            v = self.version
            if v > SCHEMA_VERSION:
                raise CatalogError(f"catalog {self.path} has schema version {v}, newer than this egoguide "
                                   f"({SCHEMA_VERSION}); upgrade egoguide to read it")
            while v < target:
                script = MIGRATIONS[v]
                self.db.execute("BEGIN IMMEDIATE")
                try:
                    for stmt in _statements(script):
                        self.db.execute(stmt)
                    self.db.execute(f"PRAGMA user_version = {v + 1}")
                    self.db.execute("COMMIT")
                except BaseException:
                    self.db.execute("ROLLBACK")
                    raise
                v += 1
            return v

    def close(self) -> None:
        with self._lock:
            self.db.close()

    # -- writes ---------------------------------------------------------------------------------
    def _exec(self, sql: str, args: Iterable[Any] = ()) -> sqlite3.Cursor:
        with self._lock:
            return self.db.execute(sql, tuple(args))

    def upsert(self, episode_id: str, **fields: Any) -> None:
        """Insert the episode or update the given columns."""
        unknown = set(fields) - set(_COLUMNS)
        if unknown:
            raise KeyError(f"unknown catalog columns: {sorted(unknown)}")
        vals = {k: _to_db(k, v) for k, v in fields.items()}
        cols = ["id", *vals]
        sets = ", ".join(f"{k}=excluded.{k}" for k in vals) or "id=id"
        self._exec(f"INSERT INTO episodes ({', '.join(cols)}) VALUES ({', '.join('?' * len(cols))}) "
                   f"ON CONFLICT(id) DO UPDATE SET {sets}", [episode_id, *vals.values()])

    def set_decision(self, episode_id: str, accepted: bool, reasons: list[dict[str, Any]],
                     filter_config: dict[str, Any], memory_frames: int = 0) -> None:
        self.upsert(episode_id, status="accepted" if accepted else "rejected", reasons=reasons,
                    filter_config=filter_config, filtered_at=time.time(), memory_frames=memory_frames)

    def set_novelty(self, episode_id: str, wrist: float | None = None, head: float | None = None,
                    pose: float | None = None) -> None:
        """Novelty (0-100) at the start of the episode; written by the guidance service."""
        self.upsert(episode_id, novelty_wrist=wrist, novelty_head=head, novelty_pose=pose)

    def delete(self, episode_id: str) -> None:
        self._exec("DELETE FROM episodes WHERE id=?", [episode_id])

    def add_session(self, session_id: str, host: str = "", config: dict[str, Any] | None = None,
                    started_at: float | None = None) -> None:
        self._exec("INSERT OR IGNORE INTO sessions (id, started_at, host, config) VALUES (?, ?, ?, ?)",
                   [session_id, time.time() if started_at is None else started_at, host,
                    json.dumps(config or {}, sort_keys=True, default=str)])

    # -- reads ----------------------------------------------------------------------------------
    def get(self, episode_id: str) -> EpisodeRow | None:
        r = self._exec("SELECT * FROM episodes WHERE id=?", [episode_id]).fetchone()
        return _row(r) if r is not None else None

    def episodes(self, *, task: str | None = None, session: str | None = None, rig: str | None = None,
                 scene: str | None = None, accepted: bool | None = None, status: str | None = None,
                 guided: bool | None = None, partial: bool | None = None, recovered: bool | None = None,
                 finalized: bool = True, order: str = "started_at") -> list[EpisodeRow]:
        """Episodes matching every given filter, oldest first. ``finalized`` (default) leaves out
        episodes still recording; ``accepted=True/False`` selects accepted/rejected ones."""
        where: list[str] = []
        args: list[str | int] = []
        for col, val in (("task", task), ("session", session), ("rig", rig), ("scene", scene),
                         ("status", status)):
            if val is not None:
                where.append(f"{col}=?")
                args.append(val)
        for col, flag in (("guided", guided), ("partial", partial), ("recovered", recovered)):
            if flag is not None:
                where.append(f"{col}=?")
                args.append(int(flag))
        if accepted is not None:
            where.append("status=?")
            args.append("accepted" if accepted else "rejected")
        if finalized:
            where.append("status!='recording'")
        if order not in ("started_at", "id", "first_t_ns"):
            raise ValueError(f"cannot order by {order!r}")
        sql = "SELECT * FROM episodes" + (" WHERE " + " AND ".join(where) if where else "")
        sql += f" ORDER BY {order}, id"
        return [_row(r) for r in self._exec(sql, args).fetchall()]

    def count(self) -> int:
        return int(self._exec("SELECT COUNT(*) FROM episodes").fetchone()[0])

    def sessions(self) -> list[dict[str, Any]]:
        return [dict(r) for r in self._exec("SELECT * FROM sessions ORDER BY started_at").fetchall()]


def _to_db(k: str, v: Any) -> Any:
    if k in _JSON:
        return json.dumps(v, sort_keys=True, default=str)
    if k in _BOOL:
        return int(bool(v))
    return v


def _statements(script: str) -> list[str]:
    out = []
    for raw in script.split(";"):
        lines = [ln.split("--", 1)[0] for ln in raw.splitlines()]
        s = "\n".join(lines).strip()
        if s:
            out.append(s)
    return out
