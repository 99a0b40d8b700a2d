"""The dashboard in a real browser (Debian's headless Chromium, driven by Playwright) against a real
daemon fed with EdgeFrames and DeviceStatus over UDP and scored by the real guidance consumer (built-in
encoder): the page loads, live values update, the episode list grows, and screenshots (laptop and
phone sizes) are saved as test artefacts (copied to $ARTIFACTS_DIR when it is set)."""

from __future__ import annotations

import os
import re
import shutil
import threading
import time
from dataclasses import replace
from pathlib import Path

import pytest
from ws_support import EdgeSender, daemon_thread, ws_config

from egoguide.hw.testing import Scene, SceneConfig, free_udp_port
from egoguide.protocol import DeviceInfo, DeviceStatus

CHROMIUM = "/usr/bin/chromium"
ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
        "--disable-sync", "--no-first-run", "--disable-quic"]

pytestmark = [pytest.mark.browser, pytest.mark.slow]  # ~15 s: a real browser and daemon


def _playwright():
    if not os.path.exists(CHROMIUM):
        pytest.skip(f"{CHROMIUM} is not installed (apt install chromium): the browser test cannot run")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.skip("playwright is not installed (pip install playwright; the dev extra has it)")
    return sync_playwright


class Feeder:
    """A stand-in edge: episodes of 40 recorded frames with 12 idle frames between, at ~25 Hz, and a
    DeviceStatus every half second."""

    def __init__(self, port: int) -> None:
        self.edge = EdgeSender(port)
        self.stop = threading.Event()
        self.episodes = 0
        self.th = threading.Thread(target=self._run, daemon=True)
        self.th.start()

    def _run(self) -> None:
        idx, last_status = 0, 0.0
        ep = 0
        while not self.stop.is_set():
            scene = Scene(SceneConfig(seed=ep, width=320, height=240, task="pick cube" if ep % 3 else "sort blocks"))
            frames = [replace(f, index=idx + k) for k, f in
                      enumerate(scene.frames(52, t0_ns=10**12 + idx * 50_000_000))]
            for k, f in enumerate(frames):
                if self.stop.is_set():
                    return
                if time.monotonic() - last_status > 0.5:
                    last_status = time.monotonic()
                    self.edge.t.send(DeviceStatus(devices=[
                        DeviceInfo("camera", rate_hz=20.0, backend="v4l2:///dev/video0"),
                        DeviceInfo("encoder", rate_hz=200.0, backend="as5600://1/0x36"),
                        DeviceInfo("headset", state="degraded" if ep % 2 else "ok", rate_hz=72.0, drops=ep,
                                   last_error="late packets" if ep % 2 else "")], uptime_s=idx / 20, frames_sent=idx))
                self.edge.send([f], on=lambda _k, k=k: 4 <= k < 44)
                time.sleep(0.04)
            idx += len(frames)
            ep += 1
            self.episodes = ep

    def close(self) -> None:
        self.stop.set()
        self.th.join(5)
        self.edge.close()


def _wait(page, expr: str, timeout: float = 15.0) -> None:
    """Poll a JavaScript expression until it is true. (Playwright's wait_for_function compiles its
    predicate with eval, which the page's Content-Security-Policy rightly forbids; page.evaluate
    goes through the debugger protocol, which CSP does not govern.)"""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if page.evaluate(expr):
            return
        time.sleep(0.1)
    raise AssertionError(f"not true after {timeout:g} s: {expr}")


def _save(page, tmp_path: Path, name: str, full: bool = True) -> Path:
    p = tmp_path / name
    page.screenshot(path=str(p), full_page=full)
    dest = os.environ.get("ARTIFACTS_DIR")
    if dest:
        Path(dest).mkdir(parents=True, exist_ok=True)
        shutil.copy(p, Path(dest) / name)
    return p


