"""``egoguide calibrate gripper``: map the encoder's raw angle to the finger opening.

    egoguide calibrate gripper --device serial:///dev/ttyACM0 --open-mm 88 --out /var/lib/egoguide/gripper.json

Guided capture (closed, fully open, optional known widths); the fit is ``hw.rotary.GripperCalibration``,
the file the edge loads as ``encoder.calibration``.
"""

from __future__ import annotations

import argparse
import math
import time
from collections.abc import Callable


# -- gripper --------------------------------------------------------------------------------------
def add_gripper(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "gripper", help="map the encoder's raw angle to the finger opening in metres",
        description="Guided capture: close the gripper, open it fully, optionally hold it at known widths "
                    "(e.g. on gauge blocks); fits raw angle -> width (wrap-around aware) and writes the "
                    "calibration file the edge loads (encoder.calibration in edge.toml).")
    p.add_argument("--device", required=True, help="the encoder's device string, as in edge.toml")
    p.add_argument("--out", "-o", required=True, metavar="FILE", help="calibration file to write (JSON)")
    p.add_argument("--open-mm", type=float, help="finger opening when fully open, mm (asked if not given)")
    p.add_argument("--closed-mm", type=float, default=0.0, help="opening when closed, mm (default 0)")
    p.add_argument("--width-mm", type=float, action="append", default=[],
                   help="an extra known opening to capture, mm (repeatable)")
    p.add_argument("--samples", type=int, default=50, help="readings averaged per position (default 50)")
    p.add_argument("--max-spread", type=float, default=8.0,
                   help="refuse a capture whose readings spread more than this many counts (hold still)")
    p.add_argument("--yes", "-y", action="store_true", help="do not ask; capture each position after --settle s")
    p.add_argument("--settle", type=float, default=2.0, help="with --yes: seconds to wait before each capture")
    p.set_defaults(func=cmd_gripper)


class CaptureError(RuntimeError):
    pass


def capture(sensor, n: int, max_spread: float, timeout_s: float = 5.0) -> tuple[float, float, int]:
    """Average ``n`` readings (circular mean); returns (raw, spread in counts, errors seen)."""
    from egoguide.common.registry import DeviceError
    from egoguide.hw.rotary import circular_mean, wrapped_diff

    raws: list[float] = []
    errors = 0
    last_err = ""
    end = time.monotonic() + timeout_s
    while len(raws) < n:
        if time.monotonic() > end:
            raise CaptureError(f"only {len(raws)} of {n} readings in {timeout_s:g} s"
                               + (f" (last error: {last_err})" if last_err else ""))
        try:
            r = sensor.read(timeout=0.5)
        except DeviceError as e:
            errors += 1
            last_err = str(e)
            if e.fatal:
                raise CaptureError(f"encoder lost: {e}") from None
            continue
        raws.append(float(r.raw))
        if not sensor.streaming:
            time.sleep(0.005)
    mean = circular_mean(raws, sensor.counts)
    spread = max(abs(wrapped_diff(x, mean, sensor.counts)) for x in raws)
    if spread > max_spread:
        raise CaptureError(f"readings spread over ±{spread:.0f} counts: hold the gripper still and try again")
    return mean, spread, errors


def cmd_gripper(args: argparse.Namespace, ask: Callable[[str], str] = input,
                out: Callable[[str], None] = print) -> int:
    from egoguide.common.registry import DeviceError
    from egoguide.hw.rotary import CalibrationError, GripperCalibration, open_rotary

    try:
        sensor = open_rotary(args.device)
        sensor.open()
    except DeviceError as e:
        out(f"error: cannot use the encoder: {e}")
        return 1
    try:
        open_mm = args.open_mm
        if open_mm is None and not args.yes:
            text = ask("Finger opening when fully open, in mm (measure it with calipers): ").strip()
            try:
                open_mm = float(text)
            except ValueError:
                out(f"error: {text!r} is not a number")
                return 2
        if open_mm is None or not (0 < open_mm < 1000) or not math.isfinite(open_mm):
            out("error: give the fully open width with --open-mm")
            return 2
        steps = [("closed", "Close the gripper fully", args.closed_mm),
                 ("open", "Open the gripper fully", open_mm)]
        steps += [(f"{w:g} mm", f"Hold the gripper at {w:g} mm", w) for w in args.width_mm]
        points: list[tuple[float, float]] = []
        for name, prompt, mm in steps:
            for attempt in range(3):
                if args.yes:
                    out(f"{prompt}; capturing in {args.settle:g} s ...")
                    time.sleep(args.settle)
                else:
                    ask(f"{prompt}, hold it still, then press Enter ")
                try:
                    raw, spread, errs = capture(sensor, args.samples, args.max_spread)
                    break
                except CaptureError as e:
                    out(f"  {name}: {e}")
                    if attempt == 2:
                        return 1
            out(f"  {name}: raw {raw:7.1f} (±{spread:.0f} counts{f', {errs} bad readings' if errs else ''})"
                f" -> {mm:g} mm")
            points.append((raw, mm / 1000.0))
        try:
            cal = GripperCalibration.fit(points, sensor.counts, source=args.device)
        except CalibrationError as e:
            out(f"error: {e}")
            return 1
        path = cal.save(args.out)
    finally:
        sensor.close()
    d = "increases" if cal.direction > 0 else "decreases"
    out(f"calibration: travel {cal.travel:.0f} counts ({360 * cal.travel / cal.counts:.1f}°), the angle {d} as "
        f"the gripper opens, {1e6 * cal.max_width_m / cal.travel:.1f} µm per count; written to {path}")
    out(f"set [encoder] calibration = \"{path}\" in edge.toml (the edge loads it at start)")
    return 0


# fisheye, handeye, ego-camera, latency: registered by egoguide.calibration.cli (import order = help order)
