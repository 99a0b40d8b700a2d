#!/usr/bin/env python3
"""Regenerate the golden vectors in this folder: ``python protocol/vectors/generate.py [OUT_DIR]``.

Deterministic: fixed field values, fixed envelope stamps, a documented test key, and JPEGs written by
the tiny baseline encoder below (no libjpeg, so the bytes do not depend on the machine). Each vector is
``NAME.bin`` (the message as it travels) and ``NAME.json``:

- good vectors: the decoded envelope and body (``egoguide.protocol.pretty.envelope_to_jsonable``), plus
  ``key_hex`` when the message is authenticated, and ``reencode``: whether encoding the JSON-built
  message with the same envelope fields gives back the ``.bin`` byte for byte (false for vectors made by
  hand to show what a receiver must accept: absent fields, float32 numbers, a newer minor version);
- ``bad_*`` vectors: ``{"error": CODE, "key_hex": ..., "note": ...}``: decoding must raise the
  ``ProtocolError`` whose ``code`` is CODE.

The tests (tests/protocol/test_protocol_vectors.py) check both directions and that this script reproduces the
committed files exactly. SPEC.md §11 describes the set.
"""

from __future__ import annotations

import json
import struct
import sys
from pathlib import Path
from typing import Any

import msgpack

from egoguide.protocol import (
    DeviceInfo,
    DeviceStatus,
    EdgeFrame,
    Guidance,
    HeadsetPacket,
    Heartbeat,
    Image,
    Pose,
    RecorderEvent,
    RobotCommand,
    RobotState,
    RobotTarget,
    TaskList,
    TimeSyncReply,
    TimeSyncRequest,
    decode_envelope,
    encode,
)
from egoguide.protocol.messages import CLOCK_UNCERTAINTY_UNKNOWN
from egoguide.protocol.pretty import envelope_to_jsonable

TEST_KEY = bytes(range(32))  # 000102...1f: the documented test key (SPEC.md §3.2); never use it on a rig
T0 = 1_700_000_000_000_000_000  # envelope time stamps: 2023-11-14T22:13:20Z in ns
EPOCH = 1_700_000_000_000_000  # sender start time in µs


