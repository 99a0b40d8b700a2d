"""The distribution: every package is installed, layering rules hold, the Pi install stays torch-free."""

from __future__ import annotations

import ast
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TOP = {"protocol": "egoguide.protocol", "hw": "egoguide.hw", "edge": "egoguide.edge",
       "workstation": "egoguide.workstation", "cli": "egoguide.cli"}


def _pyproject() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def _packages_on_disk() -> set[str]:
    out = set()
    for folder, dotted in TOP.items():
        for init in (ROOT / folder).rglob("__init__.py"):
            rel = init.parent.relative_to(ROOT / folder)
            out.add(".".join([dotted, *rel.parts]) if rel.parts else dotted)
    return out


def test_every_package_is_listed_in_pyproject():
    listed = set(_pyproject()["tool"]["setuptools"]["packages"])
    missing = _packages_on_disk() - listed
    assert not missing, f"add these to [tool.setuptools] packages in pyproject.toml: {sorted(missing)}"


def test_pi_install_does_not_pull_torch():
    extras = _pyproject()["project"]["optional-dependencies"]
    for name in ("edge", "systemd"):
        assert not any(d.lower().startswith("torch") for d in extras[name]), name
    assert not any(d.lower().startswith("torch") for d in _pyproject()["project"]["dependencies"])


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), str(path))
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return names


@pytest.mark.parametrize("folder,forbidden", [
    ("protocol", ("egoguide.hw", "egoguide.edge", "egoguide.workstation", "egoguide.cli")),
    ("hw", ("egoguide.edge", "egoguide.workstation")),
    ("edge", ("egoguide.workstation",)),
    ("workstation", ("egoguide.edge",)),
])
def test_layering(folder, forbidden):
    bad = []
    for py in (ROOT / folder).rglob("*.py"):
        for name in _imports(py):
            if name.startswith(forbidden):
                bad.append(f"{py.relative_to(ROOT)} imports {name}")
    assert not bad, "\n".join(bad)


@pytest.mark.slow
def test_plain_wheel_contains_packages_and_data(tmp_path):
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                        "-w", str(tmp_path), str(ROOT)], capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stderr[-2000:]
    (whl,) = tmp_path.glob("egoguide-*.whl")
    names = set(zipfile.ZipFile(whl).namelist())
    for pkg in _packages_on_disk():
        assert pkg.replace(".", "/") + "/__init__.py" in names, pkg
    assert "egoguide/protocol/SPEC.md" in names
    assert any(n.startswith("egoguide/protocol/vectors/") and n.endswith(".bin") for n in names)
