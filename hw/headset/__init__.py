"""The headset side of the edge: the UDP link (``HeadsetLink``), the emulator process
(``HeadsetEmulator``, ``egoguide emulate headset``) and its ground-truth motion (``Trajectory``)."""

from __future__ import annotations

from egoguide.hw.headset.emulator import HeadsetClock, HeadsetEmulator, HeadsetEmulatorConfig
from egoguide.hw.headset.link import HeadsetLink, HeadsetLinkConfig, HeadsetStats
from egoguide.hw.headset.trajectory import Trajectory

__all__ = ["HeadsetLink", "HeadsetLinkConfig", "HeadsetStats", "HeadsetEmulator", "HeadsetEmulatorConfig",
           "HeadsetClock", "Trajectory"]
