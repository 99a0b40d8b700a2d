"""``egoguide fuzz``: fuzz every decoder that takes bytes from outside.

Targets (``egoguide fuzz --list``): the envelope decoder without and with a key, one target per body
type (the fuzzed bytes are the body inside a valid envelope), UDP fragment reassembly, the exUMI text
parser and the replay window. Seeds are the golden vectors (protocol/vectors/).

The oracle, the same for every engine:
- any exception other than ``ProtocolError`` is a finding (so is a failed invariant, an AssertionError);
- so is an input that takes longer than ``--timeout`` seconds (a hang);
- so is one whose decode allocates more than ``alloc_bound(len(input))`` bytes at its peak (tracemalloc),
  or a process that grows past ``--rss-limit-mb`` (libFuzzer's RSS limit under atheris);
- and anything a decoder accepts must re-encode, and decode again to the same bytes (no accepted
  message is one our own encoder would refuse).

Engines: coverage-guided with atheris (libFuzzer) where it is installed, else a mutation fuzzer (byte and
msgpack-structure mutations of the corpus, keeping inputs that reach a new outcome). Each target runs in
its own child process, so ``--seconds`` is honoured, a crash in one target is reported cleanly and the
others still run. A finding prints the traceback and the saved input; ``--reproduce FILE`` replays one.
"""

from __future__ import annotations

import argparse
import hashlib
import hmac
import json
import math
import random
import shutil
import signal
import struct
import subprocess
import sys
import time
import traceback
import tracemalloc
from collections import OrderedDict
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import msgpack

from egoguide.protocol.auth import ReplayWindow
from egoguide.protocol.codec import TAG_PREFIX, decode_envelope, encode
from egoguide.protocol.errors import ProtocolError, ReplayError
from egoguide.protocol.exumi import format_exumi, parse_exumi
from egoguide.protocol.limits import Limits
from egoguide.protocol.messages import MESSAGE_TYPES
from egoguide.protocol.types import Pose

TEST_KEY = bytes(range(32))  # the key of the golden vectors (SPEC.md §3.2)
MAX_LEN = 16384  # largest input the engines generate
STARTUP_S = 1.5  # a target process's start-up before it fuzzes (imports, instrumentation)
TRACE_EVERY = 32  # tracemalloc slows a decode ~20x, so the exact allocation check runs on every 32nd input


def alloc_bound(n: int) -> int:
    """The most a decode of ``n`` input bytes may allocate at its peak.

    Generous on purpose: Python objects cost tens of bytes per msgpack byte (64 x n), and msgpack
    pre-allocates each declared array before reading it, which nested 1024 deep with max_list items is
    up to 8 MiB whatever the input size. A forged length that made us allocate by it would exceed this.
    """
    return 16 * 1024 * 1024 + 64 * n


class _Reader:
    """Deterministic structured reads from fuzz bytes (a tiny FuzzedDataProvider usable without atheris)."""

    def __init__(self, data: bytes) -> None:
        self.d = data
        self.i = 0

    @property
    def left(self) -> int:
        return len(self.d) - self.i

    def u8(self) -> int:
        if self.i >= len(self.d):
            return 0
        self.i += 1
        return self.d[self.i - 1]

    def u16(self) -> int:
        return self.u8() << 8 | self.u8()

    def take(self, n: int) -> bytes:
        b = self.d[self.i:self.i + n]
        self.i += len(b)
        return b


# -- targets --------------------------------------------------------------------------------------
@dataclass
class Target:
    name: str
    help: str
    run: Callable[[bytes], None]
    seeds: Callable[[], list[bytes]]
    available: Callable[[], str | None] = lambda: None  # None, or why the target cannot run here


def _vectors() -> list[tuple[str, bytes, dict[str, Any]]]:
    out = []
    try:
        root = resources.files("egoguide.protocol") / "vectors"
        for p in sorted(root.iterdir(), key=lambda p: p.name):
            if p.name.endswith(".bin"):
                meta_p = root / (p.name[:-4] + ".json")
                meta = json.loads(meta_p.read_text()) if meta_p.is_file() else {}
                out.append((p.name[:-4], p.read_bytes(), meta))
    except (FileNotFoundError, NotADirectoryError):
        pass
    return out


