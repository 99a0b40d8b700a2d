"""The golden vectors in protocol/vectors/ agree with the codec both ways, and the generator reproduces them.

These are the files the Quest app (C#) is built and tested against (SPEC.md §11), so a change to the
codec that alters a single byte of them must be deliberate: regenerate with
``python protocol/vectors/generate.py`` and say so in the commit.
"""

from __future__ import annotations

import importlib.util
import json
from importlib import resources
from pathlib import Path

import pytest

from egoguide.protocol import MESSAGE_TYPES, ProtocolError, decode_envelope, encode
from egoguide.protocol.errors import CODES
from egoguide.protocol.pretty import envelope_to_jsonable, from_jsonable

VECTORS = Path(str(resources.files("egoguide.protocol") / "vectors"))
GOOD = sorted(p.stem for p in VECTORS.glob("*.json") if not p.stem.startswith("bad_"))
BAD = sorted(p.stem for p in VECTORS.glob("bad_*.json"))
META = ("key_hex", "reencode", "note")


def _load(name: str) -> tuple[bytes, dict]:
    return (VECTORS / f"{name}.bin").read_bytes(), json.loads((VECTORS / f"{name}.json").read_text())


def test_every_message_type_has_a_vector_and_the_set_is_rich():
    types = {_load(n)[1]["type"] for n in GOOD}
    assert types == set(MESSAGE_TYPES)
    metas = [_load(n)[1] for n in GOOD]
    assert any(m["key_hex"] for m in metas), "an authenticated vector"
    assert any(not m["reencode"] for m in metas), "hand-made vectors a receiver must accept"
    assert len(BAD) >= 20
    assert {_load(n)[1]["error"] for n in BAD} >= {"truncated", "oversize", "version", "unknown_type", "field",
                                                  "non_finite", "quaternion", "image", "auth", "invalid"}


@pytest.mark.parametrize("name", GOOD)
def test_decoding_the_bin_gives_the_json(name):
    data, want = _load(name)
    key = bytes.fromhex(want["key_hex"]) if want["key_hex"] else None
    env = decode_envelope(data, key=key)
    got = envelope_to_jsonable(env)
    assert got == {k: v for k, v in want.items() if k not in META}
    assert env.authenticated == (key is not None)


@pytest.mark.parametrize("name", [n for n in GOOD if json.loads((VECTORS / f"{n}.json").read_text())["reencode"]])
def test_encoding_the_json_gives_the_bin_byte_for_byte(name):
    data, want = _load(name)
    msg = from_jsonable(MESSAGE_TYPES[want["type"]], want["body"])
    key = bytes.fromhex(want["key_hex"]) if want["key_hex"] else None
    out = encode(msg, key, sender=want["sender"], seq=want["seq"], t_ns=want["t_ns"], clock=want["clock"],
                 epoch=want["epoch"], minor=want["version"][1])
    assert out == data


@pytest.mark.parametrize("name", BAD)
def test_bad_vectors_raise_their_documented_code(name):
    data, want = _load(name)
    assert want["error"] in CODES
    key = bytes.fromhex(want["key_hex"]) if want["key_hex"] else None
    with pytest.raises(ProtocolError) as ei:
        decode_envelope(data, key=key)
    assert ei.value.code == want["error"], str(ei.value)


def test_authenticated_vectors_are_refused_without_the_right_key_and_read_without_one():
    data, want = _load("headset_packet_auth")
    with pytest.raises(ProtocolError) as ei:
        decode_envelope(data, key=b"another key of sixteen+ bytes")
    assert ei.value.code == "auth"
    env = decode_envelope(data)  # no key configured: the tag is checked for form only
    assert env.authenticated is False and env.seq == want["seq"]


def test_the_generator_reproduces_the_committed_vectors(tmp_path):
    spec = importlib.util.spec_from_file_location("egoguide_vectors_generate", VECTORS / "generate.py")
    assert spec and spec.loader
    gen = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gen)
    names = gen.write(tmp_path)
    assert sorted(names) == sorted(GOOD + BAD)
    for n in names:
        for ext in (".bin", ".json"):
            assert (tmp_path / (n + ext)).read_bytes() == (VECTORS / (n + ext)).read_bytes(), n + ext


def test_the_tiny_jpegs_in_the_vectors_are_real_jpegs():
    cv2 = pytest.importorskip("cv2")
    import numpy as np

    data, want = _load("edge_frame")
    env = decode_envelope(data)
    for img in (env.msg.wrist_image, env.msg.head_image):
        pixels = cv2.imdecode(np.frombuffer(img.data, np.uint8), cv2.IMREAD_GRAYSCALE)
        assert pixels is not None and pixels.shape == (img.height, img.width)
