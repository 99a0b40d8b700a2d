"""Test support shared by the tests, the benchmarks and the demo; nothing here runs on a rig.

- Synthetic EdgeFrame streams (``Scene``): a textured scene seen by a wrist and a head camera on
  smooth paths, for the store, filters and exporter where no rig (real or emulated) is involved. The
  JPEGs are real (OpenCV-encoded) and differ per frame; poses move smoothly at hand speed, so the
  static filters accept a clean stream, and each fault (a pose jump, a blurred or dark image, a
  dropped modality) can be injected where a test wants it.
- Loopback plumbing: ``free_ports``, ``wait_until``.
- Services as real processes: ``ServiceProcess`` runs ``egoguide … run`` under a notify socket of its
  own (``NotifySocket``), as systemd runs a ``Type=notify`` unit, and waits for READY=1.
- The emulated rig's edge config: ``RigPorts`` and ``edge_config`` (emulated devices, free ports),
  written with ``write_toml`` for a process or read by ``edge.config.config_from_dict`` in a test.

Only ``protocol`` and ``common`` of ours may be imported here (this is ``hw``); OpenCV and torch are
imported where used, so that importing this module stays cheap.
"""

from __future__ import annotations

import contextlib
import math
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np

from egoguide.protocol import EdgeFrame, Image, Missing, Pose

FRAME_NS = 50_000_000  # 20 Hz


