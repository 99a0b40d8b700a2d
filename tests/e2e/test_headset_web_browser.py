"""The headset page in headless Chromium against a running edge service. The page's scripted pose
source stands in for the XR device (the same interface WebXR implements) and Chromium's fake camera
for the passthrough feed; the edge must then send EdgeFrames (received here over real UDP) whose head
poses, head images and recording state come from the page, and the page must show what the
workstation sends. Skipped, with the reason, where Chromium or Playwright is missing."""

from __future__ import annotations

import math
import os
import time

import cv2
import numpy as np
import pytest
from headset_web_support import BROWSER_ARGS, CHROMIUM, WebRig

from egoguide.hw.testing import wait_until
from egoguide.protocol import (
    Guidance,
    HeadsetPacket,
    Missing,
    Pose,
    RecorderEvent,
    TaskList,
    decode_envelope,
    encode,
)

try:
    from playwright.sync_api import sync_playwright
except ImportError:  # pragma: no cover - the dev extra installs it
    sync_playwright = None

pytestmark = [
    pytest.mark.skipif(sync_playwright is None, reason="playwright is not installed (pip install egoguide[dev])"),
    pytest.mark.skipif(not os.path.exists(CHROMIUM), reason=f"no Chromium at {CHROMIUM} (apt install chromium)"),
]

TAU = 2 * math.pi
PAGE_CLOCK_JS = ("() => (BigInt(Math.round(performance.timeOrigin * 1000)) * 1000n"
                 " + BigInt(Math.round(performance.now() * 1e6))).toString()")


def motion(s: float) -> tuple[Pose, Pose]:
    """ScriptedPoseSource.motion (edge/web/sources.js), s seconds after the source started."""
    yaw = 0.5 * math.sin(TAU * 0.2 * s)
    roll = 0.4 * math.sin(TAU * 0.3 * s)
    head = Pose((0.2 * math.sin(TAU * 0.25 * s), 1.6, -0.1 + 0.1 * math.cos(TAU * 0.25 * s)),
                (0.0, math.sin(yaw / 2), 0.0, math.cos(yaw / 2)))
    wrist = Pose((0.3 + 0.1 * math.sin(TAU * 0.3 * s), 0.9, -0.4), (0.0, 0.0, -math.sin(roll / 2), math.cos(roll / 2)))
    return head, wrist


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    # The default merge config: head images reach the edge 20-50 ms after their capture (camera, JPEG,
    # socket) and the edge's merge delay (60 ms) waits for them; the pairing window stays 20 ms.
    r = WebRig(tmp_path_factory.mktemp("webpage"), merge={"state_hold_s": 0.5})
    yield r
    r.close()


@pytest.fixture(scope="module")
def browser():
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=BROWSER_ARGS)
        yield b
        b.close()


@pytest.fixture
def context(browser, rig):
    ctx = browser.new_context(permissions=["camera"], viewport={"width": 1000, "height": 760})
    yield ctx
    ctx.close()
    # the next test's page must be the only one the link hears
    assert wait_until(lambda: not rig.web.transport.connected(), 3.0)


def open_page(ctx, rig, query="?source=scripted", code=None):
    page = ctx.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.errors = errors
    page.goto(rig.url(query))
    page.fill("#pair-code", code if code is not None else rig.web.code)
    page.click("#pair-button")
    return page


def wait_open(page, timeout=5.0):
    page.wait_for_function("() => document.body.dataset.link === 'open'", timeout=timeout * 1000)


