"""``egoguide edge``: run the edge service, check a config, or listen to what an edge sends.

    egoguide edge run --config /etc/egoguide/edge.toml
    egoguide edge check --config edge.toml
    egoguide edge listen --bind 127.0.0.1:7720          # print EdgeFrames / DeviceStatus as they arrive
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time

log = logging.getLogger("egoguide.edge")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("edge", help="the Raspberry Pi edge service: capture, merge and stream",
                       description="The edge service: wrist camera, gripper encoder and headset merged into "
                                   "EdgeFrames streamed to the workstation.")
    es = p.add_subparsers(dest="edge_command", metavar="ACTION")
    r = es.add_parser("run", help="run the service (systemd Type=notify aware)")
    r.add_argument("--config", "-c", required=True, metavar="FILE", help="edge TOML config (see deploy/edge.example.toml)")
    r.add_argument("--frames", type=int, default=0, help="stop after this many frames (0: run until stopped)")
    r.set_defaults(func=cmd_run)
    c = es.add_parser("check", help="validate a config file and print it resolved")
    c.add_argument("--config", "-c", required=True, metavar="FILE", help="edge TOML config to check")
    c.set_defaults(func=cmd_check)
    li = es.add_parser("listen", help="receive and print what an edge sends (a stand-in workstation)")
    li.add_argument("--bind", default="127.0.0.1:7720", help="HOST:PORT to listen on (default 127.0.0.1:7720)")
    li.add_argument("--key-file", help="verify HMAC tags with this key")
    li.add_argument("--count", type=int, default=0, help="exit after this many EdgeFrames (0: until Ctrl-C)")
    li.add_argument("--timeout", type=float, default=0.0, help="exit with status 1 if nothing came for this long")
    li.add_argument("--json", action="store_true", help="one JSON object per line")
    li.set_defaults(func=cmd_listen)
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])


def cmd_check(args: argparse.Namespace) -> int:
    import dataclasses

    from egoguide.edge.config import ConfigError, load_config

    try:
        cfg = load_config(args.config)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    d = dataclasses.asdict(cfg)
    print(json.dumps(d, indent=2))
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    from egoguide.common.registry import DeviceError
    from egoguide.common.service import Service
    from egoguide.edge.config import ConfigError, load_config
    from egoguide.edge.service import EdgeService
    from egoguide.protocol import load_key
    from egoguide.protocol.transport import TransportError

    try:
        cfg = load_config(args.config)
        key = load_key(cfg.edge.key_file) if cfg.edge.key_file else None
    except (ConfigError, OSError, ValueError) as e:
        log.error("%s", e)
        return 2
    svc = Service("egoguide-edge")
    svc.install_signal_handlers()
    edge = EdgeService(cfg, key)
    rc = 0
    try:
        edge.start()
    except (DeviceError, TransportError, OSError, ValueError) as e:
        log.error("cannot start: %s", e)
        svc.stop(f"failed: {e}")
        return 1
    try:
        if not edge.wait_ready(cfg.edge.ready_timeout_s, svc.stop_event):
            log.warning("not every device delivered data within %.0f s; starting degraded: %s",
                        cfg.edge.ready_timeout_s, edge.status_line())
        svc.ready(edge.status_line())
        failures = 0
        while not svc.stopping:
            try:
                edge.step()
                edge.maybe_send_status()
                failures = 0
            except Exception as e:  # noqa: BLE001 - one bad frame must not end the stream...
                failures += 1
                edge.errors.add("loop", f"{type(e).__name__}: {e}")
                if failures >= 50:  # ... but a loop that keeps failing is broken: let systemd restart us
                    log.exception("the frame loop failed %d times in a row; exiting", failures)
                    rc = 1
                    break
                svc.wait(0.01)
            svc.tick(edge.status_line())
            if args.frames and edge.index >= args.frames:
                svc.request_stop("frame count reached")
    finally:
        edge.close()
        svc.stop(f"stopped after {edge.frames_sent} frames ({svc.stop_reason or 'done'})")
    log.info("edge stopped (%s) after %d frames", svc.stop_reason or "done", edge.frames_sent)
    return rc


def cmd_listen(args: argparse.Namespace) -> int:
    from egoguide.protocol import DeviceStatus, EdgeFrame, Missing, load_key
    from egoguide.protocol.pretty import to_jsonable
    from egoguide.protocol.transport import open_transport

    key = load_key(args.key_file) if args.key_file else None
    t = open_transport(f"udp://?bind={args.bind}", key=key, sender="listener", clock="listener")
    n = 0
    last = time.monotonic()
    try:
        while True:
            r = t.recv(timeout=0.2)
            if r is None:
                if args.timeout and time.monotonic() - last > args.timeout:
                    print(f"nothing received for {args.timeout:g} s", file=sys.stderr)
                    return 1
                continue
            last = time.monotonic()
            m = r.msg
            if args.json:
                print(json.dumps({"type": r.env.type, "sender": r.env.sender, "recv_t_ns": r.recv_t_ns,
                                  "body": to_jsonable(m, images="summary")}), flush=True)
            elif isinstance(m, EdgeFrame):
                miss = ",".join(Missing(m.missing).names()) or "-"
                w = f"{m.gripper_width_m * 1000:.1f}mm" if m.gripper_width_m is not None else "-"
                pe = f"{m.pairing_error_ns / 1e6:+.1f}ms" if m.pairing_error_ns is not None else "-"
                img = f"{len(m.wrist_image.data) // 1024}KiB" if m.wrist_image else "-"
                print(f"frame {m.index} from {r.env.sender} age={(r.recv_t_ns - m.t_ns) / 1e6:.1f}ms wrist={img} "
                      f"gripper={w} pairing={pe} rec={int(m.recording)} missing={miss}", flush=True)
            elif isinstance(m, DeviceStatus):
                print("status " + "; ".join(f"{d.name}={d.state}" for d in m.devices) + f" | {m.status}", flush=True)
            else:
                print(f"{r.env.type} from {r.env.sender}", flush=True)
            if isinstance(m, EdgeFrame):
                n += 1
                if args.count and n >= args.count:
                    return 0
    except KeyboardInterrupt:
        return 0
    finally:
        t.close()
