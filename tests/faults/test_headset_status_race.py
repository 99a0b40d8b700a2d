"""Issue 17, found by benchmarks/soak.py: the edge process exited (status 1) after about four minutes
of recording, from its status line:

    File "hw/headset/link.py", line 383, in info
      rate = rate_from_times([t for t in self._recv_times if now - t < 2e9], now)
    RuntimeError: deque mutated during iteration

``HeadsetLink.info()`` (the main loop's DeviceStatus / STATUS=) iterates the deque of receive times
that the link's receive thread appends to. Deployed, the edge dies mid-episode and systemd restarts
it: the person's episode ends and the rest is a fragment. Here the race is made likely: the headset
sends at 2 kHz while ``info()`` is called in a loop, as the edge calls it (a few seconds at most)."""

from __future__ import annotations

import io
import sys
import time

import pytest

from egoguide.hw.headset import HeadsetEmulator, HeadsetEmulatorConfig, HeadsetLink, HeadsetLinkConfig
from egoguide.hw.testing import free_udp_port, wait_until

pytestmark = pytest.mark.faults


# Regression: HeadsetLink.info() iterated _recv_times while the receive thread appended to it
# (RuntimeError: deque mutated during iteration), and the edge exited (seen after ~4 min of benchmarks/soak.py).
def test_device_status_while_the_headset_streams_never_raises():
    port = free_udp_port()
    link = HeadsetLink(HeadsetLinkConfig(bind=("127.0.0.1", 0), guidance_port=port)).start()
    emu = HeadsetEmulator(HeadsetEmulatorConfig(edge=link.local_addr, bind=("127.0.0.1", port), rate_hz=2000,
                                                head_image_hz=0, quiet=True), out=io.StringIO()).start()
    try:
        assert wait_until(lambda: link.last_packet_t, 10)
        old = sys.getswitchinterval()
        sys.setswitchinterval(1e-6)  # threads switch as often as on a busy Pi
        try:
            end = time.monotonic() + 5
            while time.monotonic() < end:
                link.info()  # raised RuntimeError: deque mutated during iteration
        finally:
            sys.setswitchinterval(old)
    finally:
        emu.stop()
        link.stop()
