"""The v1 codec: round trips, every class of bad input, limits, versioning, HMAC and the replay window."""

from __future__ import annotations

import dataclasses
import hashlib
import hmac
import math
import threading

import msgpack
import numpy as np
import pytest

from egoguide.protocol import (
    MESSAGE_TYPES,
    AuthError,
    Buttons,
    DeviceInfo,
    DeviceStatus,
    EdgeFrame,
    Encoder,
    FieldError,
    Guidance,
    HeadsetPacket,
    Heartbeat,
    Image,
    ImageError,
    Limits,
    Missing,
    NonFiniteError,
    OversizeError,
    Pose,
    ProtocolError,
    QuaternionError,
    RecorderEvent,
    ReplayError,
    ReplayWindow,
    RobotCommand,
    RobotState,
    RobotTarget,
    TaskList,
    TextFormatError,
    TimeSyncReply,
    TimeSyncRequest,
    UnknownTypeError,
    VersionError,
    decode,
    decode_envelope,
    encode,
    format_exumi,
    jpeg_size,
    new_epoch,
    parse_exumi,
)
from egoguide.protocol.codec import TAG_PREFIX
from egoguide.protocol.errors import CODES
from egoguide.protocol.schema import BLOB_PLACEHOLDER
from egoguide.protocol.types import array_from_wire, array_to_wire

KEY = bytes(range(32))
HEAD = Pose((0.1, 1.55, -0.25), (0.0, 0.6, 0.0, 0.8))
WRIST = Pose((0.32, 1.1, 0.05), (0.5, 0.5, 0.5, 0.5))


def _env(body, type_="HeadsetPacket", v=(1, 0), **extra):
    env = {"v": list(v), "type": type_, "src": "q", "epoch": 1, "seq": 1, "t": 5, "clk": "headset", "body": body}
    env.update(extra)
    return msgpack.packb(env, use_bin_type=True)


def _hp_body(**over):
    body = {"t_ns": 1, "head": [*HEAD.position, *HEAD.orientation], "wrist": [*WRIST.position, *WRIST.orientation]}
    body.update(over)
    return body


def _code(data, key=None, limits=None):
    with pytest.raises(ProtocolError) as ei:
        decode_envelope(data, key=key, limits=limits or Limits())
    assert ei.value.code in CODES
    return ei.value


@pytest.fixture
def messages(jpeg):
    wrist_img = Image(jpeg(640, 480, seed=1), 640, 480)
    head_img = Image(jpeg(320, 240, seed=2), 320, 240)
    return [
        HeadsetPacket(t_ns=5, head=HEAD, wrist=WRIST, buttons=Buttons.TRIGGER | Buttons.A, trigger=0.5,
                      recording=True, partial=True, task="pick", head_image=head_img, head_image_t_ns=4),
        HeadsetPacket(t_ns=5, head=HEAD, wrist=WRIST),
        EdgeFrame(index=1, t_ns=2, wrist_image=wrist_img, head_image=head_img, head_image_t_ns=1, wrist_pose=WRIST,
                  head_pose=HEAD, pose_t_ns=3, pairing_error_ns=-1, gripper_width_m=0.04, encoder_raw=2047,
                  clock_offset_ns=-7, clock_uncertainty_ns=9, recording=True, task="t", buttons=1,
                  missing=Missing.GRIPPER),
        EdgeFrame(index=2, t_ns=3, missing=Missing.WRIST_IMAGE | Missing.HEAD_IMAGE),
        Guidance(frame_index=1, frame_t_ns=2, wrist_novelty=0.0, head_novelty=100.0, pose_novelty=50.5,
                 memory_sizes={"wrist": 3}, latency_ms=12.5, status="s", recorder_state="stopped", episode_id="e"),
        DeviceStatus(devices=[DeviceInfo(name="camera", state="degraded", rate_hz=19.5, drops=2, errors=1,
                                         last_error="timeout", backend="v4l2")], uptime_s=3.0, frames_sent=9),
        RecorderEvent(event="rejected", episode_id="e1", rig="edge", reasons=["too short", "no grasp"], frames=3),
        TimeSyncRequest(id=1, t1_ns=2),
        TimeSyncReply(id=1, t1_ns=2, t2_ns=3, t3_ns=4),
        RobotState(t_ns=1, tcp_pose=WRIST, joints=[0.0, 1.5, -0.5], mode="estop", faults=["overcurrent"]),
        RobotCommand(seq=4, targets=[RobotTarget(t_ns=1, pose=WRIST, gripper_width_m=0.02),
                                     RobotTarget(t_ns=2, pose=HEAD)], deadline_ns=3, mode="hold"),
        Heartbeat(role="edge", uptime_s=1.0, status="ok"),
        TaskList(tasks=["a", "b"], current="b"),
    ]