def test_dashboard_in_headless_chromium(tmp_path):
    sync_playwright = _playwright()
    port = free_udp_port()
    cfg = ws_config(tmp_path, port, session="lab", dashboard={"enabled": True, "bind": "127.0.0.1:0",
                                                              "update_hz": 5.0})
    cfg["consumers"] = [{"factory": "egoguide.workstation.guidance.service:create", "encoders": [{"name": "builtin"}],
                         "min_items": 3, "k": 1, "rate_hz": 10.0, "memory_dir": str(tmp_path / "memory")}]
    with daemon_thread(cfg) as d:
        [dash] = [c for c in d.consumers if c.name == "dashboard"]
        url = f"http://127.0.0.1:{dash.server.port}/"
        feeder = Feeder(port)
        errors: list[str] = []
        try:
            with sync_playwright() as pw:
                browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=ARGS)
                page = browser.new_page(viewport={"width": 1280, "height": 900})
                page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
                page.on("pageerror", lambda e: errors.append(str(e)))
                page.goto(url)
                rig = page.locator('.rig[data-rig="edge-01"]')
                rig.wait_for(timeout=15000)
                assert page.locator("#conn").inner_text(timeout=5000) in ("live", "connecting…")
                # recording shows, with the episode and its frame count
                _wait(page, "document.querySelector('.rig .rec-state')?.textContent === 'recording'")
                assert re.search(r"lab-edge-01-\d{4}", rig.locator(".rig-episode").inner_text())
                # the wrist and head images arrive (decoded JPEGs)
                _wait(page, "document.querySelector('.rig .img-wrist').naturalWidth === 320 && "
                            "document.querySelector('.rig .img-head').naturalWidth === 320")
                # devices and the live pairing error
                _wait(page, "document.querySelectorAll('.rig .devices tbody tr').length === 3")
                assert "encoder" in rig.locator(".devices").inner_text()
                assert rig.locator(".f-pair").inner_text() == "2.0 ms"
                # the episode list grows and carries decisions
                _wait(page, "document.querySelectorAll('#episodes tbody tr').length >= 1", timeout=20)
                first = page.locator("#episodes tbody tr").count()
                _wait(page, f"document.querySelectorAll('#episodes tbody tr').length >= {first + 2}", timeout=25)
                assert "accepted" in page.locator("#episodes").inner_text()
                # novelty values from the guidance consumer appear and keep updating, with a history
                _wait(page, "/^\\d+$/.test(document.querySelector('.nov[data-k=wrist] .nov-value').textContent)",
                      timeout=25)
                seen = set()
                end = time.monotonic() + 6
                while time.monotonic() < end and len(seen) < 2:
                    seen.add(rig.locator(".nov-status").inner_text())
                    time.sleep(0.3)
                assert len(seen) >= 2, seen  # "updated … ago" moves on as new scores arrive
                hist = dash.snapshot()["rigs"][0]["novelty"]["history"]
                assert len(hist) >= 3
                # dataset statistics and their plot
                _wait(page, "document.querySelectorAll('#stats tbody tr').length >= 1", timeout=20)
                _wait(page, "document.getElementById('stats-plot').naturalWidth > 0", timeout=20)
                assert "pick cube" in page.locator("#stats").inner_text()
                assert page.locator("#events li").count() >= 3
                shot = _save(page, tmp_path, "dashboard-laptop.png")
                assert shot.stat().st_size > 20_000
                # phone-sized: one column, still readable
                phone = browser.new_page(viewport={"width": 390, "height": 844}, device_scale_factor=2,
                                         is_mobile=True, has_touch=True)
                phone.goto(url)
                phone.locator('.rig[data-rig="edge-01"]').wait_for(timeout=15000)
                _wait(phone, "document.querySelector('.rig .img-wrist').naturalWidth > 0")
                box = phone.locator(".rig").bounding_box()
                assert box is not None and box["width"] <= 390
                width = phone.evaluate("document.documentElement.scrollWidth")
                assert width <= 392, f"the page scrolls sideways on a phone ({width} px)"
                _save(phone, tmp_path, "dashboard-phone.png", full=False)
                browser.close()
        finally:
            feeder.close()
    assert not errors, errors