def _accepted(env: Any) -> None:
    """Invariant for an accepted message: it re-encodes, and that encoding is a fixpoint."""
    again = encode(env.msg, sender=env.sender, seq=env.seq, t_ns=env.t_ns, clock=env.clock, epoch=env.epoch,
                   minor=env.version[1])
    checked = encode(env.msg, sender=env.sender, seq=env.seq, t_ns=env.t_ns, clock=env.clock, epoch=env.epoch,
                     minor=env.version[1], validate=True)
    assert checked == again, "the lean and the checking encoder disagree"
    env2 = decode_envelope(again)
    assert env2.msg == env.msg, f"re-decoded message differs: {env2.msg!r} != {env.msg!r}"
    again2 = encode(env2.msg, sender=env.sender, seq=env.seq, t_ns=env.t_ns, clock=env.clock,
                    epoch=env.epoch, minor=env.version[1])
    assert again2 == again, "encoding an accepted message is not a fixpoint"


def _run_envelope(data: bytes) -> None:
    _accepted(decode_envelope(data))


def _sign(data: bytes) -> bytes:
    """First byte odd: append a valid tag to the rest (reaching the parser behind the HMAC check)."""
    if not data:
        return data
    rest = data[1:]
    if data[0] & 1:
        head = rest + TAG_PREFIX
        return head + hmac.digest(TEST_KEY, head, "sha256")
    return rest


def _run_envelope_key(data: bytes) -> None:
    env = decode_envelope(_sign(data), key=TEST_KEY)
    assert env.authenticated
    _accepted(env)


def _seeds_envelope() -> list[bytes]:
    return [b for _, b, _ in _vectors()] or [encode(MESSAGE_TYPES["Heartbeat"](role="edge"))]


def _seeds_envelope_key() -> list[bytes]:
    out = []
    for _, b, _meta in _vectors():
        if len(b) > 38 and b[-38:-32] == TAG_PREFIX:
            out.append(b"\x01" + b[:-38])  # strip the tag: the harness signs it again
        elif b and 0x80 <= b[0] <= 0x8E:
            out.append(b"\x01" + bytes([b[0] + 1]) + b[1:])  # one more entry: the tag the harness adds
            out.append(b"\x00" + b)  # unsigned: must be refused
    return out


def _body_prefix(type_name: str) -> bytes:
    head: bytes = msgpack.packb({"v": [1, 0], "type": type_name, "src": "fuzz", "epoch": 1, "seq": 1, "t": 0,
                          "clk": "fuzz"}, use_bin_type=True)
    key: bytes = msgpack.packb("body")  # (msgpack has no type hints: annotated)
    return bytes([head[0] + 1]) + head[1:] + key


def _body_target(type_name: str) -> Target:
    prefix = _body_prefix(type_name)

    def run(data: bytes) -> None:
        _accepted(decode_envelope(prefix + data))

    def seeds() -> list[bytes]:
        out = []
        for _, b, meta in _vectors():
            if meta.get("type") == type_name or meta.get("error") and type_name.encode() in b:
                try:
                    env = msgpack.unpackb(b, raw=False, strict_map_key=False)
                    out.append(msgpack.packb(env["body"], use_bin_type=True))
                except Exception:  # a bad vector that is not even msgpack: no body to take
                    continue
        return out or [msgpack.packb({})]

    return Target(f"body.{type_name}", f"the {type_name} body decoder (inside a valid envelope)", run, seeds)


_FRAG_LIMITS = Limits(max_datagram=600, max_fragments=8, max_partial_messages=4, max_reassembly_bytes=3000,
                      reassembly_timeout_s=0.5, max_message_bytes=4800)


def _fragment_available() -> str | None:
    try:
        from egoguide.protocol.transport import fragment  # noqa: F401
    except ImportError as e:
        return f"protocol/transport/fragment.py is not importable yet ({e})"
    return None


