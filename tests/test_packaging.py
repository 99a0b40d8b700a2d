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
TOP = {name: f"egoguide.{name}" for name in
       ("protocol", "common", "hw", "calibration", "sim", "edge", "workstation", "cli")}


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


def _module_of(path: Path) -> list[str]:
    """The dotted name of ``path`` as installed (``edge/merge.py`` -> egoguide.edge.merge)."""
    rel = path.relative_to(ROOT).with_suffix("")
    parts = ["egoguide", *rel.parts]
    return parts[:-1] if parts[-1] == "__init__" else parts


def _imports(path: Path) -> set[str]:
    """Every module ``path`` imports, relative imports resolved against its own package."""
    tree = ast.parse(path.read_text(), str(path))
    mod = _module_of(path)
    package = mod if path.name == "__init__.py" else mod[:-1]
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - (node.level - 1)]
                names.add(".".join(base + ([node.module] if node.module else [])))
            elif node.module:
                names.add(node.module)
    return names


def test_relative_imports_are_resolved():
    """The layering check sees ``from ..workstation import store`` in edge/ as an import of egoguide.workstation."""
    probe = ROOT / "edge" / "_layering_probe.py"
    try:
        probe.write_text("from ..workstation import store\nfrom .merge import Merger\n")
        assert _imports(probe) == {"egoguide.workstation", "egoguide.edge.merge"}
    finally:
        probe.unlink()


# Who may import whom. protocol imports nothing of ours; common (shared plumbing) only protocol; hw (drivers,
# emulators, the headset link) common; the services edge and workstation use hw but never each other; the
# calibration suite is a tool on top of hw; the simulated world sits above workstation (its collection and
# evaluation drive the real recorder and runner) and is known below only by name (registry strings).
ALLOWED = {
    "protocol": set(),
    "common": {"protocol"},
    "hw": {"protocol", "common"},
    "edge": {"protocol", "common", "hw"},
    "workstation": {"protocol", "common", "hw"},
    "calibration": {"protocol", "common", "hw"},
    "sim": {"protocol", "common", "hw", "workstation"},
    "cli": {"protocol", "common", "hw", "edge", "workstation", "calibration", "sim"},
}


@pytest.mark.parametrize("folder", sorted(ALLOWED))
def test_layering(folder):
    bad = []
    for py in (ROOT / folder).rglob("*.py"):
        for name in _imports(py):
            parts = name.split(".")
            if parts[0] != "egoguide" or len(parts) < 2 or parts[1] == folder:
                continue
            if parts[1] not in ALLOWED[folder]:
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
