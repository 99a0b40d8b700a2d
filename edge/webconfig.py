"""The ``[web]`` section of the edge config: the headset page and its WebSocket (edge/webserver.py).

Kept apart from the server so that reading a config never imports ``websockets``.
"""

from __future__ import annotations

from dataclasses import dataclass

WEB_PORT = 7730  # HTTP(S) + WebSocket, one port: the page and its link share an origin


@dataclass
class WebSection:
    enabled: bool = False  # serve the WebXR headset page (docs/headset-quest.md)
    bind: str = f"0.0.0.0:{WEB_PORT}"
    # "auto": https with cert_file/key_file if given, else a self-signed certificate generated into
    # state_dir (WebXR and the camera need a secure context); "off": plain http (only for
    # http://localhost through `adb reverse`, or a browser told to trust this origin)
    tls: str = "auto"
    cert_file: str = ""
    key_file: str = ""
    state_dir: str = "/var/lib/egoguide/web"  # generated certificate, paired sessions; "" = keep nothing
    hostnames: str = ""  # extra names/IPs for the generated certificate, comma-separated
    code_ttl_s: float = 300.0  # the pairing code rotates this often (and after each use)
    session_ttl_s: float = 30 * 86400.0  # a paired page stays paired this long without pairing again
    max_sessions: int = 8  # paired pages remembered; the least recently seen is forgotten first
    max_failures: int = 5  # wrong codes from one address within failure_window_s before it is locked out
    max_failures_total: int = 20  # ... from all addresses together, before pairing pauses for everyone
    failure_window_s: float = 60.0
    lockout_s: float = 60.0
    # what the page does (sent to it when it connects)
    hand: str = "right"  # the controller clamped on the gripper: "left" or "right"
    record_button: str = "trigger"  # toggles recording: trigger, grip, a, b, thumbstick
    partial_button: str = "a"  # marks the next demonstration as a partial (mid-task) start
    task_button: str = "b"  # steps through the workstation's task list
    # passthrough camera samples per second (0 = no head images); the edge pairs a head image with a
    # wrist frame only within merge.head_image_window_ms (20 ms), so below 25 Hz some frames get none
    camera_hz: float = 30.0
    camera_width: int = 640
    camera_height: int = 480
    camera_quality: float = 0.7  # JPEG quality, 0..1
    camera_label: str = ""  # pick the camera whose label contains this (e.g. "left"); "" = the default
    ping_interval_s: float = 5.0  # WebSocket keep-alive; a dead connection is dropped after two misses

    def __post_init__(self) -> None:
        if self.tls not in ("auto", "off"):
            raise ValueError(f"web.tls must be 'auto' or 'off', not {self.tls!r}")
        if self.hand not in ("left", "right"):
            raise ValueError(f"web.hand must be 'left' or 'right', not {self.hand!r}")
        for k in ("record_button", "partial_button", "task_button"):
            v = getattr(self, k)
            if v not in ("trigger", "grip", "a", "b", "thumbstick", ""):
                raise ValueError(f"web.{k} must be one of trigger, grip, a, b, thumbstick (or ''), not {v!r}")
        if bool(self.cert_file) != bool(self.key_file):
            raise ValueError("web.cert_file and web.key_file go together")
        if not 0 <= self.camera_hz <= 60:
            raise ValueError("web.camera_hz must be 0..60")
        if not (16 <= self.camera_width <= 4096 and 16 <= self.camera_height <= 4096):
            raise ValueError("web.camera_width and camera_height must be 16..4096")
        if not 0.05 <= self.camera_quality <= 1.0:
            raise ValueError("web.camera_quality must be 0.05..1")
        for k in ("code_ttl_s", "session_ttl_s", "failure_window_s", "lockout_s", "ping_interval_s"):
            if not getattr(self, k) > 0:
                raise ValueError(f"web.{k} must be positive")
        for k in ("max_sessions", "max_failures", "max_failures_total"):
            if getattr(self, k) < 1:
                raise ValueError(f"web.{k} must be at least 1")

    def page_config(self) -> dict[str, object]:
        """What the page is told in its welcome."""
        return {"hand": self.hand, "record_button": self.record_button, "partial_button": self.partial_button,
                "task_button": self.task_button,
                "camera": {"rate": self.camera_hz, "width": self.camera_width, "height": self.camera_height,
                           "quality": self.camera_quality, "label": self.camera_label}}