def _run_reassembly(data: bytes) -> None:
    from egoguide.protocol.transport.fragment import Reassembler

    lim = _FRAG_LIMITS
    r = Reassembler(lim)
    rd = _Reader(data)
    now = 0.0
    for _ in range(64):
        if rd.left < 3:
            break
        op = rd.u8()
        src = op & 3
        now += (op >> 2) * 0.01
        dgram = rd.take(rd.u16() % 700)
        try:
            out = r.feed(dgram, src, now)
        except ProtocolError:
            out = None
        held = sum(p.nbytes for p in r._partials.values())
        assert r.held_bytes == held, f"held_bytes {r.held_bytes} != {held} actually held"
        assert 0 <= r.held_bytes <= lim.max_reassembly_bytes, f"reassembly holds {r.held_bytes} B"
        assert r.partial_count <= lim.max_partial_messages, f"{r.partial_count} partial messages"
        if out is not None:
            assert len(out) <= lim.max_message_bytes
            try:
                decode_envelope(out, limits=lim)
            except ProtocolError:
                pass


def _frame(datagrams: Iterable[tuple[int, int, bytes]]) -> bytes:
    return b"".join(bytes([(dt << 2) | src]) + struct.pack(">H", len(d)) + d for src, dt, d in datagrams)


def _seeds_reassembly() -> list[bytes]:
    from egoguide.protocol.transport.fragment import Fragmenter

    fr = Fragmenter(_FRAG_LIMITS, first_id=7)
    out = []
    msgs = [b for _, b, meta in _vectors() if "error" not in meta and 600 < len(b) <= 4800][:4]
    msgs = msgs or [bytes(range(256)) * 4]
    for i, m in enumerate(msgs):
        parts = fr.split(m)
        out.append(_frame((0, 0, p) for p in parts))  # in order
        out.append(_frame((1, 1, p) for p in reversed(parts)))  # reversed
        out.append(_frame((i & 3, 0, p) for p in parts[1:]))  # first fragment lost
        out.append(_frame([(0, 0, parts[0]), (0, 0, parts[0]), (0, 63, parts[1])]))  # duplicate, then expiry
    small = [b for _, b, meta in _vectors() if "error" not in meta and len(b) <= 600][:2]
    out.append(_frame((0, 0, s) for s in small))
    return out


def _run_exumi(data: bytes) -> None:
    p = parse_exumi(data, 0)
    q = p.wrist.orientation
    assert all(math.isfinite(x) for x in (*p.wrist.position, *q))
    assert abs(math.sqrt(sum(x * x for x in q)) - 1.0) < 1e-9


def _seeds_exumi() -> list[bytes]:
    return [format_exumi(Pose((0.1, 1.2, -0.3), (0.0, 0.0, 0.0, 1.0)), True),
            format_exumi(Pose((-1.5e-05, 0.0, 2.0), (0.5, 0.5, 0.5, 0.5)), False),
            b"EE,Y,0.1234567,1.5,-0.2,0,0.3826834,0,0.9238795\n", b"Start", b"EE,N,1,2,3,4,5,6,7"]


_REPLAY = {"size": 32, "max_senders": 4, "forget_after_s": 1.0}