# -- round trips -----------------------------------------------------------------------------------
@pytest.mark.parametrize("key", [None, KEY], ids=["plain", "hmac"])
def test_every_message_type_round_trips_with_its_envelope(messages, key):
    assert {type(m).TYPE for m in messages} == set(MESSAGE_TYPES)
    for i, m in enumerate(messages):
        data = encode(m, key, sender="edge-01", seq=i + 1, t_ns=10**18 + i, clock="edge", epoch=77)
        env = decode_envelope(data, key=key)
        assert env.msg == m and type(env.msg) is type(m)
        assert (env.sender, env.seq, env.t_ns, env.clock, env.epoch) == ("edge-01", i + 1, 10**18 + i, "edge", 77)
        assert env.version == (1, 0) and env.size == len(data) and env.type == type(m).TYPE
        assert env.authenticated == (key is not None)
        assert decode(data, key=key) == m


def test_decoded_messages_are_real_frozen_dataclasses(messages):
    m = decode(encode(messages[2]))
    with pytest.raises(dataclasses.FrozenInstanceError):
        m.index = 5  # type: ignore[misc]
    assert dataclasses.replace(m, index=9).index == 9
    assert hash(m.wrist_pose) == hash(messages[2].wrist_pose) and m.wrist_image == messages[2].wrist_image
    with pytest.raises(dataclasses.FrozenInstanceError):
        m.wrist_pose.position = (0.0, 0.0, 0.0)  # type: ignore[misc]


def test_encoder_stamps_sequence_numbers_and_fresh_epochs():
    enc = Encoder("edge-01", "edge", key=KEY, clock_ns=lambda: 123)
    envs = [decode_envelope(enc.encode(Heartbeat(role="edge")), key=KEY) for _ in range(3)]
    assert [e.seq for e in envs] == [1, 2, 3] and all(e.t_ns == 123 for e in envs)
    later = Encoder("edge-01", "edge")
    assert later.epoch > enc.epoch  # a restarted sender gets a higher epoch
    assert new_epoch() > later.epoch


def test_encode_accepts_numpy_scalars_and_int_flags_and_normalises_them():
    m = EdgeFrame(index=np.int64(3), t_ns=np.uint32(4), gripper_width_m=np.float32(0.25),  # type: ignore[arg-type]
                  recording=np.bool_(True), buttons=Buttons.GRIP,  # type: ignore[arg-type]
                  wrist_pose=Pose(np.array([1.0, 2.0, 3.0]), np.array([0.0, 0.0, 0.0, 1.0])))  # type: ignore[arg-type]
    out = decode(encode(m))
    assert out.index == 3 and type(out.index) is int and out.gripper_width_m == 0.25 and out.recording is True
    assert out.buttons == 2 and out.wrist_pose == Pose((1.0, 2.0, 3.0), (0.0, 0.0, 0.0, 1.0))


