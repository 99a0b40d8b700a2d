"""``egoguide emulate``: emulated devices as real processes, for a laptop without hardware.

    egoguide emulate headset --edge 127.0.0.1:7710 --offset-ms 250 --skew-ppm 50 --jitter-ms 3
    egoguide emulate encoder --link /tmp/encoder.tty          # a serial encoder MCU on a pty
    egoguide emulate rig                                       # headset + encoder + edge, on loopback

``rig`` starts three processes (the headset emulator, the serial encoder emulator, and the edge
service with a generated config whose camera is the synthetic scene) and prints where the EdgeFrames
go; ``egoguide edge listen`` (or the workstation) receives them.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shlex
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from egoguide.protocol.channels import (
    EDGE_CONTROL_PORT,
    EDGE_FRAME_PORT,
    EXUMI_PORT,
    HEADSET_GUIDANCE_PORT,
    HEADSET_PORT,
)

log = logging.getLogger("egoguide.emulate")


def _hostport(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not port.isdigit():
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {text!r}")
    return host or "127.0.0.1", int(port)


def _pair(text: str) -> tuple[float, float]:
    a, sep, b = text.partition(":")
    try:
        return float(a), float(b)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected A:B numbers, got {text!r}") from None


def _size(text: str) -> tuple[int, int]:
    w, sep, h = text.lower().partition("x")
    if not sep or not w.isdigit() or not h.isdigit():
        raise argparse.ArgumentTypeError(f"expected WxH, got {text!r}")
    return int(w), int(h)


def _loopback_only(addr: tuple[str, int], what: str) -> None:
    try:
        ip = socket.gethostbyname(addr[0])
    except OSError:
        raise SystemExit(f"{what}: cannot resolve {addr[0]!r}") from None
    if not ip.startswith("127."):
        log.warning("%s %s is not on loopback: emulated traffic will leave this machine", what, ip)


def add_headset_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--edge", type=_hostport, default=("127.0.0.1", HEADSET_PORT),
                   help=f"where the edge listens for headset packets (default 127.0.0.1:{HEADSET_PORT})")
    p.add_argument("--bind", type=_hostport, default=("127.0.0.1", HEADSET_GUIDANCE_PORT),
                   help=f"our socket: we send from it and receive guidance on it (default 127.0.0.1:{HEADSET_GUIDANCE_PORT})")
    p.add_argument("--exumi", action="store_true", help="send exUMI text datagrams (EE,Y,...) instead of HeadsetPackets")
    p.add_argument("--exumi-port", type=int, default=EXUMI_PORT)
    p.add_argument("--rate", type=float, default=72.0, help="packets per second (default 72)")
    p.add_argument("--offset-ms", type=float, default=0.0, help="headset clock minus edge clock")
    p.add_argument("--skew-ppm", type=float, default=0.0, help="headset clock rate error")
    p.add_argument("--latency-ms", type=float, default=1.0, help="one-way network delay, both directions")
    p.add_argument("--jitter-ms", type=float, default=0.0, help="extra uniform 0..J ms delay per datagram")
    p.add_argument("--loss", type=float, default=0.0, help="datagram loss probability, each direction")
    p.add_argument("--reorder", type=float, default=0.0, help="probability a packet is held back 1.5 periods")
    p.add_argument("--duplicate", type=float, default=0.0, help="probability a packet is sent twice")
    p.add_argument("--head-image-hz", type=float, default=72.0, help="head images per second (0: none)")
    p.add_argument("--head-image-size", type=_size, default=(160, 120))
    p.add_argument("--recording", default="off", help="on, off, or cycle:REC_S:IDLE_S (default off)")
    p.add_argument("--task", default="", help="task name in the packets")
    p.add_argument("--silence", type=_pair, action="append", default=[], metavar="START:DURATION",
                   help="go silent for DURATION s at START s (repeatable)")
    p.add_argument("--jump", type=_pair, action="append", default=[], metavar="AT:MS",
                   help="step the headset clock by MS ms at AT s (repeatable)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--key-file", help="HMAC key (the edge's key file)")
    p.add_argument("--sender", default="headset-emu")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("emulate", help="emulated headset, encoder, or a whole rig on loopback",
                       description="Emulated devices over real sockets and ptys, for a machine with no hardware.")
    es = p.add_subparsers(dest="emulate_command", metavar="WHAT")

    h = es.add_parser("headset", help="a headset sending HeadsetPackets at 72 Hz and printing guidance")
    add_headset_args(h)
    h.add_argument("--duration", type=float, default=0.0, help="seconds to run (0: until stopped)")
    h.add_argument("--truth-file", help="write the clock and trajectory parameters (JSON) here")
    h.add_argument("--quiet", action="store_true", help="do not print received guidance")
    h.set_defaults(func=cmd_headset)

    e = es.add_parser("encoder", help="a serial encoder MCU on a pty (speaks the serial framing)")
    e.add_argument("--link", required=True, help="symlink to create for the pty (open it as serial://LINK)")
    e.add_argument("--rate", type=float, default=200.0)
    e.add_argument("--closed", type=int, default=3900, help="raw angle when closed")
    e.add_argument("--span", type=int, default=1000, help="counts from closed to fully open")
    e.add_argument("--period", type=float, default=4.0, help="seconds per open/close cycle")
    e.add_argument("--noise", type=float, default=0.0, help="noise, counts (std)")
    e.add_argument("--garbage", type=float, default=0.0, help="probability of garbage bytes per frame")
    e.add_argument("--truncate", type=float, default=0.0, help="probability of a truncated frame")
    e.add_argument("--corrupt", type=float, default=0.0, help="probability of a bad checksum")
    e.add_argument("--duration", type=float, default=0.0)
    e.set_defaults(func=cmd_encoder)

    r = es.add_parser("rig", help="headset + encoder + edge service as processes on loopback")
    r.add_argument("--workstation", type=_hostport, default=("127.0.0.1", EDGE_FRAME_PORT),
                   help=f"where the edge sends EdgeFrames (default 127.0.0.1:{EDGE_FRAME_PORT})")
    r.add_argument("--dir", help="folder for the generated config, pty link, logs (default: a temp folder)")
    r.add_argument("--ports", default="default", choices=["default", "auto"],
                   help="default: the standard ports; auto: free ports (several rigs on one machine)")
    r.add_argument("--duration", type=float, default=0.0, help="seconds to run (0: until Ctrl-C)")
    r.add_argument("--offset-ms", type=float, default=250.0)
    r.add_argument("--skew-ppm", type=float, default=50.0)
    r.add_argument("--jitter-ms", type=float, default=3.0)
    r.add_argument("--loss", type=float, default=0.0)
    r.add_argument("--recording", default="cycle:20:5", help="the headset's recording state (default cycle:20:5)")
    r.add_argument("--task", default="pick and place")
    r.add_argument("--camera", default="synthetic://?width=640&height=480&fps=20",
                   help="the edge's camera device string")
    r.add_argument("--metrics-file", help="the edge writes its per-frame timings here at exit")
    r.add_argument("--headset-args", default="", help="extra arguments for the headset emulator (quoted)")
    r.set_defaults(func=cmd_rig)
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])


def headset_config(args: argparse.Namespace):
    from egoguide.protocol import load_key

    from .headset import HeadsetEmulatorConfig

    return HeadsetEmulatorConfig(
        edge=args.edge, bind=args.bind, exumi=args.exumi, exumi_port=args.exumi_port, rate_hz=args.rate,
        offset_ms=args.offset_ms, skew_ppm=args.skew_ppm, latency_ms=args.latency_ms, jitter_ms=args.jitter_ms,
        loss=args.loss, reorder=args.reorder, duplicate=args.duplicate, head_image_hz=args.head_image_hz,
        head_image_size=args.head_image_size, seed=args.seed, recording=args.recording, task=args.task,
        silences=list(args.silence), jumps=list(args.jump),
        key=load_key(args.key_file) if args.key_file else None, sender=args.sender,
        quiet=getattr(args, "quiet", False))


def cmd_headset(args: argparse.Namespace) -> int:
    from .headset import HeadsetEmulator
    from .service import Service

    cfg = headset_config(args)
    _loopback_only(cfg.edge, "--edge")
    svc = Service("headset-emulator")
    svc.install_signal_handlers()
    emu = HeadsetEmulator(cfg)
    if args.truth_file:
        emu.write_truth(args.truth_file)
    emu.start()
    kind = "exUMI datagrams" if cfg.exumi else "HeadsetPackets"
    print(f"headset emulator: {kind} at {cfg.rate_hz:g} Hz to {cfg.edge[0]}:{cfg.exumi_port if cfg.exumi else cfg.edge[1]}"
          f", listening on {cfg.bind[0]}:{emu.transport.local_addr[1]}", flush=True)
    svc.ready("sending")
    end = time.monotonic() + args.duration if args.duration else None
    try:
        while not svc.stopping and (end is None or time.monotonic() < end):
            svc.wait(0.2)
    finally:
        emu.stop()
        svc.stop()
    print("headset emulator stats: " + json.dumps(emu.stats.__dict__), file=sys.stderr, flush=True)
    return 0


def cmd_encoder(args: argparse.Namespace) -> int:
    from .rotary import EncoderMotion
    from .rotary.serial_emulator import SerialEncoderEmulator, SerialFaults
    from .service import Service

    svc = Service("encoder-emulator")
    svc.install_signal_handlers()
    motion = EncoderMotion(closed=args.closed, span=args.span, period_s=args.period, noise=args.noise)
    emu = SerialEncoderEmulator(motion, args.rate, args.link,
                                SerialFaults(garbage=args.garbage, truncate=args.truncate, corrupt=args.corrupt))
    emu.start()
    print(f"encoder emulator: {args.rate:g} Hz on {emu.port} (open serial://{args.link})", flush=True)
    svc.ready("streaming")
    end = time.monotonic() + args.duration if args.duration else None
    try:
        while not svc.stopping and (end is None or time.monotonic() < end):
            svc.wait(0.2)
    finally:
        emu.stop()
        svc.stop()
    return 0


def _free_ports(n: int) -> list[int]:
    socks, ports = [], []
    for _ in range(n):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        socks.append(s)
        ports.append(s.getsockname()[1])
    for s in socks:
        s.close()
    return ports


def rig_calibration(closed: int = 3900, span: int = 1000, open_width_m: float = 0.088):
    """The calibration of the emulated encoder's gripper (what `calibrate gripper` would measure)."""
    from .rotary import GripperCalibration

    return GripperCalibration.fit([(closed, 0.0), ((closed + span) % 4096, open_width_m)], 4096,
                                  source="emulated encoder")


