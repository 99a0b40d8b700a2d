"""The headset side of the edge: the UDP link (``HeadsetLink``), the emulator process
(``HeadsetEmulator``, ``egoguide emulate headset``) and its ground-truth motion (``Trajectory``)."""

from __future__ import annotations

from .emulator import HeadsetClock, HeadsetEmulator, HeadsetEmulatorConfig
from .link import HeadsetLink, HeadsetLinkConfig, HeadsetStats
from .trajectory import Trajectory

__all__ = ["HeadsetLink", "HeadsetLinkConfig", "HeadsetStats", "HeadsetEmulator", "HeadsetEmulatorConfig",
           "HeadsetClock", "Trajectory"]
