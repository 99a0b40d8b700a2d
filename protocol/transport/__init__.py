"""Transports by URL, pyserial ``serial_for_url`` style (TRANSPORTS.md §4)::

    open_transport("udp://192.168.1.20:7720?bind=0.0.0.0:7721", sender="edge-01", clock="edge")
    open_transport("udp://?bind=0.0.0.0:7720")               # receive-only, or reply=1 to answer senders
    open_transport("udpm://239.255.76.67:7667?ttl=0")        # LCM multicast bus
    open_transport("memq://")                                # LCM in-process queue (tests)

Backends are imported lazily from ``BACKENDS`` (scheme -> (module, class)), so a Raspberry Pi without
the ``lcm`` package can still open ``udp://``.
"""

from __future__ import annotations

import importlib
from typing import Any

from egoguide.protocol.limits import DEFAULT_LIMITS, Limits
from egoguide.protocol.transport.base import Received, Transport, TransportStats
from egoguide.protocol.transport.common import TransportError

# scheme -> (module relative to this package, factory function in it taking (url, **options))
BACKENDS: dict[str, tuple[str, str]] = {
    "udp": (".udp", "from_url"),
    "udpm": (".lcm", "from_url"),
    "memq": (".lcm", "from_url"),
}
_NEEDS = {".lcm": "the 'lcm' Python package (pip install lcm; it is in the 'workstation' extra)"}


def open_transport(
    url: str,
    *,
    key: bytes | str | None = None,
    sender: str = "",
    clock: str = "",
    limits: Limits = DEFAULT_LIMITS,
    **opts: Any,
) -> Transport:
    """Open the transport a URL names. Keyword options override the URL's query options."""
    scheme, sep, _ = url.partition("://")
    if not sep:
        raise TransportError(f"transport URL needs a scheme, e.g. udp://HOST:PORT; got {url!r}")
    entry = BACKENDS.get(scheme.lower())
    if entry is None:
        raise TransportError(f"unknown transport scheme {scheme!r} in {url!r}; known: {', '.join(sorted(BACKENDS))}")
    module, func = entry
    try:
        mod = importlib.import_module(module, __name__)
    except ImportError as e:
        need = _NEEDS.get(module, str(e))
        raise TransportError(f"{scheme}:// needs {need}: {e}") from None
    factory = getattr(mod, func)
    transport: Transport = factory(url, key=key, sender=sender, clock=clock, limits=limits, **opts)
    return transport


__all__ = ["BACKENDS", "open_transport", "Transport", "TransportStats", "Received", "TransportError"]
