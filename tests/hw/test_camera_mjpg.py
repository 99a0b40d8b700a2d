"""An MJPG camera's own JPEG passes through undecoded (V4L2Camera on an emulated capture device that
behaves as OpenCV's V4L2 backend does), is checked as the protocol checks it, and is decoded only on
demand; a resize, or passthrough off, encodes as before."""

from __future__ import annotations

import numpy as np
import pytest

from egoguide.hw.camera import CameraError, CameraFrame, JpegEncoder, open_camera
from egoguide.hw.camera.v4l2_emulator import EmulatedCapture
from egoguide.protocol.types import jpeg_size

URL = "emulated-v4l2://?width=160&height=120&fps=200&fourcc=MJPG&quality=70"


def test_mjpg_frames_come_undecoded_and_pass_through_unchanged():
    cam = open_camera(URL)
    with cam:
        f = cam.read()
        assert cam.raw and f.jpeg is not None and not f.decoded
        assert (f.width, f.height) == (160, 120) == jpeg_size(f.jpeg)
        assert f.jpeg.endswith(b"\xff\xd9")  # the driver's zero padding is cut at the EOI marker
        enc = JpegEncoder(quality=80)
        img = enc.encode_frame(f)
        assert img.data == f.jpeg and (img.width, img.height) == (160, 120)
        assert enc.passed == 1 and enc.encoded == 0 and not f.decoded  # never decoded
        assert cam.cap.decodes == 0  # the backend did not convert either


def test_pixels_are_decoded_on_demand_and_a_resize_re_encodes():
    with open_camera(URL) as cam:
        f = cam.read()
        assert f.image.shape == (120, 160, 3) and f.decoded
        enc = JpegEncoder(quality=80, width=80, height=60)
        img = enc.encode_frame(f)
        assert (img.width, img.height) == (80, 60) == jpeg_size(img.data)
        assert enc.passed == 0 and enc.encoded == 1


def test_passthrough_off_and_raw_off_decode_as_before():
    with open_camera(URL) as cam:
        f = cam.read()
        enc = JpegEncoder(quality=80, passthrough=False)
        assert enc.encode_frame(f).data != f.jpeg and enc.encoded == 1
    with open_camera(URL + "&raw=0") as cam:
        f = cam.read()
        assert not cam.raw and f.jpeg is None and f.decoded and cam.cap.decodes == 1
        assert JpegEncoder(quality=80).encode_frame(f).width == 160


def test_a_corrupt_camera_jpeg_is_a_counted_read_error_not_a_crash():
    cam = open_camera(URL)
    with cam:
        cap: EmulatedCapture = cam.cap
        cap.frames = [np.frombuffer(b"\xff\xd8\xff\xe0garbage-without-a-frame-header", np.uint8).reshape(1, -1)]
        with pytest.raises(CameraError) as e:
            cam.read()
        assert e.value.code == "corrupt" and not e.value.fatal


def test_a_frame_needs_pixels_or_jpeg():
    with pytest.raises(ValueError):
        CameraFrame(0, None, 1)
