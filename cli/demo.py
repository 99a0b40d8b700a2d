"""``egoguide demo``: the whole collection system on this machine, as real processes on loopback.

    make demo                       # builds .venv on first use, then runs: egoguide demo
    egoguide demo --episodes 5 --task sort --out /tmp/demo

Three processes, each the command a real rig runs, talking UDP on 127.0.0.1 over free ports:

- ``egoguide workstation run``: ingest, session log, recorder, static filters, store, and the guidance
  service (built-in encoder) whose memories grow with every accepted episode;
- ``egoguide sim headset``: a simulated person at the rig -- the world, the scripted demonstrator who
  tries candidate starts, reads the live Guidance that reaches the headset and keeps the most novel one,
  presses record and demonstrates -- and the headset emulator streaming head pose, controller pose,
  head images and the recording button; it publishes the world's state for the edge's devices;
- ``egoguide edge run``: the edge service with the ``sim://`` wrist camera (fisheye, rendered from the
  world) and ``sim://`` gripper encoder, merging everything into EdgeFrames for the workstation and
  forwarding Guidance and RecorderEvents back to the headset.

The demo waits for each to report READY (sd_notify, on a socket of its own), shows every episode and the
novelty values the headset receives, waits for the last decision, stops the processes (SIGTERM, then
SIGKILL for anything left), and prints the dataset table of ``egoguide dataset stats``; it writes the
episode-length plot and a feature-space coverage plot next to the data. Any process that dies, no
guidance within the start-up timeout, an episode that never ends, or no accepted episode: a clear
message and exit status 1.

The output folder (default ./egoguide-demo/<date>-<time>) is the workstation's state folder:
``store/`` (the dataset: ``egoguide dataset list --store OUT/store``), ``sessions/`` (the LCM session
log, ``egoguide replay``), ``guidance/`` (the memories), ``logs/`` (one per process), ``config/`` (the
generated edge and workstation configs), ``stats.txt``, ``stats.json``, ``episode-lengths.png``,
``coverage.png``.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from egoguide.hw.testing import ServiceProcess

PY = [sys.executable, "-m", "egoguide.cli.main"]
RIG = "edge-emu"  # the sender id write_rig_config gives the edge


class DemoError(RuntimeError):
    """Something in the pipeline failed; the message says what and where to look."""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="the whole system on this machine: simulated person, edge, workstation",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, default=20, help="demonstrations to collect (default 20)")
    p.add_argument("--task", default="pick_cube", help="pick_cube (default), sort or occluded")
    p.add_argument("--mode", choices=["guided", "unguided"], default="guided",
                   help="guided (default): the person picks starts by the live novelty")
    p.add_argument("--partial", type=float, default=0.0, metavar="P", help="share of episodes started mid-task")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", "-o", metavar="DIR", help="output folder (default ./egoguide-demo/<date>-<time>)")
    p.add_argument("--seconds-per-episode", type=float, default=40.0, metavar="S",
                   help="cut a demonstration after S seconds (default 40: let the person finish)")
    p.add_argument("--dwell", type=float, default=0.8, help="seconds the person holds each candidate start")
    p.add_argument("--budget", type=float, default=3.3, help="seconds of trying starts per episode")
    p.add_argument("--idle", type=float, default=0.5, help="pause between episodes, s")
    p.add_argument("--start-delay", type=float, default=2.0,
                   help="the person waits this long before the first episode (the edge syncs)")
    p.add_argument("--camera", default="160x120", help="wrist camera size (default 160x120)")
    p.add_argument("--head-camera", default="128x96", help="head camera size (default 128x96)")
    p.add_argument("--startup-timeout", type=float, default=45.0,
                   help="seconds for the processes to start and the first guidance to come back")
    p.add_argument("--episode-timeout", type=float, default=90.0,
                   help="fail if no episode ends for this many seconds")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="a workstation filter threshold, e.g. --set max_missing_fraction=0.1 (repeatable; "
                        "see egoguide dataset filter)")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.set_defaults(func=cmd_demo)


# ---- processes ---------------------------------------------------------------------------------------

class Child(ServiceProcess):
    """One process of the rig (``egoguide.hw.testing.ServiceProcess``): its own process group, signalled
    as one; its own sd_notify socket; its log file; Linux's parent-death signal, so a demo killed even
    by SIGKILL leaves nothing running. ``capture``: its stdout is a pipe the demo reads (the headset's
    printed guidance), copied into the log as it is read."""

    def __init__(self, name: str, argv: list[str], log_path: Path, run_dir: Path, env: dict[str, str],
                 capture: bool = False) -> None:
        super().__init__(argv, run_dir, name, env=env, log=log_path, group=True, die_with_parent=True,
                         pipe_stdout=capture)
        self.log = open(log_path, "ab")  # noqa: SIM115 - the reader thread appends the captured stdout
        self.ready = False
        self.status = ""

    def poll_notify(self) -> None:
        for line in self.notify.receive():
            if line == "READY=1":
                self.ready = True
            elif line.startswith("STATUS="):
                self.status = line[7:]

    @property
    def alive(self) -> bool:
        return self.proc.poll() is None

    def shutdown(self, timeout: float) -> int | None:
        """SIGTERM the process group, wait, then SIGKILL whatever is left of it."""
        if self.alive:
            self.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                pass
        self.send_signal(signal.SIGKILL)  # stragglers in the group, and the process if it ignored SIGTERM
        try:
            self.proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            pass
        return self.proc.returncode

    def close(self) -> None:
        super().close()
        self.log.close()


# ---- what the headset prints -------------------------------------------------------------------------

_GUIDANCE = re.compile(r"^guidance frame=(\d+) wrist=(\S+) head=(\S+) pose=(\S+) latency=([\d.]+)ms "
                       r"recorder=(\w+)(?: status='(.*)')?")
_EVENT = re.compile(r"^recorder (\w+) episode=(\S*) frames=(\d+)(?: reasons=(.*))?")
_EPISODE = re.compile(r"^episode (\d+): (success|failed) progress=(\d+)% ([\d.]+)s start_stage=(\d+)"
                      r"(?: tried=(\d+) chose=(\d+) \(([^)]*)\))?")


def _num(s: str) -> float | None:
    return None if s == "-" else float(s)


@dataclass
class Novelty:
    wrist: float | None = None
    head: float | None = None
    pose: float | None = None
    status: str = ""
    recorder: str = "idle"
    latency_ms: float = 0.0
    t: float = 0.0

    def text(self) -> str:
        def f(v: float | None) -> str:
            return " --" if v is None else f"{v:3.0f}"
        return f"wrist {f(self.wrist)}  head {f(self.head)}  pose {f(self.pose)}"


@dataclass
class EpisodeLine:
    index: int
    success: bool
    progress: int
    seconds: float
    start_stage: int
    tried: int = 0
    chose: int = 0
    adjusted: str = ""


@dataclass
class Progress:
    total: int
    guidance: Novelty = field(default_factory=Novelty)
    guidance_count: int = 0
    started: list[str] = field(default_factory=list)
    start_novelty: dict[str, Novelty] = field(default_factory=dict)
    decided: dict[str, tuple[str, int, str]] = field(default_factory=dict)  # id -> (event, frames, reasons)
    summaries: list[EpisodeLine] = field(default_factory=list)
    shown: int = 0
    last_event_t: float = 0.0

    @property
    def accepted(self) -> int:
        return sum(1 for e, _, _ in self.decided.values() if e == "accepted")

    @property
    def rejected(self) -> int:
        return sum(1 for e, _, _ in self.decided.values() if e == "rejected")


def _reader(stream: IO[bytes], log: IO[bytes], q: queue.Queue[str | None]) -> None:
    for raw in iter(stream.readline, b""):
        log.write(raw)
        log.flush()
        q.put(raw.decode("utf-8", "replace").rstrip("\n"))
    q.put(None)


# ---- the demo ------------------------------------------------------------------------------------------

def _size(text: str, what: str) -> tuple[int, int]:
    w, sep, h = text.lower().partition("x")
    if not (sep and w.isdigit() and h.isdigit()) or not (16 <= int(w) <= 1920 and 16 <= int(h) <= 1080):
        raise DemoError(f"{what} must be WxH like 160x120, not {text!r}")
    return int(w), int(h)


class Demo:
    def __init__(self, args: argparse.Namespace, out: Callable[[str], None] | None = None) -> None:
        self.a = args
        self.print = out or (lambda s: print(s, flush=True))
        self.tty = sys.stdout.isatty()
        self.children: dict[str, Child] = {}
        self.lines: queue.Queue[str | None] = queue.Queue()
        self.p = Progress(args.episodes)
        self.t0 = time.monotonic()
        self._live_len = 0
        self._last_live = 0.0
        self._live_text = ""
        self._live_phase = ""
        self.to_show: list[tuple[str, float]] = []

    # -- output ---------------------------------------------------------------------------------
    def say(self, text: str) -> None:
        if self.tty and self._live_len:
            sys.stdout.write("\r" + " " * self._live_len + "\r")
            self._live_len = 0
        self.print(text)

    def live(self, text: str, phase: str = "") -> None:
        """The status line: rewritten in place on a terminal; elsewhere printed when the phase changes,
        or when it changes and 2 s have passed (a log stays readable)."""
        now = time.monotonic()
        if self.tty:
            line = text[:shutil.get_terminal_size((100, 20)).columns - 1]
            sys.stdout.write("\r" + line + " " * max(0, self._live_len - len(line)))
            sys.stdout.flush()
            self._live_len = len(line)
        elif phase != self._live_phase or (text != self._live_text and now - self._last_live >= 2.0):
            self.print(text)
            self._last_live = now
        self._live_text, self._live_phase = text, phase

    def clock(self) -> str:
        s = int(time.monotonic() - self.t0)
        return f"{s // 60}:{s % 60:02d}"

    # -- set-up ---------------------------------------------------------------------------------
    def prepare(self) -> None:
        from egoguide.hw.emulate import write_rig_config
        from egoguide.sim.tasks import TASKS

        a = self.a
        if a.task not in TASKS:
            raise DemoError(f"unknown task {a.task!r}; tasks: {', '.join(TASKS)}")
        if a.episodes < 1:
            raise DemoError("--episodes must be at least 1")
        if not 0.0 <= a.partial <= 1.0:
            raise DemoError("--partial is a probability in [0, 1]")
        if a.dwell <= 0.1 or a.budget < a.dwell:
            raise DemoError("need --dwell > 0.1 s and --budget >= --dwell")
        filters = self.filters_toml()
        self.wrist_size = _size(a.camera, "--camera")
        self.head_size = _size(a.head_camera, "--head-camera")
        self.root = Path(a.out or Path("egoguide-demo") / time.strftime("%Y%m%d-%H%M%S")).absolute()
        if (self.root / "store" / "catalog.sqlite").exists():
            raise DemoError(f"{self.root} already holds a demo dataset; give a new --out")
        for sub in ("config", "logs"):
            (self.root / sub).mkdir(parents=True, exist_ok=True)
        self.run_dir = Path(tempfile.mkdtemp(prefix="egoguide-demo-"))  # notify sockets: short paths
        from egoguide.hw.testing import free_ports

        ws, ctrl, hs, gd, state, exumi = free_ports(6)
        self.ports = {"workstation": ws, "control": ctrl, "headset": hs, "guidance": gd, "state": state,
                      "exumi": exumi}
        self.session = f"demo-{time.strftime('%Y%m%d-%H%M%S')}"
        w, h = self.wrist_size
        cam = f"sim://127.0.0.1:{state}?camera=wrist&width={w}&height={h}&fps=20&wait=0.5"
        self.edge_cfg = write_rig_config(self.root / "config", ("127.0.0.1", ws),
                                         {"headset": hs, "guidance": gd, "control": ctrl, "exumi": exumi}, cam,
                                         encoder=f"sim://127.0.0.1:{state}?wait=0.5")
        self.ws_cfg = self.root / "config" / "workstation.toml"
        self.ws_cfg.write_text(f"""# generated by `egoguide demo`