def _run_replay(data: bytes) -> None:
    """ReplayWindow against a set-based reference model of SPEC.md §3.3; every decision must agree."""
    now = [0.0]
    w = ReplayWindow(clock=lambda: now[0], **_REPLAY)  # type: ignore[arg-type]  # mixed int/float values: mypy types the dict float
    size, cap, forget = _REPLAY["size"], _REPLAY["max_senders"], _REPLAY["forget_after_s"]
    model: OrderedDict[str, list[Any]] = OrderedDict()  # sender -> [epoch, highest, seen set, last time]

    def expect(sender: str, epoch: int, seq: int, t: float) -> bool:
        m = model.get(sender)
        if m is None:
            model[sender] = [epoch, seq, {seq}, t]
            if len(model) > cap:
                model.popitem(last=False)
            return True
        if epoch != m[0]:
            if epoch < m[0] and t - m[3] < forget:
                return False
            model[sender] = [epoch, seq, {seq}, t]
            model.move_to_end(sender)
            return True
        if seq > m[1]:
            m[1] = seq
            m[2] = {s for s in m[2] if seq - s < size} | {seq}
        elif m[1] - seq >= size or seq in m[2]:
            return False
        else:
            m[2].add(seq)
        m[3] = t
        model.move_to_end(sender)
        return True

    rd = _Reader(data)
    for _ in range(256):
        if rd.left < 3:
            break
        a, b = rd.u8(), rd.u8()
        sender = f"s{a & 7}"
        now[0] += ((a >> 3) & 7) * 0.25
        epoch = b & 3
        seq = rd.u8() if not b & 0x80 else rd.u16() * 977
        want = expect(sender, epoch, seq, now[0])
        try:
            w.check(sender, epoch, seq)
            got = True
        except ReplayError:
            got = False
        assert got == want, f"check({sender}, {epoch}, {seq}) at t={now[0]}: window says {got}, model {want}"
        assert len(w) <= cap


def _seeds_replay() -> list[bytes]:
    seqs = bytes(x for s in range(40) for x in (0, 0, s))  # one sender counting up
    dup = bytes([1, 0, 5, 1, 0, 5, 1, 0, 4, 1, 0, 200, 1, 0, 100])  # duplicate, reorder, jump, stale
    restart = bytes([2, 1, 9, 2, 2, 1, 2, 1, 3, 0x3A, 1, 4])  # new epoch, old epoch, forgotten after a pause
    flood = bytes(x for s in range(8) for x in (s, 0, s))  # more senders than the cap
    return [seqs, dup, restart, flood]


def targets() -> dict[str, Target]:
    ts = [
        Target("envelope", "decode_envelope without a key", _run_envelope, _seeds_envelope),
        Target("envelope-key", "decode_envelope with a key (inputs signed so the parser behind the HMAC is "
                               "reached)", _run_envelope_key, _seeds_envelope_key),
        *(_body_target(n) for n in MESSAGE_TYPES),
        Target("reassembly", "UDP fragment reassembly (transport/fragment.py) and the messages it yields",
               _run_reassembly, _seeds_reassembly, _fragment_available),
        Target("exumi", "the exUMI text datagram parser", _run_exumi, _seeds_exumi),
        Target("replay", "ReplayWindow against a reference model", _run_replay, _seeds_replay),
    ]
    return {t.name: t for t in ts}


# -- the oracle -----------------------------------------------------------------------------------
@dataclass
class Finding:
    kind: str  # "exception", "timeout", "memory"
    text: str  # what happened (traceback)
    data: bytes


class _Timeout(BaseException):
    """Raised by SIGALRM inside a slow input (BaseException: no decoder may swallow it)."""


def check_one(target: Target, data: bytes, timeout_s: float = 5.0, trace_malloc: bool = True) -> Finding | None:
    """Run one input through ``target`` under the oracle; None if it behaved."""
    return _check(target, data, timeout_s, trace_malloc)[0]


