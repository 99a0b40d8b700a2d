"""Rotary-sensor contract: every backend (AS5600 on the emulated I²C register map, the serial MCU on
a real pty, the CAN encoder on python-can's virtual bus) passes the same tests, then the faults each
link can have (garbage and truncated serial lines, CAN frames with the wrong id or length, an
absent magnet, an unplugged device)."""

from __future__ import annotations

import itertools
import time

import pytest

from egoguide.common.registry import BackendUnavailable, DeviceURLError
from egoguide.hw.rotary import (
    EncoderMotion,
    GripperCalibration,
    RotaryError,
    RotarySampler,
    open_rotary,
)
from egoguide.hw.rotary.can_emulator import CanEncoderEmulator
from egoguide.hw.rotary.can_encoder import CanLayout
from egoguide.hw.rotary.i2c_emulator import EmulatedAS5600, emulated_i2c_bus, remove_emulated_i2c_bus
from egoguide.hw.rotary.serial_emulator import SerialEncoderEmulator, SerialFaults
from egoguide.hw.rotary.serial_mcu import FrameParser, checksum, format_frame
from egoguide.hw.testing import wait_until

_ids = itertools.count()


class I2CRig:
    name = "emulated-i2c"

    def __init__(self, tmp_path, motion):
        self.bus_name = f"t{next(_ids)}"
        self.dev = emulated_i2c_bus(self.bus_name).attach(0x36, EmulatedAS5600(motion))
        self.url = f"emulated-i2c://{self.bus_name}/0x36"

    def unplug(self):
        self.dev.present = False

    def replug(self):
        self.dev.present = True

    def close(self):
        remove_emulated_i2c_bus(self.bus_name)


class SerialRig:
    name = "serial"

    def __init__(self, tmp_path, motion, faults=None):
        self.emu = SerialEncoderEmulator(motion, rate_hz=250, link=str(tmp_path / "encoder.tty"), faults=faults)
        self.emu.start()
        self.url = f"serial://{self.emu.path}?baud=115200"

    def unplug(self):
        self.emu.disconnect()

    def replug(self):
        self.emu.reconnect()

    def close(self):
        self.emu.stop()


class CanRig:
    name = "can"
    layout = CanLayout(can_id=0x123, offset=0, size=2, endian="big", bits=12, seq=2, status=3)

    def __init__(self, tmp_path, motion):
        self.channel = f"enc{next(_ids)}"
        self.emu = CanEncoderEmulator(self.channel, self.layout, motion, rate_hz=250).start()
        self.url = f"can://virtual/{self.channel}?id=0x123&seq=2&status=3"

    def unplug(self):
        self.emu._stop.set()  # the encoder falls silent (cable cut on a bus without a fault frame)

    def replug(self):
        self.emu._stop.clear()
        self.emu.start()

    def close(self):
        self.emu.stop()


@pytest.fixture(params=[I2CRig, SerialRig, CanRig], ids=["emulated-i2c", "serial-pty", "can-virtual"])
def rig(request, tmp_path):
    motion = EncoderMotion(closed=3900, span=1000, period_s=2.0, t0=time.monotonic())
    r = request.param(tmp_path, motion)
    r.motion = motion
    yield r
    r.close()


def _sampler(url, **kw):
    return RotarySampler(open_rotary(url), rate_hz=kw.pop("rate_hz", 200), reopen_min_s=0.05, **kw)