def write_rig_config(d: Path, workstation: tuple[str, int], ports: dict[str, int], camera: str,
                     metrics_file: str = "", encoder: str = "", extra: str = "") -> Path:
    cal = d / "gripper.json"
    rig_calibration().save(cal)
    toml = f"""# generated by `egoguide emulate rig`
[edge]
sender = "edge-emu"
metrics_file = "{metrics_file}"
ready_timeout_s = 5.0

[camera]
device = "{camera}"
jpeg_quality = 80

[encoder]
device = "{encoder or f'serial://{d / "encoder.tty"}?baud=115200'}"
rate_hz = 200
calibration = "{cal}"

[headset]
bind = "127.0.0.1:{ports['headset']}"
exumi_bind = "127.0.0.1:{ports['exumi']}"
guidance_port = {ports['guidance']}

[workstation]
url = "udp://{workstation[0]}:{workstation[1]}?bind=127.0.0.1:{ports['control']}"
{extra}"""
    p = d / "edge.toml"
    p.write_text(toml)
    return p


def cmd_rig(args: argparse.Namespace) -> int:
    from .service import Service

    _loopback_only(args.workstation, "--workstation")
    d = Path(args.dir) if args.dir else Path(tempfile.mkdtemp(prefix="egoguide-rig-"))
    d.mkdir(parents=True, exist_ok=True)
    if args.ports == "auto":
        a = _free_ports(4)
        ports = {"headset": a[0], "guidance": a[1], "control": a[2], "exumi": a[3]}
    else:
        ports = {"headset": HEADSET_PORT, "guidance": HEADSET_GUIDANCE_PORT, "control": EDGE_CONTROL_PORT,
                 "exumi": EXUMI_PORT}
    cfg_path = write_rig_config(d, args.workstation, ports, args.camera, args.metrics_file or "")
    py = [sys.executable, "-m", "egoguide.cli.main"]
    link = d / "encoder.tty"
    cmds = {
        "encoder": py + ["emulate", "encoder", "--link", str(link)],
        "headset": py + ["emulate", "headset", "--edge", f"127.0.0.1:{ports['headset']}",
                         "--bind", f"127.0.0.1:{ports['guidance']}", "--exumi-port", str(ports["exumi"]),
                         "--offset-ms", str(args.offset_ms), "--skew-ppm", str(args.skew_ppm),
                         "--jitter-ms", str(args.jitter_ms), "--loss", str(args.loss),
                         "--recording", args.recording, "--task", args.task,
                         "--truth-file", str(d / "headset-truth.json")] + shlex.split(args.headset_args),
        "edge": py + ["edge", "run", "--config", str(cfg_path)],
    }
    svc = Service("emulated-rig")
    svc.install_signal_handlers()
    procs: dict[str, subprocess.Popen] = {}
    env = dict(os.environ)
    env.pop("NOTIFY_SOCKET", None)  # the children are not the unit; only we talk to systemd
    try:
        for name in ("encoder", "headset", "edge"):
            log_f = open(d / f"{name}.log", "wb")
            procs[name] = subprocess.Popen(cmds[name], stdout=log_f, stderr=subprocess.STDOUT, env=env,
                                           start_new_session=True)
            log_f.close()
            if name == "encoder":
                end = time.monotonic() + 10
                while not link.exists() and time.monotonic() < end and procs[name].poll() is None:
                    time.sleep(0.05)
        print(f"emulated rig in {d}\n"
              f"  EdgeFrames + DeviceStatus -> udp {args.workstation[0]}:{args.workstation[1]}"
              f"   (see them: egoguide edge listen --bind {args.workstation[0]}:{args.workstation[1]})\n"
              f"  headset emulator -> edge 127.0.0.1:{ports['headset']}, guidance back to 127.0.0.1:{ports['guidance']}\n"
              f"  encoder emulator on serial://{link}; edge control port 127.0.0.1:{ports['control']}\n"
              f"  config {cfg_path}; logs {d}/{{edge,headset,encoder}}.log", flush=True)
        svc.ready(f"rig running in {d}")
        end = time.monotonic() + args.duration if args.duration else None
        while not svc.stopping and (end is None or time.monotonic() < end):
            for name, p in procs.items():
                if p.poll() is not None:
                    print(f"{name} exited with status {p.returncode}; see {d / (name + '.log')}", file=sys.stderr)
                    svc.request_stop(f"{name} exited")
            svc.wait(0.2)
    finally:
        for name in ("edge", "headset", "encoder"):  # the edge first, so it does not see its devices vanish
            p = procs.get(name)
            if p is None:
                continue
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
            try:
                p.wait(timeout=5)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        svc.stop()
    failed = [n for n, p in procs.items() if p.returncode not in (0, -signal.SIGTERM)]
    return 1 if failed else 0