name = "workstation"
state_dir = {json.dumps(str(self.root))}
status_interval_s = 0.5

[ingest]
urls = ["udp://?bind=127.0.0.1:{ws}"]

[recorder]
session = {json.dumps(self.session)}
scene = {json.dumps("sim:" + a.task)}
operator = "simulated person"
{"" if a.mode == "guided" else "guided = false  # the person ignores the guidance it receives"}

[filters]
{filters}

[[consumers]]
factory = "egoguide.workstation.guidance.service:create"
[consumers.options]
encoders = [{{ name = "builtin" }}]
rate_hz = 10.0
min_items = 10  # a small demo: novelty from the third episode on (the default, 20, waits longer)
""")
        self.env = dict(os.environ)
        self.env.pop("NOTIFY_SOCKET", None)
        self.env.pop("WATCHDOG_USEC", None)
        self.env["PYTHONUNBUFFERED"] = "1"
        for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
            self.env.setdefault(v, "1")  # three processes on a laptop: no thread pools fighting for cores

    def filters_toml(self) -> str:
        """The [filters] table: the defaults, a head-image tolerance for the emulated headset, and --set."""
        import tomllib

        from egoguide.workstation.filters import FilterConfig

        # The edge pairs a head image only within 20 ms of a wrist frame; the emulated headset shares
        # this machine's CPU, so on a busy machine some frames get none.
        lines = {"missing_fraction": "{ head_image = 0.2 }"}
        for item in self.a.set:
            name, sep, value = item.partition("=")
            if not sep or not name.strip():
                raise DemoError(f"--set wants NAME=VALUE, got {item!r}")
            try:
                tomllib.loads(f"v = {value.strip()}")
            except tomllib.TOMLDecodeError:
                value = json.dumps(value.strip())
            lines[name.strip()] = value.strip()
        text = "\n".join(f"{k} = {v}" for k, v in lines.items())
        try:
            FilterConfig.from_dict(tomllib.loads(text))
        except (ValueError, TypeError, tomllib.TOMLDecodeError) as e:
            raise DemoError(f"bad --set: {e}") from None
        return text

    def spawn(self, name: str, argv: list[str], capture: bool = False) -> Child:
        c = Child(name, argv, self.root / "logs" / f"{name}.log", self.run_dir, self.env, capture)
        self.children[name] = c
        return c

    def check_children(self, allow_exit: tuple[str, ...] = ()) -> None:
        for c in self.children.values():
            c.poll_notify()
            rc = c.proc.poll()
            if rc is not None and not (c.name in allow_exit and rc == 0):
                raise DemoError(f"the {c.name} process exited with status {rc}; the end of "
                                f"{c.log_path}:\n{c.tail()}")

    def wait_ready(self, c: Child, timeout: float, what: str) -> None:
        end = time.monotonic() + timeout
        while not c.ready:
            self.check_children()
            self.drain()
            if time.monotonic() > end:
                raise DemoError(f"the {c.name} did not report ready within {timeout:g} s ({what}); the end of "
                                f"{c.log_path}:\n{c.tail()}")
            time.sleep(0.05)

    def start(self) -> None:
        a = self.a
        ports = self.ports
        self.say(f"EgoGuide demo: {a.episodes} {a.mode} demonstration(s) of {a.task} by a simulated person, "
                 f"through the real edge and workstation on 127.0.0.1")
        self.say(f"  output: {self.root}")
        ws = self.spawn("workstation", PY + ["workstation", "run", "--config", str(self.ws_cfg)])
        self.wait_ready(ws, self.a.startup_timeout, "egoguide workstation run")
        self.say(f"  [{self.clock()}] workstation ready: udp 127.0.0.1:{ports['workstation']}, store "
                 f"{self.root / 'store'}, guidance with the built-in encoder")
        hw, hh = self.head_size
        headset = self.spawn("headset", PY + [
            "sim", "headset", "--task", a.task, "--mode", a.mode, "--seed", str(a.seed),
            "--partial", str(a.partial), "--episodes", str(a.episodes),
            "--edge", f"127.0.0.1:{ports['headset']}", "--bind", f"127.0.0.1:{ports['guidance']}",
            "--exumi-port", str(ports["exumi"]), "--state-port", str(ports["state"]),
            "--head-image-hz", "72", "--head-image-size", f"{hw}x{hh}", "--dwell", str(a.dwell),
            "--budget", str(a.budget), "--idle", str(a.idle), "--start-delay", str(a.start_delay),
            "--max-episode-s", str(a.seconds_per_episode)], capture=True)
        edge = self.spawn("edge", PY + ["edge", "run", "--config", str(self.edge_cfg)])
        assert headset.proc.stdout is not None
        threading.Thread(target=_reader, args=(headset.proc.stdout, headset.log, self.lines), daemon=True,
                         name="headset-output").start()
        self.wait_ready(headset, a.startup_timeout, "egoguide sim headset")
        self.wait_ready(edge, a.startup_timeout, "egoguide edge run")
        w, h = self.wrist_size
        self.say(f"  [{self.clock()}] simulated person ready (world state on udp 127.0.0.1:{ports['state']}); edge "
                 f"ready (sim:// wrist camera {w}x{h} at 20 Hz, sim:// gripper encoder, headset on udp "
                 f"127.0.0.1:{ports['headset']})")
        self.say("  the live novelty (0-100, higher = more novel) is what the headset receives as Guidance:")

    # -- running --------------------------------------------------------------------------------
    def drain(self) -> bool:
        """Handle what the headset printed; False once its output has ended."""
        p = self.p
        while True:
            try:
                line = self.lines.get_nowait()
            except queue.Empty:
                self.show_decisions()
                return True
            if line is None:
                self.show_decisions(force=True)
                return False
            now = time.monotonic()
            m = _GUIDANCE.match(line)
            if m:
                p.guidance = Novelty(_num(m[2]), _num(m[3]), _num(m[4]), m[7] or "", m[6], float(m[5]), now)
                p.guidance_count += 1
                if p.guidance_count == 1:
                    self.say(f"  [{self.clock()}] loop closed: EdgeFrames reach the workstation and its Guidance "
                             f"reaches the headset (scored {p.guidance.latency_ms:.0f} ms after the frame arrived)")
                continue
            m = _EVENT.match(line)
            if m:
                ev, eid, frames, reasons = m[1], m[2], int(m[3]), m[4] or ""
                p.last_event_t = now
                if ev == "started":
                    p.started.append(eid)
                    p.start_novelty[eid] = p.guidance
                elif ev in ("accepted", "rejected"):
                    p.decided[eid] = (ev, frames, reasons)
                    self.to_show.append((eid, now))
                continue
            m = _EPISODE.match(line)
            if m:
                p.last_event_t = now
                p.summaries.append(EpisodeLine(int(m[1]), m[2] == "success", int(m[3]), float(m[4]), int(m[5]),
                                               int(m[6] or 0), int(m[7] or 0), m[8] or ""))
            self.show_decisions()

    def show_decisions(self, force: bool = False) -> None:
        """A decision is shown with the person's account of the episode, which the headset prints a
        moment after the recorder's verdict can arrive (or on its own after 2 s)."""
        while self.to_show:
            eid, t = self.to_show[0]
            k = self.p.started.index(eid) + 1 if eid in self.p.started else len(self.p.decided)
            if not (force or len(self.p.summaries) >= k or time.monotonic() - t > 2.0):
                return
            self.to_show.pop(0)
            self.show_decision(eid)

    def show_decision(self, eid: str) -> None:
        p = self.p
        ev, frames, reasons = p.decided[eid]
        k = p.started.index(eid) + 1 if eid in p.started else len(p.decided)
        s = p.summaries[k - 1] if len(p.summaries) >= k else None
        how = ""
        if s is not None:
            how = f"  {'success' if s.success else 'failed'} {s.progress:3d}%  {s.seconds:4.1f} s"
            if s.start_stage:
                how += f"  partial (from subgoal {s.start_stage})"
            if s.tried:
                how += f"  start {s.chose + 1} of {s.tried} ({s.adjusted or 'habit'})"
        nov = p.start_novelty.get(eid)
        at = ""
        if nov is not None and not (nov.wrist is None and nov.head is None and nov.pose is None):
            at = "  novelty at start: " + nov.text()
        codes = re.findall(r"(?:^|,)([a-z_]+): ", reasons)
        why = f"  [{', '.join(dict.fromkeys(codes)) or reasons[:80]}]" if reasons else ""
        self.say(f"  [{self.clock()}] episode {k:>2}/{p.total} {ev:<8} {frames:4d} frames{how}{at}{why}")

    def phase(self) -> tuple[int, str]:
        """(episode number, what the person is doing) as far as the headset's output tells."""
        p = self.p
        recording = len(p.started) > len(p.summaries)
        n = max(1, min(len(p.started) + (0 if recording else 1), p.total))
        if recording:
            return n, "recording"
        if len(p.summaries) >= p.total:
            return n, "finishing"
        return n, "trying starts" if self.a.mode == "guided" else "getting ready"

    def status_text(self) -> str:
        p = self.p
        g = p.guidance
        n, phase = self.phase()
        note = ""
        if g.t and time.monotonic() - g.t > 2.0:
            note = "  (no guidance for 2 s)"
        elif g.status and g.status != "ok":
            first = g.status.split(";")[0].strip()
            note = "  (" + ("no novelty yet: " if g.wrist is None and g.head is None and g.pose is None else "") + \
                (first if len(first) <= 60 else first[:59] + "…") + ")"
        return (f"  [{self.clock()}] {n:>2}/{p.total} {phase:<13}  {g.text()} | {p.accepted} accepted, "
                f"{p.rejected} rejected{note}")

    def run(self) -> None:
        a = self.a
        p = self.p
        first_deadline = time.monotonic() + a.startup_timeout
        p.last_event_t = time.monotonic() + a.start_delay
        open_output = True
        while True:
            if open_output:
                open_output = self.drain()
            self.check_children(allow_exit=("headset",))
            now = time.monotonic()
            if p.guidance_count == 0 and now > first_deadline:
                raise DemoError(f"no Guidance reached the headset within {a.startup_timeout:g} s of start: frames "
                                f"are not getting through edge -> workstation -> edge -> headset. Workstation "
                                f"status: {self.children['workstation'].status or '-'}; edge status: "
                                f"{self.children['edge'].status or '-'}; logs in {self.root / 'logs'}")
            if now - p.last_event_t > a.episode_timeout:
                raise DemoError(f"nothing happened for {a.episode_timeout:g} s (no episode started or ended); "
                                f"edge: {self.children['edge'].status or '-'}; logs in {self.root / 'logs'}")
            if not self.children["headset"].alive and not open_output:
                break  # the person has done every episode
            if p.guidance_count:
                n, phase = self.phase()
                self.live(self.status_text(), f"{n} {phase}")
            time.sleep(0.1)
        if len(p.summaries) < p.total:
            raise DemoError(f"the simulated headset stopped after {len(p.summaries)} of {p.total} episodes; "
                            f"see {self.children['headset'].log_path}")
        self.live(f"  [{self.clock()}] all {p.total} demonstrations done; waiting for the last decisions")

    def wait_decisions(self, timeout: float = 30.0) -> list[Any]:
        """The catalog is the truth: wait until every episode is finalised and decided."""
        from egoguide.workstation.store import Store

        end = time.monotonic() + timeout
        root = self.root / "store"
        while True:
            self.check_children(allow_exit=("headset",))
            store = Store(root, readonly=True)
            try:
                rows = store.catalog.episodes(session=self.session, finalized=False)
            finally:
                store.close()
            open_ = [r for r in rows if r.status in ("recording", "pending")]
            if len(rows) >= len(self.p.started) and not open_:
                return rows
            if time.monotonic() > end:
                raise DemoError(f"{len(open_)} episode(s) still {'/'.join(sorted({r.status for r in open_}))} "
                                f"{timeout:g} s after the last demonstration; see {self.root / 'logs'}")
            time.sleep(0.2)

    def stop_all(self) -> dict[str, int | None]:
        """Edge first (so it does not see its devices vanish), then the person, then the workstation
        (which finalises anything open and saves the guidance memories)."""
        rcs: dict[str, int | None] = {}
        for name, timeout in (("edge", 10.0), ("headset", 5.0), ("workstation", 30.0)):
            c = self.children.get(name)
            if c is not None:
                rcs[name] = c.shutdown(timeout)
        for c in self.children.values():
            c.close()
        if getattr(self, "run_dir", None) is not None:
            shutil.rmtree(self.run_dir, ignore_errors=True)
        return rcs

    # -- results --------------------------------------------------------------------------------
    def report(self, rows: list[Any]) -> int:
        from egoguide.workstation.dataset import stats as S
        from egoguide.workstation.store import Store

        by = ["task", "guided"]
        groups = S.compute(rows, by)
        table = S.table(groups, by)
        self.say("")
        self.say(f"Dataset ({self.root / 'store'}):")
        self.say(table)
        (self.root / "stats.txt").write_text(table + "\n")
        (self.root / "stats.json").write_text(S.to_json(groups) + "\n")
        acc = [r for r in rows if r.status == "accepted"]
        rej = [r for r in rows if r.status == "rejected"]
        with_nov = [r for r in acc if r.novelty_at_start and any(v is not None for v in r.novelty_at_start.values())]
        if with_nov:
            def mean(key: str) -> str:
                vals = [r.novelty_at_start[key] for r in with_nov if r.novelty_at_start.get(key) is not None]
                return f"{sum(vals) / len(vals):.0f}" if vals else "--"
            self.say(f"novelty at the start of the {len(with_nov)} accepted episode(s) that had a memory to compare "
                     f"with (mean, 0-100): wrist {mean('wrist')}, head {mean('head')}, pose {mean('pose')}")
        if rej:
            codes: dict[str, int] = {}
            for r in rej:
                for c in dict.fromkeys(r.reason_codes):
                    codes[c] = codes.get(c, 0) + 1
            self.say(f"rejected by the filters: {len(rej)} ({', '.join(f'{c} {n}' for c, n in codes.items())}); "
                     f"why, frame by frame: egoguide dataset list --store {self.root / 'store'} --status rejected "
                     f"--json")
            if any(c.startswith("missing_") or c == "frames_lost" for c in codes):
                load = os.getloadavg()[0]
                self.say(f"  (frames went missing: the emulated devices share this machine's CPU with everything "
                         f"else, load average {load:.1f} on {os.cpu_count()} cores; a busy machine loses more)")
        if not self.a.no_plots and acc:
            path = S.length_plot(groups, self.root / "episode-lengths.png", by)
            self.say(f"plots: {path}")
            try:
                cov = self.coverage_plot(acc)
                if cov is not None:
                    self.say(f"       {cov}")
            except Exception as e:  # a plot must not turn a good run into a failure
                self.say(f"       (coverage plot skipped: {e})")
        store = Store(self.root / "store", readonly=True)
        try:
            bad = [r.id for r in acc if not store.verify(r.id)[0]]
        finally:
            store.close()
        if bad:
            raise DemoError(f"stored episodes fail verification: {', '.join(bad)}")
        self.say(f"next: egoguide dataset list --store {self.root / 'store'}\n"
                 f"      egoguide dataset export --store {self.root / 'store'} --out {self.root / 'lerobot'}")
        if not acc:
            raise DemoError(f"no episode was accepted ({len(rej)} rejected); see egoguide dataset list --store "
                            f"{self.root / 'store'}")
        return 0

    def coverage_plot(self, acc: list[Any]) -> Path | None:
        from egoguide.workstation.guidance.config import GuidanceConfig
        from egoguide.workstation.guidance.coverage import dataset_features, plot_projection
        from egoguide.workstation.guidance.engine import GuidanceEngine
        from egoguide.workstation.store import Store

        store = Store(self.root / "store", readonly=True)
        meter = GuidanceEngine(GuidanceConfig(persist=False))
        eps = [store.load_episode(r.id) for r in acc]
        try:
            half = max(1, len(eps) // 2)
            sets = {f"accepted episodes 1-{half}": dataset_features(eps[:half], meter)[0]}
            if len(eps) > half:
                sets[f"accepted episodes {half + 1}-{len(eps)}"] = dataset_features(eps[half:], meter)[0]
            return plot_projection(sets, self.root / "coverage.png")
        finally:
            for ep in eps:
                ep.close()
            store.close()
            meter.close()


def cmd_demo(args: argparse.Namespace) -> int:
    demo = Demo(args)
    stop = {"sig": 0}

    def on_signal(signum: int, _frame: Any) -> None:
        stop["sig"] = signum
        raise KeyboardInterrupt

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    rows: list[Any] | None = None
    rc = 1
    try:
        demo.prepare()
        demo.start()
        demo.run()
        rows = demo.wait_decisions()
    except DemoError as e:
        demo.say(f"egoguide demo: FAILED: {e}")
    except KeyboardInterrupt:
        demo.say(f"egoguide demo: interrupted ({signal.Signals(stop['sig']).name if stop['sig'] else 'Ctrl-C'}); "
                 "stopping the processes")
        rc = 130
    finally:
        try:
            rcs = demo.stop_all()
        finally:
            for s, h in old.items():
                signal.signal(s, h)
    if rows is None:
        if demo.children:
            demo.say(f"logs: {demo.root / 'logs'}")
        return rc
    accepted = sum(r.status == "accepted" for r in rows)
    bad = {n: v for n, v in rcs.items() if v not in (0, -signal.SIGTERM)}
    try:
        demo.report(rows)
    except DemoError as e:
        demo.say(f"egoguide demo: FAILED: {e}")
        return 1
    if bad:
        demo.say("egoguide demo: FAILED: process(es) did not stop cleanly: "
                 + ", ".join(f"{n} (status {v})" for n, v in bad.items()) + f"; logs in {demo.root / 'logs'}")
        return 1
    demo.say(f"egoguide demo: done in {demo.clock()}: {len(rows)} episode(s) recorded, {accepted} accepted by "
             f"the filters; output in {demo.root}")
    return 0