def _check(target: Target, data: bytes, timeout_s: float, trace_malloc: bool) -> tuple[Finding | None, str]:
    """(finding or None, outcome): the outcome is a coarse feature of how the input ended, which the
    mutation engine uses in place of coverage."""
    use_alarm = timeout_s > 0 and hasattr(signal, "setitimer") and _in_main_thread()
    if use_alarm:
        old = signal.signal(signal.SIGALRM, _on_alarm)
        signal.setitimer(signal.ITIMER_REAL, timeout_s)
    started_trace = trace_malloc and not tracemalloc.is_tracing()
    if started_trace:
        tracemalloc.start()
    base = 0
    if trace_malloc:
        tracemalloc.reset_peak()
        base = tracemalloc.get_traced_memory()[0]
    rss0 = _maxrss()
    t0 = time.monotonic()
    finding: Finding | None = None
    outcome = "ok"
    try:
        target.run(data)
    except ProtocolError as e:
        outcome = f"{e.code}:{str(e)[:48]}"
    except _Timeout:
        finding = Finding("timeout", f"input took longer than {timeout_s} s", data)
    except Exception:  # the finding: any other exception, failed invariants included
        finding = Finding("exception", traceback.format_exc(), data)
    finally:
        if use_alarm:
            signal.setitimer(signal.ITIMER_REAL, 0)
            signal.signal(signal.SIGALRM, old)
        peak = tracemalloc.get_traced_memory()[1] - base if trace_malloc else 0
        if started_trace:
            tracemalloc.stop()
    if finding is None and time.monotonic() - t0 > timeout_s > 0:
        finding = Finding("timeout", f"input took {time.monotonic() - t0:.2f} s > {timeout_s} s", data)
    if finding is None and peak > alloc_bound(len(data)):
        finding = Finding("memory", f"peak allocation {peak} B > bound {alloc_bound(len(data))} B for "
                                    f"{len(data)} input bytes", data)
    # The cheap check on every input: the process's peak RSS may not jump by more than the bound either.
    grew = _maxrss() - rss0
    if finding is None and grew > alloc_bound(len(data)):
        finding = Finding("memory", f"peak RSS grew by {grew} B > bound {alloc_bound(len(data))} B for "
                                    f"{len(data)} input bytes", data)
    return finding, outcome


def _maxrss() -> int:
    """Peak resident set size of this process in bytes (Linux reports KiB)."""
    try:
        import resource
    except ImportError:  # not on this platform: the tracemalloc check remains
        return 0
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def _on_alarm(signum: int, frame: Any) -> None:
    raise _Timeout()


def _in_main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()


# -- the mutation engine (no atheris) --------------------------------------------------------------
_INTERESTING = [0x00, 0x01, 0x7F, 0x80, 0x8F, 0x90, 0x9F, 0xA0, 0xBF, 0xC0, 0xC1, 0xC2, 0xC3, 0xC4, 0xC5,
                0xC6, 0xC7, 0xCA, 0xCB, 0xCC, 0xCF, 0xD0, 0xD3, 0xD4, 0xD9, 0xDC, 0xDD, 0xDE, 0xDF, 0xE0, 0xFF]
_LEAVES: list[Any] = [None, True, False, 0, -1, 2**63 - 1, 2**63, -(2**63), 2**64 - 1, 0.0, -0.0, math.nan,
                      math.inf, -math.inf, 1e308, "", "x" * 300, b"", b"\xff\xd8\xff\xc0", [], {}, [0.0] * 7,
                      [1.0] * 7, {"fmt": "jpeg", "w": 1, "h": 1, "data": b"\xff\xd8"}, msgpack.ExtType(1, b"")]


def _mutate_structure(data: bytes, rnd: random.Random) -> bytes | None:
    try:
        obj = msgpack.unpackb(data, raw=False, strict_map_key=False)
    except Exception:
        return None

    def walk(o: Any, depth: int) -> Any:
        if isinstance(o, dict) and o and rnd.random() < 0.8:
            k = rnd.choice(list(o))
            if rnd.random() < 0.1:
                o.pop(k)
            elif rnd.random() < 0.1:
                o[rnd.choice(["v", "type", "body", "tag", "seq", "extra", "t_ns", "head", "fmt", "w"])] = \
                    rnd.choice(_LEAVES)
            else:
                o[k] = walk(o[k], depth + 1)
            return o
        if isinstance(o, list) and o and rnd.random() < 0.8:
            i = rnd.randrange(len(o))
            o[i] = walk(o[i], depth + 1)
            return o
        return rnd.choice(_LEAVES) if rnd.random() < 0.7 else [o]

    try:
        packed: bytes = msgpack.packb(walk(obj, 0), use_bin_type=True)
        return packed
    except Exception:
        return None