def page_offset_ns(page) -> tuple[int, int]:
    """(page clock - edge clock, uncertainty) measured directly: the best of a few round trips."""
    best = None
    for _ in range(8):
        a = time.monotonic_ns()
        p = int(page.evaluate(PAGE_CLOCK_JS))
        b = time.monotonic_ns()
        if best is None or b - a < best[1]:
            best = (p - (a + b) // 2, b - a)
    return best[0], best[1] // 2


def test_the_page_streams_poses_camera_and_recording_through_the_edge(context, rig):
    page = open_page(context, rig)
    wait_open(page)
    assert wait_until(lambda: rig.link.clock_synced, 5.0)
    assert page.evaluate("() => window.egoguide.source.name") == "scripted"
    t0_page = int(page.evaluate("() => window.egoguide.source.t0Ns"))
    truth, unc = page_offset_ns(page)
    est = rig.link.offset_ns(time.monotonic_ns())
    assert abs(est - truth) < unc + 3_000_000  # the page's clock estimated over the socket

    # poses: the edge's frames hold the scripted motion at their own (edge-clock) times
    now = time.monotonic_ns()
    frames = rig.frames_after(now, 20, pred=lambda f: not f.missing & (Missing.HEAD_POSE | Missing.WRIST_POSE))
    for f in frames:
        s = (f.t_ns + truth - t0_page) / 1e9
        head, wrist = motion(s)
        assert np.allclose(f.head_pose.position, head.position, atol=0.006), (s, f.head_pose, head)
        assert np.allclose(f.wrist_pose.position, wrist.position, atol=0.006)
        assert abs(np.dot(f.head_pose.orientation, head.orientation)) > 1 - 1e-4
        assert abs(np.dot(f.wrist_pose.orientation, wrist.orientation)) > 1 - 1e-4
        assert abs(f.pairing_error_ns) <= 20_000_000 and abs(f.clock_offset_ns - truth) < unc + 3_000_000

    # head images: Chromium's fake camera, 640x480 JPEGs made in the page, at the default merge config
    with_img = rig.frames_after(now, 10, pred=lambda f: f.head_image is not None)
    img = with_img[-1].head_image
    assert (img.width, img.height) == (640, 480) and img.data[:2] == b"\xff\xd8"
    pixels = cv2.imdecode(np.frombuffer(img.data, np.uint8), cv2.IMREAD_COLOR)
    assert pixels.shape == (480, 640, 3) and pixels.std() > 5  # a real picture, not a blank
    assert all(abs(f.head_image_t_ns - f.t_ns) <= 20_000_000 for f in with_img)  # within the 20 ms window
    assert rig.web.transport.image_times  # they came over the socket
    # once images flow, (nearly) every frame has one: the merge delay waits for the page's late images
    t_img = time.monotonic_ns()
    later = rig.frames_after(t_img, 20)
    assert sum(1 for f in later if f.head_image is not None) >= 16, [Missing(f.missing).names() for f in later]

    # the controller's buttons: A marks a partial start, the trigger starts and stops recording
    assert not any(f.recording for f in rig.frames_after(now, 3))
    page.evaluate("() => window.egoguide.source.press('a')")
    page.wait_for_function("() => window.egoguide.model.partial")
    page.evaluate("() => window.egoguide.source.press('trigger')")
    t_rec = time.monotonic_ns()
    rec = rig.frames_after(t_rec, 5, pred=lambda f: f.recording)
    assert all(f.partial for f in rec)
    assert page.inner_text("#recorder-state").startswith("● REC")
    page.wait_for_timeout(300)
    page.evaluate("() => window.egoguide.source.press('trigger')")
    t_stop = time.monotonic_ns()
    after = rig.frames_after(t_stop + 100_000_000, 5)
    assert not any(f.recording or f.partial for f in after)  # stopped; "partial" was for that episode
    cues = page.evaluate("() => window.egoguide.cues.log")
    assert cues[-2:] == ["start", "stop"]
    stats = page.evaluate("() => window.egoguide.link.stats")
    assert stats["posesDropped"] == 0 and stats["syncReplies"] >= 5 and stats["images"] > 10
    assert not page.errors
    page.close()


def test_an_unpaired_page_gets_nothing_in(context, rig):
    n0 = rig.link.stats.packets
    page = open_page(context, rig, code="000000" if rig.web.code != "000000" else "999999")
    page.wait_for_function("() => document.body.dataset.link === 'refused'")
    assert "wrong or expired pairing code" in page.inner_text("#link-state")
    assert page.is_visible("#pair-form")
    page.wait_for_timeout(500)
    assert rig.link.stats.packets == n0 and not rig.web.transport.connected()
    # and a page that never pairs never even opens a socket
    idle = context.new_page()
    idle.goto(rig.url("?source=scripted"))
    idle.wait_for_timeout(500)
    assert idle.evaluate("() => window.egoguide.link.state") == "unpaired"
    assert rig.link.stats.packets == n0
    page.close()
    idle.close()


def test_the_page_shows_what_the_workstation_sends(context, rig, tmp_path):
    page = open_page(context, rig)
    wait_open(page)
    assert wait_until(lambda: rig.link.headset_addr is not None and rig.link.headset_addr[0].startswith("ws:"))
    rig.to_workstation(TaskList(tasks=["pour", "wipe", "stack"], current="pour"))
    page.wait_for_function("() => document.querySelectorAll('#task-select option').length === 3")
    page.select_option("#task-select", "wipe")
    t = time.monotonic_ns()
    assert all(f.task == "wipe" for f in rig.frames_after(t + 100_000_000, 3))

    rig.to_workstation(Guidance(frame_index=10, frame_t_ns=1, wrist_novelty=12.0, head_novelty=55.5,
                                pose_novelty=99.0, recorder_state="recording"))
    page.wait_for_function("() => document.getElementById('pose-value').textContent === '99'")
    assert [page.inner_text(f"#{k}-value") for k in ("wrist", "head", "pose")] == ["12", "56", "99"]
    assert page.get_attribute("#head-value", "data-value") == "55.5"
    assert page.inner_text("#recorder-remote") == "recorder: recording"

    rig.to_workstation(RecorderEvent(event="rejected", episode_id="ep-0042", reasons=["too short: 9 frames"]))
    page.wait_for_function("() => document.getElementById('recorder-state').dataset.tone === 'bad'")
    assert "rejected: too short: 9 frames" in page.inner_text("#recorder-state")
    assert page.evaluate("() => window.egoguide.cues.log").count("reject") == 1
    page.screenshot(path=str(tmp_path / "panel.png"))
    # guidance that stops coming is shown as stale rather than left standing
    page.wait_for_function("() => document.getElementById('guidance').classList.contains('stale')", timeout=4000)
    assert page.inner_text("#wrist-value") == "–"
    page.close()


def test_without_camera_permission_poses_still_flow_and_head_images_are_missing(browser, rig):
    ctx = browser.new_context(permissions=[])  # the demonstrator refused "headset cameras"
    try:
        page = open_page(ctx, rig)
        wait_open(page)
        page.wait_for_function("() => window.egoguide.model.camera.startsWith('denied')")
        t = time.monotonic_ns()
        frames = rig.frames_after(t + 200_000_000, 10)
        assert all(f.missing & Missing.HEAD_IMAGE and f.head_image is None for f in frames)
        posed = rig.frames_after(t + 200_000_000, 8, pred=lambda f: f.head_pose is not None)
        assert all(f.missing & Missing.HEAD_IMAGE for f in posed)
        page.close()
    finally:
        ctx.close()
        assert wait_until(lambda: not rig.web.transport.connected(), 3.0)


def test_the_page_reconnects_by_itself_after_the_link_drops(context, rig):
    page = open_page(context, rig)
    wait_open(page)
    (peer,) = rig.web.transport.connected()
    # what a Wi-Fi drop does to the TCP connection: gone, no closing handshake
    rig.web._loop.call_soon_threadsafe(peer.conn.transport.abort)
    page.wait_for_function("() => window.egoguide.link.stats.connects >= 2", timeout=6000)
    assert page.evaluate("() => window.egoguide.link.token")  # resumed with its token, no code
    assert not page.is_visible("#pair-form")
    n = rig.link.stats.packets
    assert wait_until(lambda: rig.link.stats.packets > n + 30, 3.0)
    t = time.monotonic_ns()
    assert rig.frames_after(t, 5, pred=lambda f: f.head_pose is not None)
    # "Forget pairing": the page is back at the code, and the edge no longer knows its session
    sid = peer.sid
    page.click("#unpair")
    page.wait_for_function("() => document.body.dataset.link === 'unpaired'")
    assert page.is_visible("#pair-form") and not page.evaluate("() => window.egoguide.link.token")
    assert wait_until(lambda: all(s.sid != sid for s in rig.web.pairing.sessions.values()))
    page.close()


def test_page_and_python_codecs_agree_on_bytes_tags_and_refusals(context, rig):
    page = context.new_page()
    page.goto(rig.url("?source=scripted&camera=off"))
    key = bytes(range(32))
    js = """async ([keyHex, guidanceB64]) => {
      const P = await import('/protocol.js');
      const key = await P.importKey(keyHex);
      const enc = new P.Encoder('quest-7', key, 1700000000000000n);
      const body = P.headsetPacketBody({tNs: 1234567890123456789n,
        head: {position: [0.5, 1.5, -0.25], orientation: [0, 0, 0, 1]},
        wrist: {position: [1, 2, 3], orientation: [0.5, 0.5, 0.5, 0.5]}, headValid: true, wristValid: false,
        buttons: 5, trigger: 1, recording: true, partial: false, task: 'pour ☕', image: null});
      const bytes = await enc.encode('HeadsetPacket', body, 42n);
      const g = Uint8Array.from(atob(guidanceB64), (c) => c.charCodeAt(0));
      const env = await P.decodeEnvelope(g, key, P.PAGE_LIMITS);
      let refused = '';
      try { const bad = g.slice(); bad[10] ^= 1; await P.decodeEnvelope(bad, key, P.PAGE_LIMITS); }
      catch (e) { refused = e.code; }
      return {bytes: btoa(String.fromCharCode(...bytes)),
              guidance: {...env.body, frame_t_ns: String(env.body.frame_t_ns)}, t: String(env.t), authenticated: env.authenticated,
              sender: env.sender, refused};
    }"""
    import base64

    g = encode(Guidance(frame_index=9, frame_t_ns=2**62, wrist_novelty=33.25, head_novelty=None, pose_novelty=0.0,
                        memory_sizes={"wrist": 3}, status="ok", recorder_state="stopped"),
               key, sender="edge-web", seq=5, t_ns=-7, clock="edge", epoch=11)
    out = page.evaluate(js, [key.hex(), base64.b64encode(g).decode()])
    env = decode_envelope(base64.b64decode(out["bytes"]), key)
    assert env.authenticated and env.sender == "quest-7" and env.seq == 1 and env.t_ns == 42
    assert env.clock == "headset" and env.epoch == 1700000000000000
    m = env.msg
    assert isinstance(m, HeadsetPacket) and m.t_ns == 1234567890123456789
    assert m.head == Pose((0.5, 1.5, -0.25), (0.0, 0.0, 0.0, 1.0)) and not m.wrist_valid
    assert m.trigger == 1.0 and type(m.trigger) is float and m.task == "pour ☕" and m.head_image is None
    gb = out["guidance"]
    assert out["authenticated"] and out["sender"] == "edge-web" and out["refused"] == "auth"
    assert gb["wrist_novelty"] == 33.25 and gb["head_novelty"] is None and gb["memory_sizes"] == {"wrist": 3}
    assert gb["recorder_state"] == "stopped" and gb["frame_index"] == 9 and gb["frame_t_ns"] == str(2**62)
    assert out["t"] == "-7"
    page.close()


def test_webxr_frames_become_samples_and_the_panel_is_drawn_in_front_of_the_eyes(context, rig):
    """The WebXR pose source and the AR render loop, fed one XRFrame-shaped frame (headless Chromium has
    no XR device): poses copied out of DOMPointReadOnly-like values and renormalised, xr-standard buttons
    mapped to the protocol's bits, the predicted display time used, and the panel quad rendered by WebGL."""
    page = context.new_page()
    page.goto(rig.url("?camera=off"))
    out = page.evaluate("""async () => {
      const S = await import('/sources.js'); const X = await import('/xr.js'); const P = await import('/panel.js');
      const samples = [];
      const src = new S.WebXRPoseSource({hand: 'right'});
      await src.start((s) => samples.push(s));
      const m = P.newModel(); m.values = {wrist: 50, head: 80, pose: 10}; m.guidanceAt = performance.now();
      const view = new X.XRView(new P.CanvasPanel(), src, () => {});
      view.model = m;
      const canvas = Object.assign(document.createElement('canvas'), {width: 200, height: 200});
      view.gl = canvas.getContext('webgl', {alpha: true, preserveDrawingBuffer: true});
      view.ref = {};
      view.setupGL();
      const I = new Float32Array([1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]);
      const pose = (p, q) => ({emulatedPosition: false, transform: {
        position: {x: p[0], y: p[1], z: p[2], w: 1}, orientation: {x: q[0], y: q[1], z: q[2], w: q[3]},
        matrix: I, inverse: {matrix: I}}});
      const head = pose([0.1, 1.6, -0.2], [0, -0.3826834, 0, -0.9238795]);  // float32 values, w < 0
      head.views = [{projectionMatrix: I, transform: {inverse: {matrix: I}}}];
      const b = (pressed, value = pressed ? 1 : 0) => ({pressed, value});
      const session = {requestAnimationFrame() {}, inputSources: [
        {handedness: 'left', gripSpace: 'L', gamepad: {buttons: [b(true)], axes: []}},
        {handedness: 'right', gripSpace: 'R', gamepad: {
          buttons: [b(false, 0.4), b(true), b(false), b(false), b(true), b(false)], axes: [0, 0, 0.9, -0.1]}}],
        renderState: {baseLayer: {framebuffer: null, getViewport: () => ({x: 0, y: 0, width: 200, height: 200})}}};
      const frame = {session, predictedDisplayTime: 1234.5, getViewerPose: () => head,
        getPose: (space) => space === 'R' ? pose([0.3, 1.0, -0.4], [0, 0, 0, 0.9999]) : pose([9, 9, 9], [0, 0, 0, 1])};
      view.frame(1000, frame);
      const gl = view.gl;
      const px = new Uint8Array(200 * 200 * 4);
      gl.readPixels(0, 0, 200, 200, gl.RGBA, gl.UNSIGNED_BYTE, px);
      let lit = 0, top = 0;
      for (let i = 3; i < px.length; i += 4) if (px[i] > 0) { lit++; top = Math.max(top, Math.floor(i / 800)); }
      return {samples, lit, top, err: gl.getError()};
    }""")
    (s,) = out["samples"]
    assert s["t"] == 1234.5  # the predicted display time the poses are for
    assert s["head"]["position"] == pytest.approx([0.1, 1.6, -0.2])
    assert s["head"]["orientation"] == pytest.approx([0, 0.3826834, 0, 0.9238795], abs=1e-6)
    assert math.isclose(sum(x * x for x in s["head"]["orientation"]), 1.0, rel_tol=1e-12)
    assert s["wrist"] == {"position": pytest.approx([0.3, 1.0, -0.4]), "orientation": pytest.approx([0, 0, 0, 1])}
    assert s["buttons"] == 2 | 4 and s["trigger"] == pytest.approx(0.4) and s["axes"] == pytest.approx([0.9, -0.1])
    # the quad: centred, below the line of sight (rows counted from the bottom), a few % of the view
    assert 500 < out["lit"] < 6000 and out["top"] < 100 and out["err"] == 0
    page.close()


def test_with_an_hmac_key_the_page_signs_and_checks_everything(browser, tmp_path):
    from egoguide.protocol import generate_key

    r = WebRig(tmp_path, key=generate_key(tmp_path / "key"))
    ctx = browser.new_context()
    try:
        page = open_page(ctx, r, "?source=scripted&camera=off")
        wait_open(page)
        assert wait_until(lambda: r.link.clock_synced, 5.0)  # clock-sync replies signed by the page
        t = time.monotonic_ns()
        assert r.frames_after(t, 5, pred=lambda f: f.head_pose is not None)
        st = r.link.transport.stats
        assert st.unauthenticated == 0 and st.replayed == 0 and st.received > 50
        r.to_workstation(Guidance(frame_index=1, frame_t_ns=1, wrist_novelty=77.0))
        page.wait_for_function("() => document.getElementById('wrist-value').textContent === '77'")
        assert page.evaluate("() => window.egoguide.link.stats.badFrames") == 0
        page.close()
    finally:
        ctx.close()
        r.close()