def test_encoding_is_thread_safe(messages):
    want = [encode(m, sender="s", seq=1, t_ns=1) for m in messages]
    bad = []

    def work():
        for _ in range(30):
            for m, w in zip(messages, want, strict=True):
                if encode(m, sender="s", seq=1, t_ns=1) != w:
                    bad.append(m)

    threads = [threading.Thread(target=work) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not bad


def test_image_bytes_that_contain_the_splice_placeholder_still_encode_exactly(jpeg):
    big = jpeg(640, 480, seed=3)
    small = jpeg(8, 8, seed=4) + b"\xc4\x10" + BLOB_PLACEHOLDER  # trailing bytes after EOI: still a JPEG
    m = EdgeFrame(index=1, t_ns=1, wrist_image=Image(big, 640, 480), head_image=Image(small, 8, 8))
    data = encode(m, sender="s", seq=1, t_ns=1)
    env = msgpack.unpackb(data)
    assert env["body"]["wrist_image"]["data"] == big and env["body"]["head_image"]["data"] == small
    assert decode(data) == m
    assert decode(encode(m, KEY, sender="s", seq=1, t_ns=1), key=KEY) == m


# -- bad input: every class, and its code -----------------------------------------------------------
def test_truncation_at_every_length_is_a_protocol_error(messages):
    data = encode(messages[0], sender="s", seq=1, t_ns=1)
    codes = {_code(data[:n]).code for n in range(len(data))}
    assert "truncated" in codes and codes <= {"truncated", "field", "version", "image", "invalid", "unknown_type"}
    tagged = encode(messages[0], KEY, sender="s", seq=1, t_ns=1)
    assert {_code(tagged[:n], key=KEY).code for n in range(1, len(tagged))} == {"auth"}


def test_oversized_messages_strings_lists_maps_and_images_are_refused(messages):
    data = encode(messages[2])
    assert isinstance(_code(data, limits=Limits(max_message_bytes=len(data) - 1)), OversizeError)
    assert isinstance(_code(_env(_hp_body(task="x" * 257))), OversizeError)
    assert isinstance(_code(_env({"tasks": ["t"] * 1025}, "TaskList")), OversizeError)
    assert isinstance(_code(_env({"tasks": ["t"] * 5}, "TaskList"), limits=Limits(max_list=4)), OversizeError)
    many = {"frame_index": 1, "frame_t_ns": 1, "memory_sizes": {f"k{i}": i for i in range(65)}}
    assert isinstance(_code(_env(many, "Guidance")), OversizeError)
    assert isinstance(_code(data, limits=Limits(max_image_bytes=1000)), OversizeError)
    assert isinstance(_code(_env(_hp_body(), src="s" * 65)), OversizeError)


def test_wrong_major_version_is_refused_and_newer_minor_fields_are_ignored():
    e = _code(_env(_hp_body(), v=(2, 0)))
    assert isinstance(e, VersionError) and "2" in str(e)
    assert isinstance(_code(_env(_hp_body(), v=(1,))), VersionError)
    assert isinstance(_code(_env(_hp_body(), v=("1", 0))), VersionError)
    env = decode_envelope(_env(_hp_body(gaze=[1, 2, 3], recording=True), v=(1, 9), route="mesh", extra={"a": 1}))
    assert env.version == (1, 9) and env.msg.recording is True and env.msg.head == HEAD
    # an envelope grown past 15 keys by a newer minor version (a map16 header) is still read
    extra = {f"x{i}": i for i in range(10)}
    assert decode(_env(_hp_body(), v=(1, 3), **extra)).t_ns == 1


def test_unknown_types_and_missing_envelope_keys_are_refused():
    assert isinstance(_code(_env({}, "Teleport")), UnknownTypeError)
    assert isinstance(_code(_env({}, 5)), FieldError)
    raw = msgpack.unpackb(_env(_hp_body()))
    for k in ("type", "src", "epoch", "seq", "t", "clk", "body"):
        e = _code(msgpack.packb({kk: vv for kk, vv in raw.items() if kk != k}))
        assert e.code == "field" and k in str(e)
    assert _code(msgpack.packb([1, 2])).code == "invalid"
    assert _code(_env(_hp_body()) + b"\x00").code == "invalid"


@pytest.mark.parametrize("field,value", [
    ("t_ns", 1.5), ("t_ns", "1"), ("t_ns", True), ("t_ns", None), ("t_ns", 2**63), ("recording", 1),
    ("trigger", "0.5"), ("task", b"pick"), ("head", {"x": 1}), ("head", [0.0] * 6), ("head", [0.0] * 6 + ["1"]),
    ("head_image", [1, 2]), ("buttons", [1]),
])
def test_wrong_field_types_are_field_errors(field, value):
    e = _code(_env(_hp_body(**{field: value})))
    assert isinstance(e, FieldError) and field in str(e)


def test_envelope_field_types_are_checked():
    for k, v in (("seq", -1), ("seq", 1.0), ("epoch", "1"), ("t", 2**63), ("src", 5), ("clk", None)):
        assert _code(_env(_hp_body(), **{k: v})).code == "field", k


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_nan_and_infinity_are_refused_in_floats_and_poses(bad):
    assert isinstance(_code(_env(_hp_body(trigger=bad))), NonFiniteError)
    assert isinstance(_code(_env(_hp_body(head=[bad, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]))), NonFiniteError)
    assert isinstance(_code(_env(_hp_body(wrist=[0.0, 0.0, 0.0, 0.0, 0.0, bad, 1.0]))), NonFiniteError)


def test_huge_finite_positions_are_told_apart_from_infinities():
    p = [1e308, 1e308, 0.0, 0.0, 0.0, 0.0, 1.0]  # their sum overflows; each is finite
    assert decode(_env(_hp_body(head=p))).head.position == (1e308, 1e308, 0.0)


def test_quaternions_must_be_unit_within_a_configurable_tolerance():
    e = _code(_env(_hp_body(head=[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 2.0])))
    assert isinstance(e, QuaternionError) and e.code == "quaternion"
    assert isinstance(_code(_env(_hp_body(head=[0.0] * 7))), QuaternionError)
    near = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0005]
    m = decode(_env(_hp_body(head=near)))
    assert m.head.orientation == (0.0, 0.0, 0.0, 1.0)  # renormalised
    assert isinstance(_code(_env(_hp_body(head=near)), limits=Limits(quaternion_tolerance=1e-4)), QuaternionError)
    q32 = [0.1, 0.2, 0.3, 0.0, float(np.float32(0.38268343)), 0.0, float(np.float32(0.9238795))]
    got = decode(_env(_hp_body(head=q32))).head.orientation
    assert abs(math.fsum(x * x for x in got) - 1.0) < 1e-15