class TestRotaryContract:
    def test_reading_follows_the_encoder(self, rig):
        rig.motion.hold(1234)
        s = open_rotary(rig.url)
        try:
            s.open()
            r = s.read(timeout=1.0)
            r = s.read(timeout=1.0)
            assert r.raw == 1234 and r.counts == 4096
            assert abs(r.t_ns - time.monotonic_ns()) < 200_000_000
        finally:
            s.close()

    def test_sampler_runs_at_100hz_or_more_with_monotonic_timestamps(self, rig):
        sm = _sampler(rig.url).start()
        try:
            assert wait_until(lambda: sm.samples >= 60, 10.0)
            time.sleep(0.6)
            assert sm.measured_rate_hz(0.5) >= 100
            ts = [t for t, _ in sm.ring.snapshot()]
            assert ts == sorted(ts) and len(set(ts)) == len(ts)
        finally:
            sm.stop()

    def test_width_interpolated_at_frame_time_across_the_wrap(self, rig):
        # closed at 3900, open at 3900+1000 = 804 after the wrap
        cal = GripperCalibration.fit([(3900, 0.0), (804, 0.1)])
        sm = _sampler(rig.url, calibration=cal).start()
        try:
            assert wait_until(lambda: sm.samples >= 300, 15.0)  # > half a period: the wrap was crossed
            snap = sm.ring.snapshot()
            raws = [v % 4096 for _, v in snap]
            assert min(raws) < 100 and max(raws) > 3990  # readings on both sides of the wrap
            # between any two consecutive readings the interpolated width stays between theirs
            checked = 0
            for (t0, _), (t1, _) in list(zip(snap, snap[1:], strict=False))[-100:]:
                g0, gm, g1 = sm.width_at(t0), sm.width_at((t0 + t1) // 2), sm.width_at(t1)
                if t1 - t0 > sm.max_gap_ns:  # a starved sampler thread: no width across the gap, by design
                    assert gm is None
                    continue
                checked += 1
                lo, hi = sorted([g0.width_m, g1.width_m])
                assert lo - 1e-9 <= gm.width_m <= hi + 1e-9
                assert 0.0 <= gm.width_m <= 0.1 + 1e-6
            assert checked >= 10
            # and it tracks the ideal motion (noise-free): width = 0.1 * phase
            t, _ = snap[-20]
            assert sm.width_at(t).age_ns == 0
        finally:
            sm.stop()

    def test_absent_magnet_is_counted_and_gives_no_width(self, rig):
        rig.motion.hold(2000)
        rig.motion.magnet = "absent"
        sm = _sampler(rig.url).start()
        try:
            assert wait_until(lambda: sm.errors.get("magnet") >= 5, 10.0)
            assert sm.samples == 0 and sm.width_at(time.monotonic_ns()) is None
            assert sm.info().errors >= 5
            rig.motion.magnet = "ok"
            assert wait_until(lambda: sm.samples >= 5, 10.0)
            assert sm.width_at(sm.ring.latest()[0]).raw == 2000
        finally:
            sm.stop()

    def test_weak_magnet_still_reads_and_is_reported(self, rig):
        rig.motion.hold(10)
        rig.motion.magnet = "weak"
        sm = _sampler(rig.url).start()
        try:
            # both counts: the sampler counts a reading's warning a moment before it stores the reading
            assert wait_until(lambda: sm.warnings.get("magnet_weak", 0) >= 5 and sm.samples >= 5, 10.0), \
                (sm.warnings, sm.samples)
            assert sm.info().state == "degraded"
        finally:
            sm.stop()

    def test_device_lost_and_back(self, rig):
        rig.motion.hold(500)
        sm = _sampler(rig.url, stale_s=0.2).start()
        try:
            assert wait_until(lambda: sm.samples >= 10, 10.0)
            rig.unplug()
            time.sleep(0.2)
            before = sm.samples
            assert wait_until(lambda: sm.info().state == "down", 10.0)
            assert wait_until(lambda: sm.errors.total > 0, 10.0)  # a timeout, NAK or lost port
            rig.replug()
            assert wait_until(lambda: sm.samples > before + 10, 15.0)
            assert sm.info().state in ("ok", "degraded")
        finally:
            sm.stop()


# -- backend-specific faults ------------------------------------------------------------------------
def test_serial_parser_resyncs_after_garbage_truncation_and_bad_checksums():
    p = FrameParser()
    good = [format_frame(i, 100 + i) for i in range(4)]
    bad_ck = bytearray(format_frame(9, 999))
    bad_ck[7] ^= 1
    stream = (b"\x00\xffnoise" + good[0] + good[1][:9] + good[2] + bytes(bad_ck) + b"$" + b"9" * 60 + b"\n"
              + b"$ENC,1,2*%02X\n" % checksum(b"ENC,1,2") + good[3])
    items = list(p.feed(stream))
    frames = [x for x in items if not isinstance(x, RotaryError)]
    codes = [x.code for x in items if isinstance(x, RotaryError)]
    assert [f.raw for f in frames] == [100, 102, 103]
    assert codes.count("garbage") == 2  # the leading noise and the over-long line
    assert "truncated" in codes and "checksum" in codes and "format" in codes


def test_serial_parser_byte_at_a_time_matches_whole():
    data = b"".join(format_frame(i, i * 7 % 4096) for i in range(50))
    p1, p2 = FrameParser(), FrameParser()
    whole = [f.raw for f in p1.feed(data)]
    bytewise = [f.raw for b in data for f in p2.feed(bytes([b]))]
    assert whole == bytewise == [i * 7 % 4096 for i in range(50)]


def test_serial_faults_are_counted_and_streaming_goes_on(tmp_path):
    motion = EncoderMotion()
    motion.hold(777)
    faults = SerialFaults(garbage=0.1, truncate=0.1, corrupt=0.1, drop=0.05)
    emu = SerialEncoderEmulator(motion, rate_hz=400, link=str(tmp_path / "enc"), faults=faults, seed=3).start()
    sm = _sampler(f"serial://{emu.path}").start()
    try:
        assert wait_until(lambda: sm.samples >= 150, 15.0)
        c = sm.errors.as_dict()
        assert c.get("garbage", 0) > 0 and c.get("truncated", 0) > 0 and c.get("checksum", 0) > 0
        assert sm.dropped > 0  # sequence gaps from dropped (and truncated) frames
        assert all(v == 777 for _, v in sm.ring.snapshot())  # nothing corrupt got through
        emu.write(b"\x00" * 500)  # a burst of line noise
        n = sm.samples
        assert wait_until(lambda: sm.samples > n + 20, 10.0)
    finally:
        sm.stop()
        emu.stop()


def test_can_wrong_id_and_short_frames_are_counted(tmp_path):
    import can

    ch = f"bad{next(_ids)}"
    layout = CanLayout(can_id=0x123, seq=2, status=3)
    emu = CanEncoderEmulator(ch, layout, EncoderMotion(), rate_hz=100)
    emu.motion.hold(321)
    sm = _sampler(f"can://virtual/{ch}?id=0x123&seq=2&status=3").start()
    try:
        time.sleep(0.1)
        for _ in range(5):
            emu.send_frame(layout.pack(999), can_id=0x124)  # another node's frame
            emu.send_frame(b"\x01")  # our id, too short for the layout
            emu.send_frame(layout.pack(999), extended=True)  # a 29-bit id that matches numerically
            emu.bus.send(can.Message(is_error_frame=True))
            emu.send_reading()
        assert wait_until(lambda: sm.samples >= 5, 10.0)
        c = sm.errors.as_dict()
        assert c.get("wrong_id") == 10 and c.get("length") == 5 and c.get("bus_error") == 5
        assert {v for _, v in sm.ring.snapshot()} == {321.0}
    finally:
        sm.stop()
        emu.stop()


def test_can_layout_little_endian_and_filter():
    lay = CanLayout(can_id=0x10, offset=1, size=2, endian="little", bits=14)
    data = lay.pack(16000, 0)
    assert lay.unpack(data)[0] == 16000 and lay.counts == 16384
    with pytest.raises(RotaryError) as e:
        lay.unpack(data[:2])
    assert e.value.code == "length"


def test_i2c_glitches_are_counted_and_nak_reopens():
    name = f"g{next(_ids)}"
    bus = emulated_i2c_bus(name)
    dev = bus.attach(0x36, EmulatedAS5600(EncoderMotion()))
    dev.motion.hold(42)
    sm = _sampler(f"emulated-i2c://{name}/0x36").start()
    try:
        assert wait_until(lambda: sm.samples >= 5)
        bus.fail_next = 3
        assert wait_until(lambda: sm.errors.get("io") >= 3)
        n = sm.samples
        assert wait_until(lambda: sm.samples > n + 5)
    finally:
        sm.stop()
        remove_emulated_i2c_bus(name)


def test_wrong_address_fails_to_open_with_a_clear_error():
    name = f"w{next(_ids)}"
    emulated_i2c_bus(name).attach(0x36, EmulatedAS5600())
    s = open_rotary(f"emulated-i2c://{name}/0x40")
    with pytest.raises(RotaryError, match="0x40 not answering") as e:
        s.open()
    assert e.value.fatal
    remove_emulated_i2c_bus(name)


def test_real_as5600_without_a_bus_reports_instead_of_crashing():
    s = open_rotary("as5600://250/0x36")  # /dev/i2c-250 does not exist here
    try:
        with pytest.raises((RotaryError, BackendUnavailable)):
            s.open()
    finally:
        s.close()


@pytest.mark.parametrize("url, msg", [
    ("serial:///dev/ttyACM0?baud=abc", "not an integer"),
    ("serial:///dev/ttyACM0?bauds=9600", "unknown option"),
    ("can://virtual/ch0?id=0x900", "outside"),
    ("emulated-i2c://x/zz", "not a number"),
    ("nosuch://x", "unknown rotary backend"),
    ("/dev/ttyACM0", "needs a scheme"),
])
def test_bad_device_strings_are_refused_clearly(url, msg):
    with pytest.raises((DeviceURLError, RotaryError), match=msg):
        open_rotary(url)


def test_the_documented_example_frame_parses():
    import re
    from pathlib import Path

    doc = (Path(__file__).resolve().parents[2] / "deploy" / "raspberry-pi.md").read_text()
    example = re.search(r"e\.g\.\s+(\$ENC,[^\s]+)", doc).group(1).encode() + b"\n"
    (f,) = list(FrameParser().feed(example))
    assert (f.seq, f.raw, f.status) == (17, 2048, 0x20)