def texture(h: int, w: int, seed: int) -> np.ndarray:
    """A sharp, moderately lit BGR texture (blocks + edges), the kind of scene the blur check passes."""
    g = np.random.default_rng(seed)
    cells = g.integers(40, 215, size=(max(h // 16, 2), max(w // 16, 2), 3), dtype=np.uint8)
    import cv2

    img = cv2.resize(cells, (w, h), interpolation=cv2.INTER_NEAREST)
    noise = g.integers(-12, 13, size=img.shape, dtype=np.int16)
    return np.clip(img.astype(np.int16) + noise, 0, 255).astype(np.uint8)


def encode_jpeg(img: np.ndarray, quality: int = 85) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()


@dataclass
class SceneConfig:
    width: int = 160
    height: int = 120
    pool: int = 8  # distinct JPEGs per view, cycled (encoding every frame would dominate a benchmark)
    quality: int = 85
    seed: int = 0
    task: str = "pick cube"
    partial: bool = False
    blur_frames: set[int] = field(default_factory=set)  # frame numbers given a blurred wrist image
    dark_frames: set[int] = field(default_factory=set)  # frame numbers given a black wrist image
    jump_frames: set[int] = field(default_factory=set)  # frame numbers where the wrist pose teleports
    drop: dict[int, int] = field(default_factory=dict)  # frame number -> Missing bits to drop
    corrupt_jpeg_frames: set[int] = field(default_factory=set)  # wrist JPEG cut in half (undecodable)


class Scene:
    """Makes frames; ``frames(n, start_index, t0_ns, recording)`` yields EdgeFrames at 20 Hz."""

    def __init__(self, cfg: SceneConfig | None = None) -> None:
        import cv2

        self.cfg = c = cfg or SceneConfig()
        self._wrist = [encode_jpeg(texture(c.height, c.width, c.seed * 1000 + i), c.quality) for i in range(c.pool)]
        self._head = [encode_jpeg(texture(c.height, c.width, c.seed * 1000 + 500 + i), c.quality)
                      for i in range(c.pool)]
        base = texture(c.height, c.width, c.seed * 1000 + 999)
        self._blurred = encode_jpeg(cv2.GaussianBlur(base, (0, 0), 6.0), c.quality)
        self._dark = encode_jpeg(np.zeros((c.height, c.width, 3), np.uint8), c.quality)

    def wrist_pose(self, k: int) -> Pose:
        t = k * FRAME_NS / 1e9
        p = (0.4 + 0.1 * math.sin(0.8 * t), 0.1 * math.cos(0.6 * t), 0.2 + 0.05 * math.sin(1.1 * t))
        yaw = 0.3 * math.sin(0.5 * t)
        if k in self.cfg.jump_frames:
            p = (p[0] + 0.8, p[1], p[2])  # 0.8 m in one frame = 16 m/s: a tracking glitch
        return Pose(p, (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)))

    def head_pose(self, k: int) -> Pose:
        t = k * FRAME_NS / 1e9
        pitch = 0.2 + 0.05 * math.sin(0.3 * t)
        return Pose((0.0, 0.02 * math.sin(0.4 * t), 1.5), (math.sin(pitch / 2), 0.0, 0.0, math.cos(pitch / 2)))

    def frame(self, k: int, index: int, t_ns: int, recording: bool = True) -> EdgeFrame:
        c = self.cfg
        w = self._wrist[k % c.pool]
        if k in c.blur_frames:
            w = self._blurred
        if k in c.dark_frames:
            w = self._dark
        if k in c.corrupt_jpeg_frames:
            w = w[: len(w) // 2]  # the header (and its size) survives, the scan data does not
        drop = c.drop.get(k, 0)
        f = EdgeFrame(
            index=index, t_ns=t_ns,
            wrist_image=None if drop & Missing.WRIST_IMAGE else Image(w, c.width, c.height),
            head_image=None if drop & Missing.HEAD_IMAGE else Image(self._head[k % c.pool], c.width, c.height),
            head_image_t_ns=t_ns - 7_000_000,
            wrist_pose=None if drop & Missing.WRIST_POSE else self.wrist_pose(k),
            head_pose=None if drop & Missing.HEAD_POSE else self.head_pose(k),
            pose_t_ns=t_ns + 2_000_000, pairing_error_ns=2_000_000,
            gripper_width_m=None if drop & Missing.GRIPPER else 0.04 + 0.03 * math.sin(k / 10),
            encoder_raw=1000 + k, recording=recording, partial=c.partial, task=c.task,
            missing=int(drop),
        )
        return f

    def frames(self, n: int, start_index: int = 0, t0_ns: int = 1_000_000_000_000,
               recording: bool = True) -> Iterator[EdgeFrame]:
        for k in range(n):
            yield self.frame(k, start_index + k, t0_ns + k * FRAME_NS, recording)


def with_recording(f: EdgeFrame, recording: bool) -> EdgeFrame:
    return replace(f, recording=recording)


# ---- loopback plumbing ----------------------------------------------------------------------------

def free_ports(n: int = 1, kind: Literal["udp", "tcp"] = "udp") -> list[int]:
    """``n`` distinct ports free on 127.0.0.1, held together while picking so they differ. Another
    process may take one before it is used; on loopback in a test that race is not worth more."""
    stype = {"udp": socket.SOCK_DGRAM, "tcp": socket.SOCK_STREAM}[kind]
    socks: list[socket.socket] = []
    try:
        for _ in range(n):
            s = socket.socket(socket.AF_INET, stype)
            socks.append(s)
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def free_udp_port() -> int:
    return free_ports(1, "udp")[0]


def wait_until(pred: Callable[[], Any], timeout: float = 10.0, step: float = 0.02) -> bool:
    """Poll ``pred`` until it is true or ``timeout`` s pass; its last value, as a bool. The timeout is a
    bound for a failing run, not a measurement: a passing one returns as soon as ``pred`` holds."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(step)
    return bool(pred())


@contextlib.contextmanager
def one_thread() -> Iterator[None]:
    """torch on one intra-op thread: the test suite shares two cores, more threads only spin."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(n)


# ---- services as real processes --------------------------------------------------------------------

EGOGUIDE = [sys.executable, "-m", "egoguide.cli.main"]  # the `egoguide` command of this interpreter

# What systemd (or a session under it) may have set for us; a child must see only its own socket.
_SYSTEMD_ENV = ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID", "INVOCATION_ID", "JOURNAL_STREAM")


class ServiceError(RuntimeError):
    """A service process died, or did not say what was waited for in time."""


class NotifySocket:
    """A stand-in for systemd's notify socket: the datagrams ``sd_notify`` sends, split into lines.

    ``wait_for`` reads on from where the previous match was, so a test can follow a service through
    READY=1, then a later STATUS=, then STOPPING=1; ``lines`` keeps everything received.
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(self.path))
        self.lines: list[str] = []
        self._seen = 0  # lines before this index were looked at by an earlier wait_for

    def receive(self, timeout: float = 0.0) -> list[str]:
        """Wait up to ``timeout`` s for a datagram, then take whatever else is queued; their lines."""
        got: list[str] = []
        self.sock.settimeout(max(timeout, 0.0))  # 0: do not block
        while True:
            try:
                data = self.sock.recv(65536)
            except (BlockingIOError, TimeoutError):
                break
            got += data.decode("utf-8", "replace").splitlines()
            self.sock.settimeout(0.0)
        self.lines += got
        return got

    def wait_for(self, pattern: str, timeout: float = 15.0, alive: Callable[[], str | None] | None = None) -> str:
        """The first line from here on that matches the regular expression ``pattern`` at its start.
        ``alive`` returns why to give up early (the process died), or None to go on waiting."""
        def match() -> str | None:
            for i in range(self._seen, len(self.lines)):
                if re.match(pattern, self.lines[i]):
                    self._seen = i + 1
                    return self.lines[i]
            self._seen = len(self.lines)
            return None

        end = time.monotonic() + timeout
        while (line := match()) is None:
            why = alive() if alive else None
            if why is None and time.monotonic() >= end:
                why = f"nothing within {timeout:g} s"
            if why is not None:
                self.receive()  # what it said before it went
                if (line := match()) is not None:
                    return line
                raise ServiceError(f"no notify line matching {pattern!r}: {why}; got {self.lines}")
            self.receive(min(0.1, max(end - time.monotonic(), 0.001)))
        return line

    def close(self) -> None:
        self.sock.close()
        with contextlib.suppress(OSError):
            self.path.unlink()


class ServiceProcess:
    """A service (``egoguide edge run``, ``workstation run``, ``robot-bridge run`` …) as a real process
    under its own notify socket, with stdout and stderr in one log file.

        with ServiceProcess(EGOGUIDE + ["edge", "run", "--config", str(cfg)], tmp_path, "edge") as edge:
            edge.wait_ready()
            ...
            assert edge.stop() == 0, edge.tail()

    The log is a file, not a pipe, so a chatty service never blocks on a full pipe nobody reads;
    every error says how the process ended and the end of its log.
    """

    def __init__(self, argv: list[str], workdir: Path, name: str = "service", *, watchdog_usec: int = 0,
                 env: Mapping[str, str] | None = None, log: Path | None = None, group: bool = False,
                 die_with_parent: bool = False, pipe_stdout: bool = False) -> None:
        """``group``: the process leads a process group of its own, and ``stop``/``close`` signal the
        whole group (a rig whose children spawn children); ``die_with_parent``: Linux SIGTERMs it when
        this process dies, even by SIGKILL; ``pipe_stdout``: stdout is a pipe (``proc.stdout``) for a
        caller that reads what it prints, stderr still goes to the log."""
        self.name = name
        self.argv = list(argv)
        workdir = Path(workdir)
        workdir.mkdir(parents=True, exist_ok=True)
        self.log_path = log or workdir / f"{name}.log"
        self.notify = NotifySocket(workdir / f"{name}.notify")
        child_env = {k: v for k, v in os.environ.items() if k not in _SYSTEMD_ENV}
        child_env.update(NOTIFY_SOCKET=str(self.notify.path), PYTHONUNBUFFERED="1")
        if watchdog_usec:
            child_env["WATCHDOG_USEC"] = str(watchdog_usec)
        child_env.update(env or {})
        self.group = group
        from egoguide.common.service import die_with_parent as _pdeath

        with open(self.log_path, "ab") as fh:
            self.proc = subprocess.Popen(self.argv, stdout=subprocess.PIPE if pipe_stdout else fh,
                                         stderr=fh if pipe_stdout else subprocess.STDOUT, env=child_env,
                                         stdin=subprocess.DEVNULL, process_group=0 if group else None,
                                         preexec_fn=_pdeath() if die_with_parent else None)

    @property
    def pid(self) -> int:
        return self.proc.pid

    @property
    def returncode(self) -> int | None:
        return self.proc.poll()

    def output(self) -> str:
        """Everything the process wrote so far (stdout and stderr interleaved)."""
        try:
            return self.log_path.read_text(errors="replace")
        except OSError:
            return ""

    def tail(self, n: int = 20) -> str:
        lines = self.output().splitlines()[-n:]
        return "\n".join("    | " + ln for ln in lines) or "    | (no output)"

    def _dead(self) -> str | None:
        rc = self.proc.poll()
        return None if rc is None else f"the {self.name} process exited with status {rc}"

    def wait_for(self, pattern: str, timeout: float = 15.0) -> str:
        """The next notify line matching ``pattern``; a ServiceError with the log's end if the process
        dies first or nothing comes in time."""
        try:
            return self.notify.wait_for(pattern, timeout, alive=self._dead)
        except ServiceError as e:
            raise ServiceError(f"{self.name} ({' '.join(self.argv[-4:])}): {e}\nthe end of {self.log_path}:\n"
                               f"{self.tail()}") from None

    def wait_ready(self, timeout: float = 30.0) -> str:
        return self.wait_for("READY=1", timeout)

    def send_signal(self, sig: int = signal.SIGTERM) -> None:
        if self.group:  # the whole group, stragglers of an exited leader included
            try:
                os.killpg(self.proc.pid, sig)
            except (ProcessLookupError, PermissionError):
                pass
        elif self.proc.poll() is None:
            self.proc.send_signal(sig)

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 20.0) -> int:
        """Send ``sig`` and wait for the exit status; a process that outlives ``timeout`` is killed and
        that is a ServiceError (a service must stop on SIGTERM)."""
        self.send_signal(sig)
        try:
            return self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            raise ServiceError(f"the {self.name} process did not stop within {timeout:g} s of signal {sig}; "
                               f"the end of {self.log_path}:\n{self.tail()}") from None

    def close(self) -> None:
        """Kill the process if it still runs (a test that failed half-way), close the notify socket."""
        if self.group:
            self.send_signal(signal.SIGKILL)
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self.notify.close()

    def __enter__(self) -> ServiceProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def verify_unit(unit: Path, workdir: Path) -> list[str]:
    """``systemd-analyze verify`` of a unit from ``deploy/systemd``, with its ExecStart pointed at this
    interpreter's ``egoguide`` (verify insists that it exists); the problems it reports, if any."""
    exe = Path(sys.executable).with_name("egoguide")
    copy = Path(workdir) / unit.name
    copy.write_text(unit.read_text().replace("/opt/egoguide/.venv/bin/egoguide", str(exe)))
    r = subprocess.run([shutil.which("systemd-analyze") or "systemd-analyze", "verify", str(copy)],
                       capture_output=True, text=True, timeout=60, cwd=workdir)
    problems = [x for x in r.stderr.splitlines() if unit.name in x or "Unknown" in x]
    if r.returncode != 0:
        problems.append(f"systemd-analyze exited with status {r.returncode}: {r.stderr.strip()}")
    return problems


# ---- the emulated rig's edge config ----------------------------------------------------------------

@dataclass(frozen=True)
class RigPorts:
    """The loopback ports of one edge and its peers: where it hears the headset (HeadsetPackets and
    exUMI text), where the headset hears guidance, the edge's control port and the workstation's."""

    headset: int
    guidance: int
    control: int
    exumi: int
    workstation: int

    @classmethod
    def free(cls) -> RigPorts:
        return cls(*free_ports(5))

    def as_dict(self) -> dict[str, int]:
        return {"headset": self.headset, "guidance": self.guidance, "control": self.control,
                "exumi": self.exumi, "workstation": self.workstation}


def edge_config(ports: RigPorts, camera: str | Mapping[str, Any] = "synthetic://?width=160&height=120&fps=20",
                encoder: str | Mapping[str, Any] = "", exumi: bool = True,
                **sections: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
    """An edge config (the tables of ``edge.toml``) for a rig on loopback: the camera and the encoder
    (a device URL, or their whole table; the synthetic camera and no encoder by default), the headset
    and the workstation on ``ports``. Each keyword is a table merged over these, e.g.
    ``merge={"state_hold_s": 0.5}``; ``exumi=False`` leaves the exUMI text port closed."""
    d: dict[str, dict[str, Any]] = {
        "edge": {"sender": "edge-test"},
        "camera": {"device": camera} if isinstance(camera, str) else dict(camera),
        "encoder": {"device": encoder} if isinstance(encoder, str) else dict(encoder),
        "headset": {"bind": f"127.0.0.1:{ports.headset}",
                    "exumi_bind": f"127.0.0.1:{ports.exumi}" if exumi else "",
                    "guidance_port": ports.guidance},
        "workstation": {"url": f"udp://127.0.0.1:{ports.workstation}?bind=127.0.0.1:{ports.control}"},
    }
    for name, table in sections.items():
        d.setdefault(name, {}).update(table)
    return d


def write_toml(path: Path, tables: Mapping[str, Mapping[str, Any]]) -> Path:
    """Tables of scalars, lists and inline tables as a TOML file (enough for our configs; the standard
    library reads TOML but does not write it)."""
    def val(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str | Path):
            return '"' + str(v).replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, list | tuple):
            return "[" + ", ".join(val(x) for x in v) + "]"
        if isinstance(v, Mapping):
            return "{" + ", ".join(f'"{k}" = {val(x)}' for k, x in v.items()) + "}"
        return repr(v)

    lines: list[str] = []
    for sec, body in tables.items():
        lines.append(f"[{sec}]")
        lines += [f"{k} = {val(v)}" for k, v in body.items()]
    Path(path).write_text("\n".join(lines) + "\n")
    return Path(path)
