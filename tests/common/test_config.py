"""The common config loader (egoguide.common.config) on real files, and every example config in deploy/
through the loader its service really uses."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import pytest

from egoguide.common.config import INTERNAL, MAX_CONFIG_BYTES, ConfigError, from_dict, load, read_toml

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"


@dataclass
class Inner:
    rate_hz: float = 10.0
    count: int = 1
    on: bool = False
    names: list[str] = field(default_factory=list)

    def validate(self) -> None:
        if self.rate_hz <= 0:
            raise ValueError("rate_hz must be > 0")


@dataclass(frozen=True)
class Outer:
    name: str = "x"
    mode: Literal["fast", "slow"] = "fast"
    box: tuple[float, float, float] = (0.0, 0.0, 0.0)
    ids: tuple[int, ...] = ()
    limit: float | None = None
    inner: Inner = field(default_factory=Inner)
    rigs: dict[str, Inner] = field(default_factory=dict)
    source: str = field(default="", metadata=INTERNAL)


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "svc.toml"
    p.write_text(text)
    return p


def test_a_file_fills_nested_typed_dataclasses(tmp_path):
    p = write(tmp_path, """
name = "rig"
mode = "slow"
box = [1, 2.5, 3]
ids = [4, 5]
limit = 2
[inner]
rate_hz = 20
names = ["a", "b"]
[rigs.left]
count = 3
""")
    cfg = load(Outer, p)
    assert cfg.name == "rig" and cfg.mode == "slow" and cfg.limit == 2.0 and isinstance(cfg.limit, float)
    assert cfg.box == (1.0, 2.5, 3.0) and cfg.ids == (4, 5)
    assert cfg.inner == Inner(rate_hz=20.0, names=["a", "b"]) and isinstance(cfg.inner.rate_hz, float)
    assert cfg.rigs == {"left": Inner(count=3)}
    assert load(Outer, None) == Outer()  # no file: the defaults


@pytest.mark.parametrize("text, key, msg", [
    ("nmae = 'x'\n", "nmae", r"svc\.toml: unknown key 'nmae' \(known: name, mode,"),
    ("[inner]\nrate = 2.0\n", "inner.rate", r"svc\.toml: \[inner\] unknown key 'rate'"),
    ("[inner.deeper]\nx = 1\n", "inner.deeper", r"\[inner\] unknown table \[inner\.deeper\]"),
    ("[rigs.left]\ncolour = 'red'\n", "rigs.left.colour", r"\[rigs\.left\] unknown key 'colour'"),
    ("[extra]\n", "extra", r"unknown table \[extra\]"),
    ("source = 'forged'\n", "source", "unknown key 'source'"),  # set by code, never by a file
])
def test_unknown_keys_are_refused_naming_the_key_its_table_and_the_file(tmp_path, text, key, msg):
    p = write(tmp_path, text)
    with pytest.raises(ConfigError, match=msg) as e:
        load(Outer, p)
    assert e.value.file == str(p) and e.value.key == key


@pytest.mark.parametrize("text, msg", [
    ("name = 3\n", "name must be a string, not 3"),
    ("[inner]\ncount = true\n", r"\[inner\] count must be an integer, not true \(a boolean\)"),
    ("[inner]\ncount = 2.0\n", "count must be an integer"),
    ("[inner]\non = 1\n", "on must be true or false, not 1"),
    ("[inner]\nrate_hz = false\n", "rate_hz must be a number"),
    ("[inner]\nrate_hz = '20'\n", "rate_hz must be a number"),
    ("[inner]\nnames = 'a'\n", "names must be a list"),
    ("[inner]\nnames = ['a', 2]\n", r"names\[1\] must be a string"),
    ("box = [1, 2]\n", "box must be a list of 3"),
    ("ids = [1, 2.5]\n", r"ids\[1\] must be an integer"),
    ("mode = 'medium'\n", "mode must be one of 'fast', 'slow'"),
    ("limit = 'none'\n", "limit must be a number"),
    ("inner = 3\n", "inner must be a table"),
    ("[rigs]\nleft = 1\n", "left must be a table"),
])
def test_wrong_types_are_refused(tmp_path, text, msg):
    with pytest.raises(ConfigError, match=msg):
        load(Outer, write(tmp_path, text))


def test_validate_runs_after_construction_and_its_error_names_file_and_table(tmp_path):
    p = write(tmp_path, "[inner]\nrate_hz = -1\n")
    with pytest.raises(ConfigError, match=r"svc\.toml: \[inner\] rate_hz must be > 0") as e:
        load(Outer, p)
    assert e.value.key == "inner"

    @dataclass
    class Checked:
        lo: float = 0.0
        hi: float = 1.0

        def __post_init__(self) -> None:
            if self.lo >= self.hi:
                raise ValueError("lo must be below hi")

    with pytest.raises(ConfigError, match=r"\[band\] lo must be below hi"):
        from_dict(Checked, {"lo": 2}, table="band")


def test_a_required_key_must_be_given():
    @dataclass
    class Needs:
        host: str
        port: int = 0

    with pytest.raises(ConfigError, match=r"\[robot\] missing key 'host'"):
        from_dict(Needs, {"port": 1}, table="robot")
    assert from_dict(Needs, {"host": "h"}).host == "h"


def test_overrides_merge_before_validation_and_none_means_not_given(tmp_path):
    p = write(tmp_path, "name = 'file'\n[inner]\nrate_hz = 5.0\ncount = 2\n")
    cfg = load(Outer, p, overrides={"name": None, "inner": {"count": 7, "rate_hz": None}, "inner.on": True})
    assert cfg.name == "file" and cfg.inner == Inner(rate_hz=5.0, count=7, on=True)
    # an override is checked like a file's value, and validate() sees the merged result
    with pytest.raises(ConfigError, match="count must be an integer"):
        load(Outer, p, overrides={"inner.count": "7"})
    with pytest.raises(ConfigError, match="rate_hz must be > 0"):
        load(Outer, p, overrides={"inner": {"rate_hz": 0}})
    with pytest.raises(ConfigError, match="unknown key 'colour'"):
        load(Outer, p, overrides={"colour": "red"})


def test_one_table_of_a_file(tmp_path):
    p = write(tmp_path, "[inner]\ncount = 4\n")
    assert load(Inner, p, table="inner").count == 4
    p.write_text("[inner]\ncount = 4\n[other]\nx = 1\n")
    with pytest.raises(ConfigError, match=r"unknown table \[other\] \(known: inner\)"):
        load(Inner, p, table="inner")


def test_the_error_class_is_the_callers(tmp_path):
    class ServiceConfigError(ConfigError):
        pass

    with pytest.raises(ServiceConfigError, match="unknown key"):
        load(Outer, write(tmp_path, "bogus = 1\n"), error=ServiceConfigError)
    with pytest.raises(ServiceConfigError, match="no such config file"):
        load(Outer, tmp_path / "missing.toml", error=ServiceConfigError)


def test_unreadable_invalid_and_oversized_files_are_named(tmp_path):
    p = write(tmp_path, "name = \n")
    with pytest.raises(ConfigError, match=r"svc\.toml: not valid TOML"):
        read_toml(p)
    p.write_bytes(b"name = '\xff'\n")
    with pytest.raises(ConfigError, match=r"svc\.toml: not UTF-8"):
        read_toml(p)
    p.write_text("# padding\n" * (MAX_CONFIG_BYTES // 10 + 1))
    with pytest.raises(ConfigError, match=rf"svc\.toml: config file larger than {MAX_CONFIG_BYTES} bytes"):
        read_toml(p)
    assert read_toml(p, max_bytes=2 * MAX_CONFIG_BYTES) == {}
    with pytest.raises(ConfigError, match="cannot read the config"):
        read_toml(tmp_path)  # a folder
    with pytest.raises(ConfigError, match=r"missing\.toml: no such config file"):
        read_toml(tmp_path / "missing.toml")


# --- every example config in deploy/, through its real loader --------------------------------------
def _edge(p: Path) -> object:
    from egoguide.edge.config import load_config

    return load_config(p)


def _workstation(p: Path) -> object:
    from egoguide.workstation.config import load

    return load(p)


def _bridge(p: Path) -> object:
    from egoguide.workstation.control.bridge import load_config

    return load_config(p)


def _runner(p: Path) -> object:
    from egoguide.workstation.control.runner import load_runner_config

    return load_runner_config(p)


LOADERS = {"edge.example.toml": _edge, "workstation.example.toml": _workstation,
           "robot-bridge.example.toml": _bridge, "runner.example.toml": _runner}


def test_every_example_config_has_a_loader():
    assert sorted(p.name for p in DEPLOY.glob("*.example.toml")) == sorted(LOADERS)


@pytest.mark.parametrize("name", sorted(LOADERS))
def test_every_example_config_loads_through_its_real_loader(name, tmp_path):
    cfg = LOADERS[name](DEPLOY / name)
    assert cfg is not None
    # and the same loader refuses a typo added to it, naming the file
    p = tmp_path / name
    p.write_text((DEPLOY / name).read_text() + "\n[no_such_table]\n")
    with pytest.raises(ConfigError, match=rf"{name}: .*no_such_table"):
        LOADERS[name](p)
