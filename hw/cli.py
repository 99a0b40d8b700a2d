"""``egoguide emulate headset | encoder | rig``: the emulated devices on loopback (``emulate.py``)."""

from __future__ import annotations

import argparse
import json
import os
import shlex
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from egoguide.hw.emulate import (
    _hostport,
    _loopback_only,
    add_headset_args,
    headset_config,
    write_rig_config,
)
from egoguide.protocol.channels import (
    EDGE_CONTROL_PORT,
    EDGE_FRAME_PORT,
    EXUMI_PORT,
    HEADSET_GUIDANCE_PORT,
    HEADSET_PORT,
)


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


def cmd_headset(args: argparse.Namespace) -> int:
    from egoguide.common.service import Service
    from egoguide.hw.headset import HeadsetEmulator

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
    from egoguide.common.service import Service
    from egoguide.hw.rotary import EncoderMotion
    from egoguide.hw.rotary.serial_emulator import SerialEncoderEmulator, SerialFaults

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


def cmd_rig(args: argparse.Namespace) -> int:
    from egoguide.common.service import Service, die_with_parent

    _loopback_only(args.workstation, "--workstation")
    d = Path(args.dir) if args.dir else Path(tempfile.mkdtemp(prefix="egoguide-rig-"))
    d.mkdir(parents=True, exist_ok=True)
    if args.ports == "auto":
        from egoguide.hw.testing import free_ports

        a = free_ports(4)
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
                                           start_new_session=True, preexec_fn=die_with_parent())
            log_f.close()
            if name == "encoder":
                ready_by = time.monotonic() + 10
                while not link.exists() and time.monotonic() < ready_by and procs[name].poll() is None:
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
            proc = procs.get(name)
            if proc is None:
                continue
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        svc.stop()
    failed = [n for n, p in procs.items() if p.returncode not in (0, -signal.SIGTERM)]
    return 1 if failed else 0