def test_images_must_be_jpegs_of_the_declared_size(jpeg):
    data = jpeg(64, 48)
    ok = {"fmt": "jpeg", "w": 64, "h": 48, "data": data}
    assert decode(_env(_hp_body(head_image=ok))).head_image == Image(data, 64, 48)
    for bad, code in ((dict(ok, w=640), "image"), (dict(ok, data=b"\x89PNG" + data), "image"),
                      (dict(ok, data=data[:20]), "image"), (dict(ok, fmt="png"), "image"),
                      (dict(ok, w=5000), "image"), (dict(ok, h=0), "image"), (dict(ok, w="64"), "field"),
                      ({k: v for k, v in ok.items() if k != "h"}, "field"), (dict(ok, data="x"), "field")):
        e = _code(_env(_hp_body(head_image=bad)))
        assert e.code == code, bad.keys()
    assert isinstance(_code(_env(_hp_body(head_image=dict(ok, w=640)))), ImageError)
    assert _code(_env(_hp_body(head_image=ok)), limits=Limits(max_image_side=60)).code == "image"


def test_an_image_missing_a_key_is_refused_even_after_a_valid_one(jpeg):
    """Regression (found by egoguide fuzz): a half-read image map must not borrow the previous image's
    bytes, nor fail with anything but a FieldError."""
    data = jpeg(64, 48)
    ok = {"fmt": "jpeg", "w": 64, "h": 48, "data": data}
    for missing in ("data", "h", "w"):
        bad = {k: v for k, v in ok.items() if k != missing}
        assert _code(_env(_hp_body(head_image=bad))).code == "field"
        frame = {"index": 1, "t_ns": 1, "wrist_image": ok, "head_image": bad}
        assert _code(_env(frame, "EdgeFrame")).code == "field"


def test_jpeg_size_reads_progressive_exif_and_restart_marker_jpegs(jpeg):
    cv2 = pytest.importorskip("cv2")
    img = np.zeros((37, 53, 3), np.uint8)
    ok, prog = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])
    assert ok and jpeg_size(prog.tobytes()) == (53, 37)
    base = jpeg(80, 60)
    exif = b"\xff\xe1" + (2 + 300).to_bytes(2, "big") + b"Exif\x00\x00" + b"\xff\xc0" * 147  # SOF-like bytes
    assert jpeg_size(base[:2] + exif + base[2:]) == (80, 60)
    assert jpeg_size(jpeg(81, 61)) == (81, 61)  # same encoder, other size: the header cache tells them apart
    for junk in (b"", b"\xff\xd8", b"\xff\xd8\xff\xda\x00\x02", b"\xff\xd8\x00\x00\x00\x00", b"\xff\xd8\xff\xe0\x00\x01"):
        with pytest.raises(ImageError):
            jpeg_size(junk)


