"""A short hypothesis fuzz of the same targets ``egoguide fuzz`` runs, and the command itself.

The oracle is the fuzzer's own (protocol.fuzz.check_one): only ProtocolError may escape, invariants hold,
accepted messages re-encode to a fixpoint, no input is slow or allocates beyond the bound.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import msgpack
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from egoguide.protocol import fuzz
from egoguide.protocol.fuzz import Target, check_one, mutate

TARGETS = fuzz.targets()
RUNNABLE = [n for n, t in TARGETS.items() if t.available() is None]
FAST = settings(max_examples=40, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


def _assert_clean(name: str, data: bytes) -> None:
    f = check_one(TARGETS[name], data, timeout_s=5.0, trace_malloc=False)
    assert f is None, f"{f.kind} in {name} for {data!r}:\n{f.text}"


@pytest.mark.parametrize("name", RUNNABLE)
def test_every_target_accepts_its_seeds_cleanly(name):
    seeds = TARGETS[name].seeds()
    assert seeds
    for s in seeds:
        f = check_one(TARGETS[name], s, timeout_s=5.0, trace_malloc=True)
        assert f is None, f.text


@pytest.mark.parametrize("name", RUNNABLE)
@FAST
@given(data=st.binary(max_size=512))
def test_random_bytes(name, data):
    _assert_clean(name, data)


@pytest.mark.parametrize("name", RUNNABLE)
@FAST
@given(seed_index=st.integers(min_value=0), rounds=st.integers(min_value=1, max_value=6),
       rnd=st.randoms(use_true_random=False))
def test_structured_mutations_of_the_vectors(name, seed_index, rounds, rnd):
    seeds = TARGETS[name].seeds()
    data = seeds[seed_index % len(seeds)]
    for _ in range(rounds):
        data = mutate(data, rnd, seeds)
    _assert_clean(name, data)


_leaf = st.one_of(
    st.none(), st.booleans(), st.integers(min_value=-(2**63), max_value=2**64 - 1), st.floats(),
    st.text(max_size=40), st.binary(max_size=40),
)
_values = st.recursive(_leaf, lambda c: st.lists(c, max_size=8) | st.dictionaries(st.text(max_size=12), c, max_size=8),
                       max_leaves=16)


@settings(max_examples=80, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(body=st.dictionaries(st.sampled_from(["t_ns", "head", "wrist", "buttons", "trigger", "task", "head_image",
                                              "index", "tasks", "devices", "targets", "memory_sizes", "x"]),
                            _values, max_size=8),
       type_=st.sampled_from(sorted(fuzz.MESSAGE_TYPES)))
def test_any_msgpack_body_of_any_type(body, type_):
    """Arbitrary msgpack values in the field names the bodies use, packed as each type's body."""
    _assert_clean(f"body.{type_}", msgpack.packb(body, use_bin_type=True))


def test_the_oracle_reports_exceptions_hangs_and_allocations():
    def boom(data: bytes) -> None:
        {}["missing"]

    def slow(data: bytes) -> None:
        while True:
            pass

    def hog(data: bytes) -> None:
        blob = bytearray(fuzz.alloc_bound(len(data)) + 1)
        del blob

    assert check_one(Target("t", "", boom, list), b"x").kind == "exception"
    assert check_one(Target("t", "", slow, list), b"x", timeout_s=0.2).kind == "timeout"
    assert check_one(Target("t", "", hog, list), b"x", trace_malloc=True).kind == "memory"
    assert check_one(Target("t", "", lambda d: None, list), b"x") is None


def test_reproduce_replays_a_saved_input(tmp_path, capsys):
    p = tmp_path / "input"
    p.write_bytes(b"\x81\xa1v\x92\x02\x00")
    parser = _parser()
    args = parser.parse_args(["fuzz", "--target", "envelope", "--reproduce", str(p)])
    assert args.func(args) == 0
    assert "no finding" in capsys.readouterr().out


def test_list_names_every_target(capsys):
    args = _parser().parse_args(["fuzz", "--list"])
    assert args.func(args) == 0
    out = capsys.readouterr().out
    assert all(n in out for n in TARGETS)


def _parser():
    from egoguide.cli.main import build_parser

    return build_parser()


@pytest.mark.slow
def test_egoguide_fuzz_command_runs_and_exits_zero(tmp_path):
    exe = Path(sys.executable).with_name("egoguide")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "egoguide.cli.main"]
    r = subprocess.run(cmd + ["fuzz", "--seconds", "3", "--target", "envelope", "--artifacts", str(tmp_path / "f")],
                       capture_output=True, text=True, timeout=120, cwd=tmp_path,
                       env={**os.environ, "PYTHONHASHSEED": "0"})
    assert r.returncode == 0, r.stdout + r.stderr
    assert "envelope" in r.stdout and "0 with findings" in r.stdout
    assert not (tmp_path / "f").exists()  # nothing found, nothing saved


def test_the_mutation_engine_finds_a_planted_bug_and_saves_its_input(tmp_path):
    def planted(data: bytes) -> None:
        if b"\x63" in data[-3:]:  # a byte value the mutations reach quickly
            raise KeyError("planted")

    corpus = tmp_path / "corpus"
    corpus.mkdir()
    (corpus / "seed").write_bytes(b"\x00" * 16)
    rc = fuzz._fuzz_random(Target("planted", "", planted, list), 20.0, corpus, tmp_path / "art", 5.0, 4096, 1)
    assert rc == 77
    (found,) = list((tmp_path / "art").iterdir())
    assert found.name.startswith("crash-") and b"\x63" in found.read_bytes()[-3:]