def mutate(data: bytes, rnd: random.Random, corpus: list[bytes]) -> bytes:
    """One random mutation: bytes (flip, set, insert, delete, duplicate, splice, truncate) or structure."""
    b = bytearray(data)
    op = rnd.randrange(10)
    if op == 0 and b:
        i = rnd.randrange(len(b))
        b[i] ^= 1 << rnd.randrange(8)
    elif op == 1 and b:
        b[rnd.randrange(len(b))] = rnd.choice(_INTERESTING)
    elif op == 2:
        i = rnd.randrange(len(b) + 1)
        b[i:i] = bytes(rnd.randrange(256) for _ in range(rnd.randrange(1, 9)))
    elif op == 3 and b:
        i = rnd.randrange(len(b))
        del b[i:i + rnd.randrange(1, 17)]
    elif op == 4 and b:
        i = rnd.randrange(len(b))
        j = min(len(b), i + rnd.randrange(1, 65))
        k = rnd.randrange(len(b) + 1)
        b[k:k] = b[i:j]
    elif op == 5 and corpus:
        other = rnd.choice(corpus)
        b = b[:rnd.randrange(len(b) + 1)] + other[rnd.randrange(len(other) + 1):]
    elif op == 6 and b:
        del b[rnd.randrange(len(b)):]
    elif op == 7 and len(b) >= 2:
        i = rnd.randrange(len(b) - 1)
        b[i:i + 2] = struct.pack(">H", rnd.choice([0, 1, 0x7FFF, 0x8000, 0xFFFF, rnd.randrange(65536)]))
    else:
        s = _mutate_structure(bytes(b), rnd)
        if s is not None:
            b = bytearray(s)
    return bytes(b[:MAX_LEN])


def _fuzz_random(target: Target, seconds: float, corpus_dir: Path, artifacts: Path, timeout_s: float,
                 rss_mb: int, seed: int) -> int:
    import resource

    rnd = random.Random(seed)
    corpus = [p.read_bytes() for p in sorted(corpus_dir.iterdir()) if p.is_file()] or [b""]
    seen = set()
    for d in corpus:
        f, o = _check(target, d, timeout_s, True)
        seen.add(o)
    deadline = time.monotonic() + seconds
    runs = 0
    while time.monotonic() < deadline:
        data = mutate(rnd.choice(corpus), rnd, corpus)
        for _ in range(rnd.randrange(3)):
            data = mutate(data, rnd, corpus)
        runs += 1
        f, o = _check(target, data, timeout_s, runs % TRACE_EVERY == 0)
        if f is None and runs % 256 == 0 and resource.getrusage(resource.RUSAGE_SELF).ru_maxrss > rss_mb * 1024:
            f = Finding("memory", f"process RSS passed {rss_mb} MB", data)
        if f is not None:
            path = _save(artifacts, f)
            print(f"\n=== {f.kind} in target {target.name} ===\n{f.text}\ninput saved to {path}", flush=True)
            return {"exception": 77, "timeout": 70, "memory": 71}[f.kind]
        if o not in seen and len(corpus) < 4096:
            seen.add(o)
            corpus.append(data)
            (corpus_dir / hashlib.sha1(data).hexdigest()).write_bytes(data)
    print(f"Done {runs} runs in {seconds:.0f} second(s); corpus {len(corpus)}, outcomes {len(seen)}", flush=True)
    return 0


def _save(artifacts: Path, f: Finding) -> Path:
    artifacts.mkdir(parents=True, exist_ok=True)
    prefix = {"exception": "crash", "timeout": "timeout", "memory": "oom"}[f.kind]
    p = artifacts / f"{prefix}-{hashlib.sha1(f.data).hexdigest()}"
    p.write_bytes(f.data)
    return p


# -- the atheris engine ----------------------------------------------------------------------------
def _instrument_generated(atheris: Any) -> None:
    """The codec's per-class functions are made with exec, which the import hook does not see."""
    from egoguide.protocol import schema

    done: set[int] = set()
    for fns in list(schema._STRUCTS.values()):
        for fn in fns:
            for v in list(fn.__globals__.values()):
                if callable(v) and getattr(v, "__source__", None) and id(v) not in done:
                    done.add(id(v))
                    atheris.instrument_func(v)