# -- a minimal baseline JPEG writer -----------------------------------------------------------------
def tiny_jpeg(width: int, height: int, seed: int = 0) -> bytes:
    """A valid baseline greyscale JPEG of flat 8x8 blocks (DC coefficients only), deterministically.

    Quantisation 8 everywhere, so block value p (0..255) has the DC coefficient p - 128. DC Huffman
    table: the 12 categories as 4-bit codes 0000..1011; AC table: end-of-block only, code "0".
    """
    out = bytearray(b"\xff\xd8")
    out += b"\xff\xe0" + struct.pack(">H", 16) + b"JFIF\x00\x01\x01\x00\x00\x01\x00\x01\x00\x00"
    out += b"\xff\xdb" + struct.pack(">H", 67) + b"\x00" + bytes([8] * 64)
    out += b"\xff\xc0" + struct.pack(">HBHHB", 11, 8, height, width, 1) + b"\x01\x11\x00"
    dc_bits = [0, 0, 0, 12] + [0] * 12
    out += b"\xff\xc4" + struct.pack(">H", 2 + 1 + 16 + 12) + b"\x00" + bytes(dc_bits) + bytes(range(12))
    ac_bits = [1] + [0] * 15
    out += b"\xff\xc4" + struct.pack(">H", 2 + 1 + 16 + 1) + b"\x10" + bytes(ac_bits) + b"\x00"
    out += b"\xff\xda" + struct.pack(">HB", 8, 1) + b"\x01\x00" + b"\x00\x3f\x00"
    bits: list[int] = []
    prev = 0
    for by in range((height + 7) // 8):
        for bx in range((width + 7) // 8):
            p = (bx * 37 + by * 59 + seed * 17) % 200 + 28
            dc = p - 128
            diff, prev = dc - prev, dc
            cat = abs(diff).bit_length()
            bits += [(cat >> (3 - i)) & 1 for i in range(4)]
            extra = diff if diff >= 0 else diff + (1 << cat) - 1
            bits += [(extra >> (cat - 1 - i)) & 1 for i in range(cat)]
            bits.append(0)  # EOB
    bits += [1] * (-len(bits) % 8)
    for i in range(0, len(bits), 8):
        byte = int("".join(map(str, bits[i:i + 8])), 2)
        out.append(byte)
        if byte == 0xFF:
            out.append(0)  # byte stuffing
    out += b"\xff\xd9"
    return bytes(out)


# -- the vectors ------------------------------------------------------------------------------------
def _poses() -> tuple[Pose, Pose]:
    head = Pose((0.1, 1.55, -0.25), (0.0, 0.6, 0.0, 0.8))
    wrist = Pose((0.32, 1.1, 0.05), (0.5, 0.5, 0.5, 0.5))
    return head, wrist


def good_messages() -> list[tuple[str, Any, dict[str, Any]]]:
    """(name, message, envelope stamps) for every vector our encoder writes."""
    head, wrist = _poses()
    wrist_img = Image(tiny_jpeg(32, 24, seed=1), 32, 24)
    head_img = Image(tiny_jpeg(24, 16, seed=2), 24, 16)
    hs = {"sender": "quest-01", "clock": "headset", "epoch": EPOCH}
    ed = {"sender": "edge-01", "clock": "edge", "epoch": EPOCH + 1}
    ws = {"sender": "ws", "clock": "workstation", "epoch": EPOCH + 2}
    rb = {"sender": "bridge", "clock": "bridge", "epoch": EPOCH + 3}
    return [
        ("heartbeat", Heartbeat(role="edge"), {**ed, "seq": 1, "t_ns": T0}),
        ("heartbeat_status", Heartbeat(role="headset", uptime_s=12.5, status="tracking"),
         {**hs, "seq": 2, "t_ns": T0 + 1}),
        ("headset_packet", HeadsetPacket(
            t_ns=5_000_000_123, head=head, wrist=wrist, buttons=1 | 2, trigger=0.25, recording=True,
            task="pick-cup", head_image=head_img, head_image_t_ns=4_990_000_000), {**hs, "seq": 42, "t_ns": T0 + 2}),
        ("headset_packet_defaults", HeadsetPacket(t_ns=5_013_888_000, head=head, wrist=wrist),
         {**hs, "seq": 43, "t_ns": T0 + 3}),
        ("headset_packet_auth", HeadsetPacket(
            t_ns=5_027_777_000, head=head, wrist=wrist, head_valid=True, wrist_valid=False, buttons=4,
            partial=True, task="sort"), {**hs, "seq": 44, "t_ns": T0 + 4, "key": TEST_KEY}),
        ("edge_frame", EdgeFrame(
            index=1234, t_ns=81_000_000_000, wrist_image=wrist_img, head_image=head_img,
            head_image_t_ns=80_990_000_000, wrist_pose=wrist, head_pose=head, pose_t_ns=81_003_000_000,
            pairing_error_ns=3_000_000, gripper_width_m=0.0425, encoder_raw=2047, clock_offset_ns=-250_000_000,
            clock_uncertainty_ns=400_000, recording=True, task="pick-cup", buttons=1, missing=0),
         {**ed, "seq": 1234, "t_ns": T0 + 5}),
        ("edge_frame_unsynced", EdgeFrame(index=3, t_ns=80_000_000_000, wrist_image=wrist_img,
                                          clock_offset_ns=-249_000_000, clock_uncertainty_ns=CLOCK_UNCERTAINTY_UNKNOWN,
                                          missing=2 | 4 | 8 | 32 | 64), {**ed, "seq": 3, "t_ns": T0 + 16}),
        ("edge_frame_missing", EdgeFrame(index=1235, t_ns=81_050_000_000, wrist_image=wrist_img,
                                         missing=2 | 4 | 8 | 32), {**ed, "seq": 1235, "t_ns": T0 + 6}),
        ("guidance", Guidance(
            frame_index=1234, frame_t_ns=81_000_000_000, wrist_novelty=72.5, head_novelty=12.0,
            pose_novelty=99.75, memory_sizes={"wrist": 1200, "head": 800, "pose": 4000}, latency_ms=38.5,
            status="novel grasp", recorder_state="recording", episode_id="ep-0007"), {**ws, "seq": 77, "t_ns": T0 + 7}),
        ("guidance_defaults", Guidance(frame_index=0, frame_t_ns=0), {**ws, "seq": 78, "t_ns": T0 + 8}),
        ("device_status", DeviceStatus(devices=[
            DeviceInfo(name="camera", rate_hz=20.0, backend="v4l2"),
            DeviceInfo(name="encoder", state="degraded", rate_hz=96.5, drops=3, errors=1,
                       last_error="CRC mismatch", backend="serial")], uptime_s=360.25, frames_sent=7200,
            status="ok"), {**ed, "seq": 1236, "t_ns": T0 + 9}),
        ("recorder_event", RecorderEvent(
            event="rejected", episode_id="ep-0007", rig="edge-01", task="pick-cup", frames=412,
            duration_s=20.6, reasons=["headset tracking lost for 1.2 s", "gripper never closed"],
            detail="auto-filter"), {**ws, "seq": 79, "t_ns": T0 + 10}),
        ("time_sync_request", TimeSyncRequest(id=9, t1_ns=1_000_000), {**ed, "seq": 1237, "t_ns": T0 + 11}),
        ("time_sync_reply", TimeSyncReply(id=9, t1_ns=1_000_000, t2_ns=5_250_100_000, t3_ns=5_250_150_000),
         {**hs, "seq": 45, "t_ns": T0 + 12}),
        ("robot_state", RobotState(
            t_ns=9_000_000_000, tcp_pose=Pose((0.4, 0.0, 0.3), (1.0, 0.0, 0.0, 0.0)), gripper_width_m=0.08,
            joints=[0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785], mode="tracking", last_seq=17, clipped=2),
         {**rb, "seq": 501, "t_ns": T0 + 13}),
        ("robot_command_auth", RobotCommand(seq=18, targets=[
            RobotTarget(t_ns=9_100_000_000, pose=Pose((0.41, 0.0, 0.3), (1.0, 0.0, 0.0, 0.0)), gripper_width_m=0.07),
            RobotTarget(t_ns=9_200_000_000, pose=Pose((0.42, 0.01, 0.29), (1.0, 0.0, 0.0, 0.0)), gripper_width_m=0.06)],
            deadline_ns=9_250_000_000), {"sender": "runner", "clock": "bridge", "epoch": EPOCH + 4, "seq": 18,
                                         "t_ns": T0 + 14, "key": TEST_KEY}),
        ("task_list", TaskList(tasks=["pick-cup", "sort", "fold-towel"], current="sort"),
         {**ws, "seq": 80, "t_ns": T0 + 15}),
    ]


def _env(type_: str, body: dict[str, Any], *, v: list[int] | None = None, seq: int = 1, **extra: Any) -> dict[str, Any]:
    env = {"v": v or [1, 0], "type": type_, "src": "quest-01", "epoch": EPOCH, "seq": seq, "t": T0 + 100,
           "clk": "headset", "body": body}
    env.update(extra)
    return env


def _pack(obj: Any) -> bytes:
    packed: bytes = msgpack.packb(obj, use_bin_type=True)  # (msgpack has no type hints)
    return packed


def hand_made() -> list[tuple[str, bytes, str]]:
    """Vectors a receiver must accept although our encoder would not write them this way."""
    head, wrist = _poses()
    minimal_hp = {"t_ns": 6_000_000_000, "head": [*head.position, *head.orientation],
                  "wrist": [*wrist.position, *wrist.orientation]}
    f32 = struct.Struct(">Bf")
    # A C# sender using float (float32) fields: MessagePack-CSharp writes 0xca + 4 bytes. The quaternion
    # is unit in float32 but not in float64, so the receiver renormalises it.
    q = (0.0, 0.38268343, 0.0, 0.9238795)
    pose32 = b"\x97" + b"".join(f32.pack(0xCA, x) for x in (0.1, 1.5, -0.2, *q))
    body32 = b"\x83" + _pack("t_ns") + _pack(7_000_000_000) + _pack("head") + pose32 + _pack("wrist") + pose32
    env = _env("HeadsetPacket", {}, seq=3)
    env32 = _pack({k: val for k, val in env.items() if k != "body"})
    env32 = bytes([env32[0] + 1]) + env32[1:] + _pack("body") + body32
    dup_task = _pack(_env("HeadsetPacket", {**minimal_hp, "task": "first"}, seq=6))
    dup_task = dup_task[:-1 - len("first")]  # (the body is last: drop its "task" value...)
    body_at = dup_task.rindex(b"\xa4body") + 5
    dup_task = dup_task[:body_at] + bytes([dup_task[body_at] + 1]) + dup_task[body_at + 1:] \
        + _pack("first") + _pack("task") + _pack("second")
    return [
        ("headset_packet_nil_defaults", _pack(_env("HeadsetPacket", {
            **minimal_hp, "head_valid": None, "wrist_valid": None, "buttons": None, "trigger": None,
            "recording": None, "partial": None, "task": None, "head_image": None, "head_image_t_ns": None}, seq=7)),
         "every field that has a default sent as nil (MessagePack-CSharp writes null strings and arrays as "
         "nil): nil means the default"),
        ("task_list_nil_current", _pack(_env("TaskList", {"tasks": ["a", "b"], "current": None}, seq=8,
                                             src="ws", clk="workstation")), "current as nil: the default \"\""),
        ("device_status_nil_defaults", _pack(_env("DeviceStatus", {"devices": [
            {"name": "camera", "state": None, "rate_hz": None, "last_error": None}], "status": None}, seq=9,
            src="edge-01", clk="edge")), "nil for defaulted fields of a nested map (DeviceInfo) too"),
        ("headset_packet_duplicate_body_key", dup_task,
         "the body holds 'task' twice: in a body the last occurrence wins (the envelope refuses repeats)"),
        ("headset_packet_nan_in_unknown_field", _pack(_env("HeadsetPacket", {
            **minimal_hp, "gaze": [float("nan"), float("inf")], "extra": {"x": float("nan")}}, v=[1, 2], seq=10)),
         "NaN and infinity inside unknown fields of a newer minor: never looked at, accepted"),
        ("headset_packet_utf8_limit", _pack(_env("HeadsetPacket", {**minimal_hp, "task": "\u00e9" * 128}, seq=11)),
         "a task of 128 characters and exactly 256 UTF-8 bytes: at the max_string limit, accepted"),
        ("headset_packet_dht_before_sof", _pack(_env("HeadsetPacket", {**minimal_hp, "head_image": {
            "fmt": "jpeg", "w": 40, "h": 24, "data": _dht_first_jpeg(40, 24)}, "head_image_t_ns": 5}, seq=12)),
         "a JPEG whose Huffman tables (C4) come before its frame header (C0): the size is the C0's"),
        ("headset_packet_minimal", _pack(_env("HeadsetPacket", minimal_hp, seq=1)),
         "only the required fields: every other field takes its default"),
        ("edge_frame_minimal", _pack(_env("EdgeFrame", {"index": 7, "t_ns": 9}, seq=2, src="edge-01", clk="edge")),
         "only the required fields"),
        ("headset_packet_float32", env32, "float32 numbers (MessagePack-CSharp 'float'): accepted, the "
                                          "quaternion renormalised"),
        ("headset_packet_nil_optionals", _pack(_env("HeadsetPacket", {**minimal_hp, "head_image": None,
                                                                      "head_image_t_ns": None}, seq=4)),
         "optional fields sent as nil (MessagePack-CSharp's default for null members)"),
        ("headset_packet_future_minor", _pack(_env(
            "HeadsetPacket", {**minimal_hp, "eye_gaze": [0.0, 0.0, 1.0], "recording": True}, v=[1, 7], seq=5,
            route="wifi-5g")), "a newer minor version (1.7) with an unknown body field and an unknown "
                               "envelope key: both ignored"),
    ]


TAG_PREFIX = b"\xa3tag\xc4\x20"


def _fake_sof_jpeg() -> bytes:
    """SOI, then DHT (C4), JPG (C8) and DAC (CC) segments laid out like a 32x24 frame header, then SOS."""
    fake = struct.pack(">HBHHB", 11, 8, 24, 32, 1) + b"\x01\x11\x00"
    return b"\xff\xd8" + b"".join(b"\xff" + bytes([m]) + fake for m in (0xC4, 0xC8, 0xCC)) \
        + b"\xff\xda\x00\x08\x01\x01\x00\x00\x3f\x00\x00\xff\xd9"


def _dht_first_jpeg(width: int, height: int) -> bytes:
    """tiny_jpeg with its Huffman tables (C4) moved before the frame header (C0): still a valid JPEG."""
    j = tiny_jpeg(width, height, seed=3)
    sof = j.index(b"\xff\xc0")
    sos = j.index(b"\xff\xda")
    dht = j.index(b"\xff\xc4")
    return j[:sof] + j[dht:sos] + j[sof:dht] + j[sos:]


def bad_vectors() -> list[tuple[str, bytes, str, str, bytes | None]]:
    """(name, bytes, expected error code, note, key)."""
    head, wrist = _poses()
    hp = {"t_ns": 6_000_000_000, "head": [*head.position, *head.orientation],
          "wrist": [*wrist.position, *wrist.orientation]}
    good = {name: (msg, st) for name, msg, st in good_messages()}
    msg, st = good["edge_frame"]
    frame = encode(msg, **{k: v for k, v in st.items() if k != "key"})
    msg, st = good["headset_packet_auth"]
    authed = encode(msg, **st)
    tampered = bytearray(authed)
    tampered[len(tampered) // 2] ^= 0x01
    img = Image(tiny_jpeg(32, 24, seed=1), 32, 24)
    # msgpack's packer refuses to nest this deep itself, so write it by hand: a body {"role": [[[...1]]]}
    deep_env = _pack(_env("Heartbeat", {"role": "x"}))
    deep_env = deep_env[:-2] + b"\x91" * 2000 + b"\x01"
    int_key: dict[Any, Any] = {1: "x"}
    hb = _pack(_env("Heartbeat", {"role": "x"}))
    hb9 = _pack(_env("Heartbeat", {"role": "x"}, route="wifi"))  # 9 entries: an unknown envelope key last
    dup = _pack(_env("Heartbeat", {"role": "x"}))
    # the same key twice: a map header one larger, then "seq" again at the end
    dup = bytes([dup[0] + 1]) + dup[1:] + _pack("seq") + _pack(99)
    return [
        ("bad_empty", b"", "truncated", "no bytes at all", None),
        ("bad_truncated", frame[: len(frame) // 2], "truncated", "an EdgeFrame cut in half", None),
        ("bad_trailing_bytes", _pack(_env("Heartbeat", {"role": "x"})) + b"\x00", "invalid",
         "a valid message followed by one more byte", None),
        ("bad_not_a_map", _pack([1, 0, "Heartbeat"]), "invalid", "the envelope must be a map", None),
        ("bad_major_version", _pack(_env("Heartbeat", {"role": "x"}, v=[2, 0])), "version",
         "major version 2 is refused", None),
        ("bad_no_version", _pack({k: v for k, v in _env("Heartbeat", {"role": "x"}).items() if k != "v"}),
         "version", "no 'v' key", None),
        ("bad_unknown_type", _pack(_env("Teleport", {"where": "mars"})), "unknown_type",
         "a message type this version does not know", None),
        ("bad_missing_envelope_key", _pack({k: v for k, v in _env("Heartbeat", {"role": "x"}).items() if k != "seq"}),
         "field", "the envelope lacks 'seq'", None),
        ("bad_duplicate_key", dup, "field", "the envelope has 'seq' twice", None),
        ("bad_missing_field", _pack(_env("HeadsetPacket", {"t_ns": 1, "head": hp["head"]})), "field",
         "HeadsetPacket without its required 'wrist'", None),
        ("bad_field_type", _pack(_env("HeadsetPacket", {**hp, "t_ns": "soon"})), "field",
         "t_ns is a string", None),
        ("bad_bool_for_int", _pack(_env("TaskList", {"tasks": ["a"], "current": True})), "field",
         "a boolean where a string is expected", None),
        ("bad_int64_overflow", _pack(_env("HeadsetPacket", {**hp, "t_ns": 2**63})), "field",
         "t_ns = 2^63 does not fit int64", None),
        ("bad_nan", _pack(_env("HeadsetPacket", {**hp, "trigger": float("nan")})), "non_finite",
         "trigger is NaN", None),
        ("bad_inf_pose", _pack(_env("HeadsetPacket", {**hp, "wrist": [float("inf"), 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]})),
         "non_finite", "a pose with an infinite coordinate", None),
        ("bad_quaternion", _pack(_env("HeadsetPacket", {**hp, "head": [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 2.0]})),
         "quaternion", "quaternion norm 2", None),
        ("bad_pose_length", _pack(_env("HeadsetPacket", {**hp, "head": [0.0, 0.0, 0.0, 1.0]})), "field",
         "a pose of 4 numbers", None),
        ("bad_range", _pack(_env("HeadsetPacket", {**hp, "trigger": 1.5})), "field",
         "trigger 1.5 outside [0, 1]", None),
        ("bad_enum", _pack(_env("RecorderEvent", {"event": "exploded", "episode_id": "e"})), "field",
         "an event name that is not one of the allowed ones", None),
        ("bad_image_size", _pack(_env("HeadsetPacket", {**hp, "head_image": {
            "fmt": "jpeg", "w": 640, "h": 480, "data": img.data}})), "image",
         "declared 640x480 but the JPEG's frame header says 32x24", None),
        ("bad_not_jpeg", _pack(_env("HeadsetPacket", {**hp, "head_image": {
            "fmt": "jpeg", "w": 32, "h": 24, "data": b"\x89PNG\r\n\x1a\n" + bytes(32)}})), "image",
         "image bytes that are not a JPEG", None),
        ("bad_image_side", _pack(_env("HeadsetPacket", {**hp, "head_image": {
            "fmt": "jpeg", "w": 5000, "h": 24, "data": img.data}})), "image",
         "width 5000 > max_image_side", None),
        ("bad_long_string", _pack(_env("HeadsetPacket", {**hp, "task": "x" * 300})), "oversize",
         "a 300-byte string > max_string (256 bytes)", None),
        ("bad_huge_array", _pack(_env("TaskList", {"tasks": []}))[:-1] + b"\xdd\xff\xff\xff\xff", "truncated",
         "an array declaring 2^32-1 items in a tiny message: a count the bytes left cannot hold is truncated, "
         "before the max_list limit is looked at (SPEC §10.1 stage 3)", None),
        ("bad_long_array", _pack(_env("TaskList", {"tasks": ["t"] * 1025})), "oversize",
         "1025 items, all present: > max_list (1024)", None),
        ("bad_long_string_cut", _pack(_env("HeadsetPacket", {**hp, "task": "x" * 300}))[:-200], "truncated",
         "a 300-byte string cut short: truncated wins over its oversize", None),
        ("bad_long_utf8_string", _pack(_env("HeadsetPacket", {**hp, "task": "\u00e9" * 129})), "oversize",
         "129 characters but 258 UTF-8 bytes: string limits count UTF-8 bytes", None),
        ("bad_utf8_then_truncated", _pack(_env("Heartbeat", {"role": "x", "status": "yz"})).replace(
            b"\xa1x", b"\xa1\xff")[:-1], "invalid",
         "a string that is not UTF-8, then the message ends early: the first problem in byte order wins", None),
        ("bad_map_short", bytes([hb[0] + 1]) + hb[1:],
         "truncated", "an envelope map header declaring one entry more than follows", None),
        ("bad_map_long", bytes([hb9[0] - 1]) + hb9[1:], "invalid",
         "an envelope map header declaring one entry fewer than follow: the last entry is trailing bytes", None),
        ("bad_version_beats_all", _pack({"v": [2, 0], "type": "Teleport", "body": 5}), "version",
         "another major version, an unknown type and missing keys: version is checked first", None),
        ("bad_missing_key_beats_unknown_type", _pack({k: v for k, v in _env("Teleport", {}).items() if k != "src"}),
         "field", "an unknown type without 'src': missing envelope keys are checked before the type", None),
        ("bad_missing_field_beats_nan", _pack(_env("HeadsetPacket", {"t_ns": 1, "head": hp["head"],
                                                                    "trigger": float("nan")})),
         "field", "a required field absent and a NaN: absent required fields are checked before any value", None),
        ("bad_table_order", _pack(_env("HeadsetPacket", {**hp, "trigger": float("nan"),
                                                         "head": [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 2.0]})),
         "quaternion", "head (2nd in the table) has a bad quaternion, trigger (7th) is NaN: the first field in "
                       "table order wins, whatever the order on the wire", None),
        ("bad_nil_required", _pack(_env("HeadsetPacket", {**hp, "wrist": None})), "field",
         "nil for a required field", None),
        ("bad_auth_before_parsing", b"\xc1" * 40 + TAG_PREFIX + bytes(32), "auth",
         "not MessagePack at all, with a wrong tag: with a key, the tag is checked before anything is parsed",
         TEST_KEY),
        ("bad_jpeg_dht_is_not_sof", _pack(_env("HeadsetPacket", {**hp, "head_image": {
            "fmt": "jpeg", "w": 32, "h": 24, "data": _fake_sof_jpeg()}})), "image",
         "a JPEG whose only C0..CF segments are DHT (C4), JPG (C8) and DAC (CC) holding 32x24 where a frame "
         "header would: they are not frame headers, so it has none", None),
        ("bad_deep_nesting", deep_env, "invalid",
         "2000 nested arrays (msgpack's stack limit)", None),
        ("bad_ext_type", _pack(_env("Heartbeat", {"role": msgpack.ExtType(5, b"abc")})), "field",
         "a msgpack extension type", None),
        ("bad_int_key", _pack(_env("Heartbeat", int_key)), "invalid", "a map key that is not a string", None),
        ("bad_invalid_utf8", _pack(_env("Heartbeat", {"role": "x"})).replace(b"\xa1x", b"\xa1\xff"), "invalid",
         "a string that is not UTF-8", None),
        ("bad_tag", bytes(tampered), "auth", "headset_packet_auth with one bit flipped", TEST_KEY),
        ("bad_missing_tag", frame, "auth", "an untagged message while a key is configured", TEST_KEY),
        ("bad_wrong_key", authed, "auth", "headset_packet_auth checked with another key", bytes(32)),
    ]


def write(out: Path) -> list[str]:
    out.mkdir(parents=True, exist_ok=True)
    names = []

    def dump(name: str, data: bytes, meta: dict[str, Any]) -> None:
        (out / f"{name}.bin").write_bytes(data)
        (out / f"{name}.json").write_text(json.dumps(meta, indent=2) + "\n")
        names.append(name)

    for name, msg, st in good_messages():
        key = st.get("key")
        data = encode(msg, **st)
        meta = envelope_to_jsonable(decode_envelope(data, key))
        meta["key_hex"] = key.hex() if key else None
        meta["reencode"] = True
        dump(name, data, meta)
    for name, data, note in hand_made():
        meta = envelope_to_jsonable(decode_envelope(data))
        meta["key_hex"] = None
        meta["reencode"] = False
        meta["note"] = note
        dump(name, data, meta)
    for name, data, code, note, key in bad_vectors():
        dump(name, data, {"error": code, "key_hex": key.hex() if key else None, "note": note})
    return names


if __name__ == "__main__":
    target = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).resolve().parent
    made = write(target)
    print(f"wrote {len(made)} vectors to {target}")