def test_ranges_and_enumerations_are_checked():
    assert _code(_env(_hp_body(trigger=1.5))).code == "field"
    assert _code(_env({"event": "exploded", "episode_id": "e"}, "RecorderEvent")).code == "field"
    g = {"frame_index": 1, "frame_t_ns": 1, "wrist_novelty": 101.0}
    assert _code(_env(g, "Guidance")).code == "field"
    assert decode(_env(dict(g, wrist_novelty=None), "Guidance")).wrist_novelty is None


def test_msgpack_oddities_are_protocol_errors_not_crashes():
    body = _env({"role": "x"}, "Heartbeat")
    cases = [
        body[:-2] + b"\x91" * 3000 + b"\x01",  # deeper than msgpack's stack
        body[:-2] + b"\xdd\xff\xff\xff\xff",  # a 4-billion-item array in a tiny message
        body[:-2] + b"\xdb\xff\xff\xff\xff",  # a 4 GiB string
        body[:-2] + b"\xc6\xff\xff\xff\xff",  # a 4 GiB bin
        body[:-2] + b"\xc7\x03\x05abc",  # an extension type
        body[:-2] + b"\xd6\xff\x00\x00\x00\x00",  # a timestamp extension
        body[:-2] + b"\xc1",  # the never-used byte
        body.replace(b"\xa1x", b"\xa1\xff"),  # bad UTF-8
        msgpack.packb({1: 2}), msgpack.packb({b"v": [1, 0]}), msgpack.packb({(1, 2): 3}),
        msgpack.packb(None), msgpack.packb(2**64 - 1), b"\x00", b"\xff" * 100,
    ]
    for c in cases:
        _code(c)


def test_limits_are_validated():
    with pytest.raises(ValueError):
        Limits(max_list=0)
    assert Limits(max_string=8).max_string == 8


# -- encode refuses what decode would refuse --------------------------------------------------------
def test_encode_refuses_invalid_messages(jpeg):
    """By default encode checks what is cheap; validate=True runs every receiver check (SPEC.md §5)."""
    always = [
        (HeadsetPacket(t_ns=1, head=HEAD, wrist=WRIST, trigger=math.nan), NonFiniteError),
        (HeadsetPacket(t_ns=1, head=Pose((0, 0, 0), (0, 0, 0, 2.0)), wrist=WRIST), QuaternionError),
        (HeadsetPacket(t_ns=1, head=Pose((math.inf, 0, 0)), wrist=WRIST), NonFiniteError),
        (HeadsetPacket(t_ns=1, head=HEAD, wrist=WRIST, trigger=2.0), FieldError),
        (HeadsetPacket(t_ns=-(2**63) - 1, head=HEAD, wrist=WRIST), FieldError),
        (HeadsetPacket(t_ns=1, head=None, wrist=WRIST), FieldError),  # type: ignore[arg-type]
        (RecorderEvent(event="exploded", episode_id="e"), FieldError),
        (Guidance(frame_index=1, frame_t_ns=1, wrist_novelty=-1.0), FieldError),
        (TaskList(tasks="ab"), FieldError),  # type: ignore[arg-type]
        (EdgeFrame(index=1, t_ns=1, gripper_width_m=np.float32(np.nan)), NonFiniteError),  # type: ignore[arg-type]
    ]
    strict = [  # sent as they are by default, refused by every receiver; caught at encode with validate=True
        (HeadsetPacket(t_ns=1, head=HEAD, wrist=WRIST, head_image=Image(jpeg(64, 48), 640, 480)), ImageError),
        (HeadsetPacket(t_ns=True, head=HEAD, wrist=WRIST), FieldError),
        (HeadsetPacket(t_ns=2**63, head=HEAD, wrist=WRIST), FieldError),
        (HeadsetPacket(t_ns=1, head=HEAD, wrist=WRIST, task=5), FieldError),  # type: ignore[arg-type]
    ]
    for m, err in always:
        for validate in (False, True):
            with pytest.raises(err):
                encode(m, validate=validate)
    for m, err in strict:
        with pytest.raises(err):
            encode(m, validate=True)
        with pytest.raises(ProtocolError):
            decode(encode(m))  # the receiver refuses what the lean encoder let through
        with pytest.raises(err):
            Encoder("s", "c", validate=True).encode(m)
    with pytest.raises(TypeError):
        encode({"type": "Heartbeat"})
    with pytest.raises(FieldError):
        encode(Heartbeat(role="x"), seq=-1)


