"""Camera contract (synthetic scene, video-file playback), capture thread faults, JPEG encoding."""

from __future__ import annotations

import os
import time

import numpy as np
import pytest

from egoguide.common.registry import DeviceURLError
from egoguide.hw.camera import CameraError, CameraStream, JpegEncoder, decode_jpeg, open_camera
from egoguide.hw.testing import wait_until
from egoguide.protocol import DEFAULT_LIMITS


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    import cv2

    from egoguide.hw.camera.synthetic import SyntheticCamera

    path = str(tmp_path_factory.mktemp("video") / "clip.mp4")
    w = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"mp4v"), 30.0, (320, 240))
    assert w.isOpened()
    cam = SyntheticCamera(320, 240)
    for i in range(15):
        w.write(cam.render(i / 30.0, i))
    w.release()
    return path


class SyntheticRig:
    def __init__(self, tmp_path, clip):
        self.node = tmp_path / "video9"
        self.node.touch()
        self.url = f"synthetic://?width=320&height=240&fps=40&device={self.node}"

    def unplug(self):
        os.unlink(self.node)

    def replug(self):
        self.node.touch()


class VideoRig:
    def __init__(self, tmp_path, clip):
        self.path = tmp_path / "play.mp4"
        self.away = tmp_path / "away.mp4"
        os.link(clip, self.path)
        self.url = f"video://{self.path}?fps=40"

    def unplug(self):
        os.rename(self.path, self.away)

    def replug(self):
        os.rename(self.away, self.path)


@pytest.fixture(params=[SyntheticRig, VideoRig], ids=["synthetic", "video"])
def rig(request, tmp_path, clip):
    return request.param(tmp_path, clip)


class TestCameraContract:
    def test_frames_have_size_order_and_fresh_timestamps(self, rig):
        cam = open_camera(rig.url)
        with cam:
            frames = [cam.read() for _ in range(5)]
        assert all(f.image.shape == (240, 320, 3) and f.image.dtype == np.uint8 for f in frames)
        assert [f.index for f in frames] == [1, 2, 3, 4, 5]
        ts = [f.t_ns for f in frames]
        assert ts == sorted(ts) and abs(ts[-1] - time.monotonic_ns()) < 200e6
        assert not np.array_equal(frames[0].image, frames[-1].image)  # the scene moves

    def test_stream_keeps_the_configured_rate(self, rig):
        st = CameraStream(open_camera(rig.url)).start()
        try:
            got = []
            end = time.monotonic() + 0.6
            while time.monotonic() < end:
                f = st.get(0.2)
                if f is not None:
                    got.append(f)
            assert 0.6 * 40 * 0.7 <= len(got) <= 0.6 * 40 * 1.3
            assert len({f.index for f in got}) == len(got)  # each frame handed out once
            assert st.info().state == "ok"
        finally:
            st.stop()

    def test_slow_consumer_gets_the_newest_frame_and_drops_are_counted(self, rig):
        st = CameraStream(open_camera(rig.url)).start()
        try:
            assert st.get(1.0) is not None
            time.sleep(0.3)  # ~12 frames arrive, we take one
            f = st.get(0.1)
            assert f is not None and time.monotonic_ns() - f.t_ns < 60e6
            assert st.dropped >= 8
        finally:
            st.stop()

    def test_unplug_and_replug(self, rig):
        st = CameraStream(open_camera(rig.url), reopen_min_s=0.05, stale_s=0.3).start()
        try:
            assert st.get(1.0) is not None
            rig.unplug()
            assert wait_until(lambda: st.errors.get("disconnected") >= 2, 3.0)
            assert wait_until(lambda: st.info().state == "down", 2.0)
            rig.replug()
            assert wait_until(lambda: st.reconnects == 1, 3.0)
            st.get(0.5)
            assert st.get(0.5) is not None
        finally:
            st.stop()


def test_v4l2_device_missing_is_a_clear_fatal_error():
    cam = open_camera("v4l2:///dev/video97?width=640&height=480&fps=20")
    with pytest.raises(CameraError, match="does not exist") as e:
        cam.open()
    assert e.value.fatal and e.value.code == "disconnected"


def test_v4l2_stream_retries_a_missing_camera_without_dying():
    st = CameraStream(open_camera("v4l2:///dev/video97"), reopen_min_s=0.02, reopen_max_s=0.05).start()
    try:
        assert wait_until(lambda: st.errors.get("disconnected") >= 3, 2.0)
        assert st.info().state == "down" and "video97" in st.info().last_error
    finally:
        st.stop()


@pytest.mark.parametrize("url", ["synthetic://?width=abc", "synthetic://?colour=1", "video://", "webcam://0",
                                 "v4l2:///dev/video0?fourcc=MJPEG"])
def test_bad_camera_strings(url):
    with pytest.raises((DeviceURLError, CameraError)):
        open_camera(url)


def test_jpeg_quality_and_resize(jpeg):
    from egoguide.hw.camera.synthetic import SyntheticCamera

    img = SyntheticCamera(640, 480).render(1.0)
    hi = JpegEncoder(quality=95).encode(img)
    lo = JpegEncoder(quality=30).encode(img)
    assert (hi.width, hi.height) == (640, 480) and len(lo.data) < len(hi.data)
    hi.validate(DEFAULT_LIMITS)  # what a receiver checks: a real JPEG of the declared size
    small = JpegEncoder(quality=80, width=224, height=168).encode(img)
    assert (small.width, small.height) == (224, 168)
    assert decode_jpeg(small.data).shape == (168, 224, 3)
    back = decode_jpeg(hi.data).astype(float)
    assert np.abs(back - img).mean() < 4.0  # quality 95 is close to the original
    with pytest.raises(ValueError):
        JpegEncoder(quality=0)