def _fuzz_atheris(atheris: Any, target: Target, seconds: float, corpus_dir: Path, artifacts: Path,
                  timeout_s: float, rss_mb: int, seed: int) -> int:
    _instrument_generated(atheris)
    count = [0]

    def one(data: bytes) -> None:
        count[0] += 1
        # libFuzzer keeps the time limit (-timeout) and the RSS limit; tracemalloc on a sample
        f = check_one(target, data, timeout_s=0, trace_malloc=count[0] % TRACE_EVERY == 0)
        if f is not None:
            raise RuntimeError(f"{f.kind} in target {target.name}:\n{f.text}")

    artifacts.mkdir(parents=True, exist_ok=True)
    argv = [sys.argv[0], f"-max_total_time={max(1, int(seconds))}", f"-timeout={max(1, math.ceil(timeout_s))}",
            f"-rss_limit_mb={rss_mb}", f"-max_len={MAX_LEN}", f"-artifact_prefix={artifacts}/", f"-seed={seed}",
            "-print_final_stats=0", str(corpus_dir)]
    atheris.Setup(argv, one)
    atheris.Fuzz()
    return 0  # not reached: libFuzzer exits the process


# -- child entry (one target per process) ----------------------------------------------------------
_BOOT = """
import sys
engine = sys.argv[1]
if engine == "atheris":
    import atheris
    with atheris.instrument_imports(include=["egoguide.protocol"]):
        import egoguide.protocol.fuzz as fz
        fz._prepare(sys.argv[2])
else:
    atheris = None
    import egoguide.protocol.fuzz as fz
sys.exit(fz._child(atheris, sys.argv[2:]))
"""


def _prepare(name: str) -> None:
    """Import what a target needs (inside atheris' instrumentation context)."""
    if name == "reassembly":
        from egoguide.protocol.transport import fragment  # noqa: F401


def _child(atheris: Any, argv: list[str]) -> int:
    name, seconds, corpus, artifacts, timeout_s, rss_mb, seed = argv
    t = targets()[name]
    if atheris is not None:
        return _fuzz_atheris(atheris, t, float(seconds), Path(corpus), Path(artifacts), float(timeout_s),
                             int(rss_mb), int(seed))
    return _fuzz_random(t, float(seconds), Path(corpus), Path(artifacts), float(timeout_s), int(rss_mb), int(seed))


# -- the command ------------------------------------------------------------------------------------
def _have_atheris() -> bool:
    try:
        import atheris  # noqa: F401
    except ImportError:
        return False
    return True


@dataclass
class _Run:
    target: Target
    proc: subprocess.Popen[bytes]
    corpus: Path
    artifacts: Path
    deadline: float
    started: float
    log: Path
    seconds: float = 0.0
    result: str = ""
    rc: int | None = None
    findings: list[Path] = field(default_factory=list)


def _select(ts: dict[str, Target], names: list[str] | None) -> list[Target]:
    if not names:
        return list(ts.values())
    out: list[Target] = []
    for n in names:
        hit = [t for k, t in ts.items() if k == n] or [t for k, t in ts.items() if k.startswith(n)]
        if not hit:
            raise KeyError(n)
        out += [t for t in hit if t not in out]
    return out


def _start(t: Target, engine: str, seconds: float, work: Path, args: argparse.Namespace, seed: int) -> _Run:
    corpus = Path(args.corpus) / t.name if args.corpus else work / "corpus" / t.name
    corpus.mkdir(parents=True, exist_ok=True)
    for s in t.seeds():
        (corpus / ("seed-" + hashlib.sha1(s).hexdigest())).write_bytes(s)
    artifacts = work / "artifacts" / t.name
    artifacts.mkdir(parents=True, exist_ok=True)
    log = work / f"{t.name}.log"
    cmd = [sys.executable, "-c", _BOOT, engine, t.name, str(seconds), str(corpus), str(artifacts),
           str(args.timeout), str(args.rss_limit_mb), str(seed)]
    with open(log, "wb") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    now = time.monotonic()
    # Start-up (imports, instrumentation) comes on top; past this the child is hung and gets killed.
    return _Run(t, proc, corpus, artifacts, now + seconds + 60 + 2 * args.timeout, now, log, seconds)