def test_lean_and_checking_encoders_write_the_same_bytes(messages):
    for m in messages:
        for key in (None, KEY):
            assert encode(m, key, sender="s", seq=3, t_ns=4) == encode(m, key, sender="s", seq=3, t_ns=4,
                                                                      validate=True)


# -- HMAC -------------------------------------------------------------------------------------------
def test_hmac_good_bad_missing_wrong_key_and_no_key_configured():
    m = Heartbeat(role="edge")
    data = encode(m, KEY, sender="s", seq=1, t_ns=1)
    assert data[-38:-32] == TAG_PREFIX  # "tag" is the last entry
    assert data[-32:] == hmac.new(KEY, data[:-32], hashlib.sha256).digest()
    assert decode_envelope(data, key=KEY).authenticated
    # a str key is the key in hex (as a key file holds it), bytes the raw key (SPEC.md §3.2)
    assert decode_envelope(encode(m, KEY.hex()), key=KEY).authenticated
    assert decode_envelope(encode(m, KEY), key=KEY.hex().upper() + "\n").authenticated
    with pytest.raises(ValueError, match="hex"):
        encode(m, "a passphrase of some length")
    for i in range(len(data)):
        bad = bytearray(data)
        bad[i] ^= 0x40
        assert isinstance(_code(bytes(bad), key=KEY), AuthError)
    assert isinstance(_code(encode(m), key=KEY), AuthError)
    assert isinstance(_code(data, key=b"x" * 32), AuthError)
    env = decode_envelope(data)  # no key here: the tag's form is checked, the message is read
    assert env.authenticated is False and env.msg == m
    moved = msgpack.unpackb(data)
    reordered = msgpack.packb({"tag": moved.pop("tag"), **moved})  # tag not last
    assert isinstance(_code(reordered), AuthError) and isinstance(_code(reordered, key=KEY), AuthError)


def test_the_tag_can_be_built_as_spec_md_tells_a_csharp_sender():
    """Serialise with 32 zero bytes as the tag, HMAC all but the last 32 bytes, overwrite them."""
    m = HeadsetPacket(t_ns=7, head=HEAD, wrist=WRIST, task="x")
    ours = encode(m, KEY, sender="quest", seq=9, t_ns=11, clock="headset", epoch=3)
    env = msgpack.unpackb(ours)
    env["tag"] = bytes(32)
    buf = bytearray(msgpack.packb(env, use_bin_type=True))
    buf[-32:] = hmac.new(KEY, bytes(buf[:-32]), hashlib.sha256).digest()
    assert bytes(buf) == ours


# -- replay window ------------------------------------------------------------------------------------
def test_replay_window_refuses_duplicates_and_stale_and_accepts_reordering():
    w = ReplayWindow(size=64)
    for s in (1, 2, 5, 4, 3):  # reordered but each once
        w.check("edge", 1, s, now=0.0)
    for s in (5, 3):
        with pytest.raises(ReplayError):
            w.check("edge", 1, s, now=0.0)
    w.check("edge", 1, 100, now=0.0)
    for s in (100, 36, 5):  # seen; 64 behind 100; far behind
        with pytest.raises(ReplayError):
            w.check("edge", 1, s, now=0.0)
    w.check("edge", 1, 37, now=0.0)  # 63 behind: inside the window, unseen
    assert w.duplicates == 3 and w.stale == 2 and w.rejected == 5
    w.check("other", 1, 5, now=0.0)  # windows are per sender


def test_replay_window_epochs_restart_and_refuse_old_epochs_while_the_sender_is_live():
    w = ReplayWindow(forget_after_s=10.0)
    w.check("edge", 100, 50, now=0.0)
    w.check("edge", 200, 1, now=1.0)  # restarted: a fresh window
    w.check("edge", 200, 2, now=2.0)
    with pytest.raises(ReplayError):
        w.check("edge", 100, 51, now=3.0)  # a replay from before the restart
    assert w.restarts == 1 and w.stale_epochs == 1
    w.check("edge", 100, 51, now=12.5)  # silent for 10 s: an older epoch is a restart after a clock step
    with pytest.raises(ReplayError):
        w.check("edge", 100, 51, now=12.6)


