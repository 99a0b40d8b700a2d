"""Pairing a headset page with the edge: a short code the edge shows, a session token the page keeps.

- The edge shows a 6-digit code (log line and systemd ``STATUS=``). It rotates every ``code_ttl_s``
  and as soon as it has been used, so a code seen over someone's shoulder is worth one pairing at most.
- A page that sends the current code gets a session: a random token (kept in the page's localStorage;
  it reconnects with it, no code needed), a sender id for its envelopes and, when the edge has an HMAC
  key, a session key derived from it, ``HMAC-SHA256(edge key, "egoguide-web-session/1" || SHA-256(token))``,
  so the edge key itself never leaves the edge and revoking a session needs no key change.
- Wrong codes are rate-limited: ``max_failures`` from one address within ``failure_window_s`` lock that
  address out for ``lockout_s``; ``max_failures_total`` from everyone together pause pairing for
  everyone (and rotate the code), which bounds a guesser with many addresses to a few guesses per
  code lifetime (20 per 5 minutes against a million codes).
- Sessions (only token hashes, never tokens) persist in ``state_dir/sessions.json`` (mode 600), so a
  restart of the edge does not send the demonstrator back to the pairing screen.

Pure logic with an injectable clock; the WebSocket server (webserver.py) calls it.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import logging
import os
import secrets
import time
from collections import OrderedDict, deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

# WebSocket close codes (4000-4999 are the application's own), sent with a reason a person can read.
NOT_PAIRED = 4401
WRONG_CODE = 4403
REPLACED = 4409
TOO_MANY = 4429
BAD_HELLO = 4400


class PairingRefused(Exception):
    def __init__(self, code: int, reason: str) -> None:
        super().__init__(reason)
        self.code = code
        self.reason = reason[:120]  # a close reason must fit in a control frame (123 bytes)


@dataclass
class Session:
    sid: str  # short id, also the page's sender id on the wire
    token_hash: str  # hex SHA-256 of the token
    key: bytes | None  # per-session HMAC key (None: the edge runs without authentication)
    name: str = ""
    created: float = 0.0  # wall-clock seconds
    last_seen: float = 0.0  # wall-clock seconds

    @property
    def sender(self) -> str:
        return self.sid


def _hash(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


def session_key(edge_key: bytes, token_hash: str) -> bytes:
    return hmac.new(edge_key, b"egoguide-web-session/1" + bytes.fromhex(token_hash), hashlib.sha256).digest()


@dataclass
class PairingConfig:
    code_digits: int = 6
    code_ttl_s: float = 300.0
    session_ttl_s: float = 30 * 86400.0
    max_sessions: int = 8
    max_failures: int = 5
    max_failures_total: int = 20
    failure_window_s: float = 60.0
    lockout_s: float = 60.0
    state_file: str = ""  # "" = sessions live only as long as the process


@dataclass
class PairingStats:
    paired: int = 0
    resumed: int = 0
    wrong_codes: int = 0
    locked_out: int = 0
    unknown_tokens: int = 0
    codes_issued: int = 0


class Pairing:
    def __init__(self, cfg: PairingConfig | None = None, edge_key: bytes | None = None,
                 clock: Callable[[], float] = time.monotonic, wall: Callable[[], float] = time.time) -> None:
        self.cfg = cfg or PairingConfig()
        self.edge_key = edge_key
        self._clock = clock
        self._wall = wall
        self.sessions: OrderedDict[str, Session] = OrderedDict()  # token hash -> session, LRU order
        self.stats = PairingStats()
        self._code = ""
        self._code_expires = 0.0
        self._fail_by_addr: dict[str, deque[float]] = {}
        self._fail_all: deque[float] = deque()
        self._locked_until: dict[str, float] = {}
        self._all_locked_until = 0.0
        self._next_sid = 1
        self._load()
        self._rotate()

    # -- the code ----------------------------------------------------------------------------------
    def _rotate(self) -> None:
        n = self.cfg.code_digits
        self._code = f"{secrets.randbelow(10 ** n):0{n}d}"
        self._code_expires = self._clock() + self.cfg.code_ttl_s
        self.stats.codes_issued += 1
        log.info("headset pairing code: %s (valid %.0f s)", self._code, self.cfg.code_ttl_s)

    @property
    def code(self) -> str:
        if self._clock() >= self._code_expires:
            self._rotate()
        return self._code

    def code_left_s(self) -> float:
        _ = self.code
        return max(0.0, self._code_expires - self._clock())

    # -- pairing -------------------------------------------------------------------------------------
    def _prune(self, q: deque[float], now: float) -> None:
        while q and q[0] < now - self.cfg.failure_window_s:
            q.popleft()

    def _check_lockout(self, addr: str, now: float) -> None:
        until = max(self._locked_until.get(addr, 0.0), self._all_locked_until)
        if now < until:
            self.stats.locked_out += 1
            raise PairingRefused(TOO_MANY, f"too many wrong pairing codes; try again in {until - now:.0f} s")

    def pair(self, code: Any, addr: str = "", name: str = "") -> tuple[str, Session]:
        """A new session for the current code: (token, session). Raises PairingRefused."""
        now = self._clock()
        self._check_lockout(addr, now)
        current = self.code
        given = code if isinstance(code, str) else ""
        if not (given.isascii() and len(given) <= 32 and hmac.compare_digest(given.strip(), current)):
            self._failed(addr, now)
            raise PairingRefused(WRONG_CODE, "wrong or expired pairing code: read the current one from the edge "
                                             "(its log or `systemctl status egoguide-edge`)")
        token = secrets.token_urlsafe(24)
        th = _hash(token)
        sid = self._new_sid()
        wall = self._wall()
        s = Session(sid=sid, token_hash=th, key=session_key(self.edge_key, th) if self.edge_key else None,
                    name=str(name)[:120], created=wall, last_seen=wall)
        self.sessions[th] = s
        while len(self.sessions) > self.cfg.max_sessions:
            old = self.sessions.popitem(last=False)[1]
            log.info("forgetting paired page %s (%s): more than %d paired", old.sid, old.name, self.cfg.max_sessions)
        self.stats.paired += 1
        self._fail_by_addr.pop(addr, None)
        self._rotate()  # one code, one pairing
        self._save()
        log.info("headset page paired as %s from %s (%s)", sid, addr or "?", s.name[:60])
        return token, s

    def _failed(self, addr: str, now: float) -> None:
        self.stats.wrong_codes += 1
        q = self._fail_by_addr.setdefault(addr, deque())
        q.append(now)
        self._prune(q, now)
        self._fail_all.append(now)
        self._prune(self._fail_all, now)
        if len(q) >= self.cfg.max_failures:
            self._locked_until[addr] = now + self.cfg.lockout_s
            q.clear()
            log.warning("pairing: %d wrong codes from %s; locked out for %.0f s", self.cfg.max_failures,
                        addr or "?", self.cfg.lockout_s)
        if len(self._fail_all) >= self.cfg.max_failures_total:
            self._all_locked_until = now + self.cfg.lockout_s
            self._fail_all.clear()
            self._rotate()
            log.warning("pairing: %d wrong codes in %.0f s from all addresses; pairing paused for %.0f s and "
                        "the code changed", self.cfg.max_failures_total, self.cfg.failure_window_s,
                        self.cfg.lockout_s)
        if len(self._fail_by_addr) > 1024:  # a flood of addresses must not grow memory
            for a in list(self._fail_by_addr)[:512]:
                del self._fail_by_addr[a]
        for a in [a for a, t in self._locked_until.items() if t < now]:
            del self._locked_until[a]

    def resume(self, token: Any) -> Session:
        """The session a token belongs to. Raises PairingRefused(NOT_PAIRED)."""
        th = _hash(token) if isinstance(token, str) and 0 < len(token) <= 128 else ""
        s = self.sessions.get(th)
        wall = self._wall()
        if s is None or wall - s.last_seen > self.cfg.session_ttl_s:
            if s is not None:
                del self.sessions[th]
                self._save()
            self.stats.unknown_tokens += 1
            raise PairingRefused(NOT_PAIRED, "not paired (unknown or expired session): enter the pairing code "
                                             "the edge shows")
        s.last_seen = wall
        self.sessions.move_to_end(th)
        self.stats.resumed += 1
        self._save()
        return s

    def revoke(self, sid: str) -> bool:
        for th, s in list(self.sessions.items()):
            if s.sid == sid:
                del self.sessions[th]
                self._save()
                return True
        return False

    def _new_sid(self) -> str:
        used = {s.sid for s in self.sessions.values()}
        while f"quest-{self._next_sid}" in used:
            self._next_sid += 1
        sid = f"quest-{self._next_sid}"
        self._next_sid += 1
        return sid

    # -- persistence ---------------------------------------------------------------------------------
    def _load(self) -> None:
        path = self.cfg.state_file
        if not path:
            return
        try:
            data = json.loads(Path(path).read_text())
            rows = data["sessions"]
            for r in rows:
                th = str(r["token_hash"])
                bytes.fromhex(th)
                s = Session(sid=str(r["sid"])[:32], token_hash=th,
                            key=session_key(self.edge_key, th) if self.edge_key else None,
                            name=str(r.get("name", ""))[:120], created=float(r["created"]),
                            last_seen=float(r["last_seen"]))
                self.sessions[th] = s
            self._next_sid = int(data.get("next_sid", 1))
        except FileNotFoundError:
            return
        except (OSError, ValueError, KeyError, TypeError) as e:
            log.warning("ignoring unreadable paired-sessions file %s (%s): pages must pair again", path, e)
            self.sessions.clear()

    def _save(self) -> None:
        path = self.cfg.state_file
        if not path:
            return
        rows = [{"sid": s.sid, "token_hash": s.token_hash, "name": s.name, "created": s.created,
                 "last_seen": s.last_seen} for s in self.sessions.values()]
        p = Path(path)
        tmp = p.with_suffix(".tmp")
        try:
            p.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
            with os.fdopen(fd, "w") as f:
                json.dump({"sessions": rows, "next_sid": self._next_sid}, f)
            os.replace(tmp, p)
        except OSError as e:
            log.warning("cannot save paired sessions to %s: %s", path, e)

    def summary(self) -> dict[str, Any]:
        return {**self.stats.__dict__, "sessions": [s.sid for s in self.sessions.values()],
                "code_left_s": round(self.code_left_s(), 1)}