def _run_all(ts: list[Target], engine: str, total: float, jobs: int, work: Path, args: argparse.Namespace,
             seed: int) -> list[_Run]:
    """Run the targets ``jobs`` at a time within ``total`` seconds of wall time: each target's fuzzing
    time is what is left, shared among the targets not started yet, less the start-up time the
    finished ones actually took (the machine may be slower than STARTUP_S assumes)."""
    pending = list(ts)
    running: list[_Run] = []
    done: list[_Run] = []
    end = time.monotonic() + total
    startup = STARTUP_S
    while pending or running:
        while pending and len(running) < jobs:
            rounds_left = -(-len(pending) // jobs)
            per = max(1.0, (end - time.monotonic()) / rounds_left - startup)
            running.append(_start(pending.pop(0), engine, per, work, args, seed))
        time.sleep(0.05)
        for r in list(running):
            rc = r.proc.poll()
            if rc is None and time.monotonic() > r.deadline:
                r.proc.kill()
                rc = r.proc.wait()
                r.result = "hang: the target process did not finish in time (killed)"
            if rc is None:
                continue
            running.remove(r)
            r.rc = rc
            startup = max(startup, time.monotonic() - r.started - r.seconds)
            r.findings = sorted(p for p in r.artifacts.iterdir() if p.is_file())
            _summarise(r)
            done.append(r)
    return done


def _summarise(r: _Run) -> None:
    text = r.log.read_text(errors="replace")
    runs = ""
    for line in text.splitlines():
        if line.startswith("Done "):
            runs = line.split()[1]
    cov = [ln for ln in text.splitlines() if "cov:" in ln]
    extra = f", cov {cov[-1].split('cov:')[1].split()[0]}" if cov else ""
    if r.rc == 0 and not r.findings and not r.result:
        r.result = f"ok: {runs or '?'} runs{extra}"
        print(f"  {r.target.name:24s} {r.result}", flush=True)
        return
    if not r.result:
        kinds = {70: "hang (per-input timeout)", 71: "allocation beyond the bound", 77: "exception",
                 -9: "killed (memory limit?)"}
        r.result = f"FINDING: {kinds.get(r.rc or 0, f'exit status {r.rc}')}"
        if "out-of-memory" in text or "rss limit" in text.lower():
            r.result = "FINDING: out of memory (RSS limit)"
    print(f"  {r.target.name:24s} {r.result}", flush=True)
    tail = [ln for ln in text.splitlines() if not ln.startswith("#") and not ln.startswith("INFO:")
            and not ln.startswith("WARNING: Failed to find function")]
    print("    " + "\n    ".join(tail[-40:]), flush=True)


def _report(results: list[_Run], artifacts: Path) -> int:
    bad = [r for r in results if r.rc != 0 or r.findings or r.result.startswith(("FINDING", "hang"))]
    for r in bad:
        for p in r.findings:
            artifacts.mkdir(parents=True, exist_ok=True)
            dest = artifacts / f"{r.target.name}-{p.name}"
            shutil.copyfile(p, dest)
            print(f"saved {dest}  (replay: egoguide fuzz --target {r.target.name} --reproduce {dest})")
    print(f"{len(results)} target(s) fuzzed, {len(bad)} with findings")
    return 1 if bad else 0


def _reproduce(ts: list[Target], path: Path, timeout_s: float) -> int:
    data = path.read_bytes()
    status = 0
    for t in ts:
        f = check_one(t, data, timeout_s)
        if f is None:
            print(f"{t.name}: no finding ({len(data)} bytes)")
        else:
            status = 1
            print(f"{t.name}: {f.kind}\n{f.text}")
    return status
