"""Issue 17, minor: fragments that never complete are bad packets too. Before the fix the daemon's
"bad packets" count summed malformed, unauthenticated and replayed messages only; 6,000
never-completing fragments did not appear (the UDP transport counts them in its reassembler, and
they were expired only when another datagram arrived)."""

from __future__ import annotations

import re
import socket

import pytest
from ws_support import daemon_thread, ws_config

from egoguide.hw.testing import free_udp_port, wait_until
from egoguide.protocol.transport.fragment import HEADER, MAGIC

pytestmark = pytest.mark.faults


def bad_count(line: str) -> int:
    m = re.search(r"(\d+) bad packets", line)
    return int(m.group(1)) if m else 0


def test_never_completing_fragments_count_as_bad_packets(tmp_path):
    port = free_udp_port()
    with daemon_thread(ws_config(tmp_path, port)) as d:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            n = 300
            for msg_id in range(1, n + 1):  # the first of two fragments, each message; the second never comes
                s.sendto(HEADER.pack(MAGIC, msg_id, 2000, 0, 2, 0) + b"x" * 1000, ("127.0.0.1", port))
            # they expire after the reassembly timeout (0.5 s) with no further datagram arriving
            assert wait_until(lambda: bad_count(d.status_line()) >= n, 30), d.status_line()
            # and the daemon keeps serving: a malformed datagram is counted on top
            s.sendto(b"not a message", ("127.0.0.1", port))
            assert wait_until(lambda: bad_count(d.status_line()) >= n + 1, 30), d.status_line()
        finally:
            s.close()
