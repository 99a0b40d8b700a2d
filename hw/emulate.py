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
import logging
import socket
from pathlib import Path

from egoguide.protocol.channels import (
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


def headset_config(args: argparse.Namespace):
    from egoguide.hw.headset import HeadsetEmulatorConfig
    from egoguide.protocol import load_key

    return HeadsetEmulatorConfig(
        edge=args.edge, bind=args.bind, exumi=args.exumi, exumi_port=args.exumi_port, rate_hz=args.rate,
        offset_ms=args.offset_ms, skew_ppm=args.skew_ppm, latency_ms=args.latency_ms, jitter_ms=args.jitter_ms,
        loss=args.loss, reorder=args.reorder, duplicate=args.duplicate, head_image_hz=args.head_image_hz,
        head_image_size=args.head_image_size, seed=args.seed, recording=args.recording, task=args.task,
        silences=list(args.silence), jumps=list(args.jump),
        key=load_key(args.key_file) if args.key_file else None, sender=args.sender,
        quiet=getattr(args, "quiet", False))


def rig_calibration(closed: int = 3900, span: int = 1000, open_width_m: float = 0.088):
    """The calibration of the emulated encoder's gripper (what `calibrate gripper` would measure)."""
    from egoguide.hw.rotary import GripperCalibration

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


