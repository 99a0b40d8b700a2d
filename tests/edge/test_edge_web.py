"""The edge service with the headset page on ([web]): the page's server in DeviceStatus, the task list
for a page that was not there (or not yet heard) when the workstation sent it, and head images that
reach the edge 40 ms after capture over the WebSocket, paired at the default merge config. The page
is the Python stand-in of headset_web_support (the browser itself: test_headset_web_browser.py)."""

from __future__ import annotations

import math
import threading
import time

import pytest
from headset_web_support import PageClient, WebRig

from egoguide.hw.testing import wait_until
from egoguide.protocol import Image, Missing, Pose, TaskList

HEAD = Pose((0.1, 1.6, -0.2))
WRIST = Pose((0.35, 0.95, -0.4))


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    r = WebRig(tmp_path_factory.mktemp("edgeweb"), merge={"state_hold_s": 0.5})
    yield r
    r.close()


def connect(rig, offset_ns=0):
    c = PageClient(f"ws://127.0.0.1:{rig.port}/ws", offset_ns=offset_ns)
    c.pair(rig.web.code)
    return c.start_reader()


def task_lists(c):
    return [e.msg for e in c.received if hasattr(e, "msg") and isinstance(e.msg, TaskList)]


def stream(c, seconds, images=None, image_delay_ms=40.0, stop=None):
    """Poses at 72 Hz stamped now; with ``images``, 30 Hz head images that each reach the edge
    ``image_delay_ms`` after capture, in a later packet with their own capture time (as the page's do).
    Capture times (page clock) are appended to ``images``."""
    period, img_period, delay = 1e9 / 72, 1e9 / 30, int(image_delay_ms * 1e6)
    img = Image(_jpeg(), 64, 48)
    t0 = c.clock()
    k = j = 0
    pending: list[int] = []
    while c.clock() - t0 < seconds * 1e9 and not (stop is not None and stop.is_set()):
        now = c.clock()
        while images is not None and t0 + j * img_period <= now:
            pending.append(int(t0 + j * img_period))
            images.append(pending[-1])
            j += 1
        while pending and now - pending[0] >= delay:
            c.send(c.packet(HEAD, WRIST, head_image=img, head_image_t_ns=pending.pop(0)))
        if now >= t0 + k * period:
            c.send(c.packet(HEAD, WRIST))
            k += 1
        nxt = min(t0 + k * period, t0 + j * img_period if images is not None else math.inf,
                  pending[0] + delay if pending else math.inf)
        time.sleep(max(0.0, (nxt - c.clock()) / 1e9))


def _jpeg():
    import cv2
    import numpy as np

    ok, buf = cv2.imencode(".jpg", np.full((48, 64, 3), 120, np.uint8))
    assert ok
    return buf.tobytes()


def test_the_page_server_is_in_device_status(rig):
    assert wait_until(lambda: getattr(rig, "last_status", None) is not None, 3.0)
    web = {d.name: d for d in rig.last_status.devices}["headset-web"]
    assert web.state == "starting" and web.backend == f"http :{rig.port}"
    c = connect(rig)
    try:
        stream(c, 0.2)
        t = time.monotonic()
        assert wait_until(lambda: rig.last_status.uptime_s > 0 and time.monotonic() - t > 0.6 and
                          {d.name: d for d in rig.last_status.devices}["headset-web"].state == "ok", 3.0)
        assert "headset-web" not in rig.last_status.status  # STATUS= has the page's own part ("web quest-N")
    finally:
        c.close()
    assert wait_until(lambda: not rig.web.transport.connected(), 3.0)


def test_a_task_list_before_the_page_is_heard_reaches_it_once(tmp_path):
    r = WebRig(tmp_path)
    c = connect(r)  # connected, but it has sent nothing yet: the link does not know where it is
    late = None
    try:
        assert wait_until(lambda: r.web.transport.connected(), 2.0) and r.link.headset_addr is None
        tl = TaskList(tasks=["pour", "wipe", "stack"], current="pour")
        r.to_workstation(tl)
        assert wait_until(lambda: task_lists(c) == [tl], 3.0)
        stream(c, 0.5)  # now it is heard; it has the list already, so it does not get it again
        assert r.link.headset_addr[0].startswith("ws:")
        time.sleep(0.3)
        assert task_lists(c) == [tl]
        # a page that connects later gets it when it connects, and only then
        late = connect(r)
        assert wait_until(lambda: task_lists(late) == [tl], 2.0)
        stream(late, 0.5)
        time.sleep(0.3)
        assert task_lists(late) == [tl] and r.link.headset_addr[0] == "ws:" + late.welcome["sender"]
    finally:
        c.close()
        if late is not None:
            late.close()
        r.close()


def test_page_head_images_40_ms_late_are_paired_at_the_default_config(rig):
    c = connect(rig)
    captured: list[int] = []
    stop = threading.Event()
    th = threading.Thread(target=stream, args=(c, 30.0, captured), kwargs={"stop": stop}, daemon=True)
    th.start()
    try:
        assert wait_until(lambda: rig.link.clock_synced, 5.0)
        t0 = time.monotonic_ns() + 300_000_000
        frames = rig.frames_after(t0, 30, timeout=8.0)
        assert all(not f.missing & Missing.HEAD_POSE for f in frames), [Missing(f.missing).names() for f in frames]
        with_img = [f for f in frames if f.head_image is not None]
        assert len(with_img) >= 27, [Missing(f.missing).names() for f in frames]
        assert all(abs(f.head_image_t_ns - f.t_ns) <= 20e6 for f in with_img)  # the window is still 20 ms
        off = rig.link.offset_ns(time.monotonic_ns())
        edge_caps = [x - off for x in captured]
        nearest = [f for f in with_img if abs(f.head_image_t_ns - min(edge_caps, key=lambda x: abs(x - f.t_ns))) < 2e6]
        # The nearest image can be the one after the frame, in up to 57 ms + the socket's own time: most
        # make the 60 ms delay, the others find the one before (still within the window).
        assert len(nearest) >= 0.7 * len(with_img)
        assert [f.index for f in frames] == list(range(frames[0].index, frames[0].index + 30))
    finally:
        stop.set()
        th.join(timeout=3)
        c.close()
    assert wait_until(lambda: not rig.web.transport.connected(), 3.0)