def test_replay_window_caps_the_senders_it_tracks():
    w = ReplayWindow(max_senders=3)
    for i in range(10):
        w.check(f"s{i}", 1, 1, now=0.0)
    assert len(w) == 3 and w.evicted == 7
    with pytest.raises(ReplayError):
        w.check("s9", 1, 1, now=0.0)
    w.check("s0", 1, 1, now=0.0)  # forgotten, so new again


def test_replay_window_handles_huge_jumps_in_sequence():
    w = ReplayWindow(size=1024)
    w.check("s", 1, 1, now=0.0)
    w.check("s", 1, 2**62, now=0.0)
    with pytest.raises(ReplayError):
        w.check("s", 1, 1, now=0.0)
    w.check("s", 1, 2**62 - 1, now=0.0)


# -- exUMI -----------------------------------------------------------------------------------------------
def test_exumi_datagrams_become_headset_packets():
    p = parse_exumi(b"EE,Y,0.1234567,1.5,-0.2,0,0.3826834,0,0.9238795\n", recv_t_ns=99)
    assert p.t_ns == 99 and p.recording is True and p.wrist_valid and not p.head_valid
    assert p.wrist.position == (0.1234567, 1.5, 0.2)  # Unity's left-handed z mirrored into EgoGuide's frame
    assert abs(math.fsum(x * x for x in p.wrist.orientation) - 1.0) < 1e-12
    # a Unity rotation of +90 deg about its y axis is -90 deg about y in the right-handed frame
    s = math.sqrt(0.5)
    yaw = parse_exumi(f"EE,N,0,0,1,0,{s},0,{s}".encode(), 0).wrist
    assert yaw.position == (0.0, 0.0, -1.0)
    assert np.allclose(yaw.orientation, (0.0, -s, 0.0, s))
    assert parse_exumi(b"EE,N,1e-05,0,0,0,0,0,1", 0).recording is False
    assert parse_exumi(b"EE,N,1,2,3,0,0,0,1", 0, recording=True).recording is True
    back = parse_exumi(format_exumi(WRIST, recording=True), 0)
    assert back.recording and back.wrist == WRIST


@pytest.mark.parametrize("line,err", [
    (b"EE,Y,1,2,3,0,0,0", TextFormatError), (b"EE,X,1,2,3,0,0,0,1", TextFormatError),
    (b"EE,Y,1,2,3,0,0,0,nan", TextFormatError), (b"EE,Y,1,2,inf,0,0,0,1", TextFormatError),
    (b"EE,Y,1,2,1_0,0,0,0,1", TextFormatError), (b"EE,Y,0,5,1,2,3,0,0,0,1", TextFormatError),
    (b"EE,Y,1,2,3,0,0,0,\xc3\xa9", TextFormatError), (b"EE,Y," + b"1," * 200, OversizeError),
    (b"EE,Y,1,2,3,0,0,0,2", QuaternionError), (b"EE,Y,1e999,2,3,0,0,0,1", NonFiniteError),
])
def test_exumi_bad_datagrams_are_refused(line, err):
    with pytest.raises(err):
        parse_exumi(line, 0)


# -- arrays -------------------------------------------------------------------------------------------------
def test_arrays_round_trip_little_endian_and_are_validated():
    lim = Limits()
    for a in (np.arange(12, dtype=">f4").reshape(3, 4), np.zeros((0, 3), np.int16), np.array([True, False])):
        w = array_to_wire(a)
        assert np.array_equal(array_from_wire(w, lim), a) and w["dtype"][0] in "<|"
    good = array_to_wire(np.ones(4, np.float32))
    for bad in (dict(good, dtype="<c16"), dict(good, dtype=[1]), dict(good, shape=[5]), dict(good, shape=[-4]),
                dict(good, shape=[2**40]), dict(good, data="x"), dict(good, shape=[1, 1, 1, 1, 4])):
        with pytest.raises(FieldError):
            array_from_wire(bad, lim)
    with pytest.raises(NonFiniteError):
        array_from_wire(array_to_wire(np.array([np.nan], np.float32)) | {"data": np.array([np.nan], "<f4").tobytes()},
                        lim)
    with pytest.raises(FieldError):
        array_from_wire({"dtype": "|b1", "shape": [1], "data": b"\x02"}, lim)
    with pytest.raises(OversizeError):
        array_from_wire(array_to_wire(np.zeros(10, np.uint8)), Limits(max_array_bytes=5))
