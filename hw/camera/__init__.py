"""Cameras: one interface, backends by device string, a capture thread, JPEG encoding.

    from egoguide.hw.camera import open_camera, CameraStream, JpegEncoder
    stream = CameraStream(open_camera("v4l2:///dev/video0?width=640&height=480&fps=20")).start()
    frame = stream.get(timeout=0.1)             # CameraFrame(t_ns, image, index, timestamp_source)
    jpeg = JpegEncoder(quality=80).encode(frame.image)   # protocol Image

Backends: ``v4l2://DEVICE`` (OpenCV/V4L2), ``video://FILE`` (plays a file), ``synthetic://`` (a moving
scene), ``emulated-v4l2://`` (the V4L2 backend's code on an emulated MJPG device). The simulated world adds its own with ``CAMERAS.register("sim", "egoguide.sim.camera:open_sim")``
(a factory taking a ``DeviceURL`` and returning a ``Camera``) or the ``egoguide.camera`` entry-point group.
"""

from __future__ import annotations

from egoguide.common.registry import DeviceURL, Registry
from egoguide.hw.camera.base import Camera, CameraError, CameraFrame
from egoguide.hw.camera.jpeg import JpegEncoder, decode_jpeg
from egoguide.hw.camera.stream import CameraStream

CAMERAS: Registry[Camera] = Registry("camera", {
    "v4l2": "egoguide.hw.camera.opencv:open_v4l2",
    "video": "egoguide.hw.camera.opencv:open_video",
    "synthetic": "egoguide.hw.camera.synthetic:open_synthetic",
    "emulated-v4l2": "egoguide.hw.camera.v4l2_emulator:open_emulated_v4l2",
    "sim": "egoguide.sim.devices:open_sim_camera",
}, needs={"v4l2": "opencv-python-headless", "video": "opencv-python-headless",
          "synthetic": "opencv-python-headless", "emulated-v4l2": "opencv-python-headless"})


def open_camera(url: str | DeviceURL) -> Camera:
    """The camera a device string names (not yet opened; ``CameraStream`` opens it)."""
    return CAMERAS.open(url)


__all__ = ["CAMERAS", "open_camera", "Camera", "CameraError", "CameraFrame", "CameraStream", "JpegEncoder",
           "decode_jpeg"]
