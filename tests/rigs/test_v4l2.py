"""The V4L2 camera driver against a fake VideoCapture with the V4L2 semantics."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from rigs import RigError
from rigs._v4l2 import V4L2Camera


class FakeCapture:
    """Just enough of cv2.VideoCapture: properties, auto exposure/WB that drift while
    auto is on, frames whose brightness follows exposure * gain."""

    def __init__(self, *, ignore=(), fail_read=False, size=(480, 640), opened=True):
        self.props = {
            cv2.CAP_PROP_FRAME_WIDTH: 640.0,
            cv2.CAP_PROP_FRAME_HEIGHT: 480.0,
            cv2.CAP_PROP_AUTO_EXPOSURE: 3.0,
            cv2.CAP_PROP_EXPOSURE: 100.0,
            cv2.CAP_PROP_GAIN: 10.0,
            cv2.CAP_PROP_AUTO_WB: 1.0,
            cv2.CAP_PROP_WB_TEMPERATURE: 4000.0,
            cv2.CAP_PROP_BUFFERSIZE: 4.0,
        }
        self.ignore = set(ignore)
        self.fail_read = fail_read
        self.size = size
        self.opened = opened
        self.grabs = 0
        self.released = False

    def isOpened(self):
        return self.opened

    def set(self, prop, value):
        if prop in self.ignore:
            return False
        self.props[prop] = float(value)
        return True

    def get(self, prop):
        return self.props.get(prop, 0.0)

    def grab(self):
        self.grabs += 1
        # Auto controls keep adjusting while they are on.
        if self.props[cv2.CAP_PROP_AUTO_EXPOSURE] == 3.0:
            self.props[cv2.CAP_PROP_EXPOSURE] = 150.0
        if self.props[cv2.CAP_PROP_AUTO_WB] == 1.0:
            self.props[cv2.CAP_PROP_WB_TEMPERATURE] = 5200.0
        return True

    def read(self):
        self.grab()
        if self.fail_read:
            return False, None
        level = min(
            255, int(self.props[cv2.CAP_PROP_EXPOSURE] * self.props[cv2.CAP_PROP_GAIN] / 10)
        )
        frame = np.zeros(self.size + (3,), np.uint8)
        frame[..., 0] = level  # blue channel in OpenCV's BGR order
        return True, frame

    def release(self):
        self.released = True


def _camera(fake, **kwargs):
    return V4L2Camera(
        "/dev/video9",
        width=640,
        height=480,
        open_capture=lambda d: fake,
        warmup_frames=3,
        awb_settle_frames=5,
        **kwargs,
    )


def test_auto_values_settle_then_are_locked_and_recorded():
    fake = FakeCapture()
    cam = _camera(fake)
    settings = cam.configure()
    assert settings["exposure"] == 150.0  # what auto exposure settled on
    assert settings["white_balance_temperature_k"] == 5200.0
    assert fake.props[cv2.CAP_PROP_AUTO_EXPOSURE] == 1.0  # manual
    assert fake.props[cv2.CAP_PROP_AUTO_WB] == 0.0
    image, meta = cam.capture()
    assert meta == settings
    # Locked: more frames do not change anything.
    for _ in range(5):
        cam.capture()
    assert fake.props[cv2.CAP_PROP_EXPOSURE] == 150.0
    assert image.shape == (480, 640, 3)
    assert image[0, 0, 2] == 150  # BGR -> RGB: blue is last
    cam.close()
    assert fake.released


def test_given_exposure_and_gain_are_applied_without_auto():
    fake = FakeCapture()
    settings = _camera(fake, exposure=80.0, gain=4.0).configure()
    assert settings["exposure"] == 80.0 and settings["gain"] == 4.0


def test_frames_are_flushed_before_each_photo():
    fake = FakeCapture()
    cam = _camera(fake)
    cam.configure()
    before = fake.grabs
    cam.capture()
    assert fake.grabs - before == cam.flush_frames + 1


def test_an_ignored_setting_is_an_error_naming_it():
    fake = FakeCapture(ignore={cv2.CAP_PROP_EXPOSURE})
    with pytest.raises(RigError, match=r"/dev/video9: setting exposure: expected 80, found 150"):
        _camera(fake, exposure=80.0).configure()


def test_unopenable_device_and_failed_read_are_clear_errors():
    with pytest.raises(RigError, match="/dev/video9: cannot open"):
        _camera(FakeCapture(opened=False)).configure()
    cam = _camera(FakeCapture(fail_read=True))
    cam.configure()
    with pytest.raises(RigError, match="no frame"):
        cam.capture()


def test_wrong_frame_size_is_an_error():
    cam = _camera(FakeCapture(size=(240, 320)))
    cam.configure()
    with pytest.raises(RigError, match=r"expected \(480, 640, 3\)"):
        cam.capture()


def test_a_bracketed_photo_sets_reads_back_and_restores_the_exposure():
    fake = FakeCapture()
    cam = _camera(fake, exposure=40.0, gain=4.0)
    cam.configure()
    locked, meta0 = cam.capture()
    brighter, meta = cam.capture(exposure_stops=1.0)
    assert meta["exposure"] == 80.0 and meta["exposure_stops"] == pytest.approx(1.0)
    assert int(brighter[0, 0, 2]) == 2 * int(locked[0, 0, 2])  # RGB: the fake's blue is last
    assert fake.props[cv2.CAP_PROP_EXPOSURE] == 40.0 and meta0["exposure"] == 40.0
    # A camera that ignores the bracket's exposure: an error naming exposure_stops.
    cam = _camera(FakeCapture(), exposure=40.0, gain=4.0)
    cam.configure()
    cam._cap.ignore.add(cv2.CAP_PROP_EXPOSURE)
    with pytest.raises(RigError, match=r"setting exposure_stops: expected 80, found 40"):
        cam.capture(exposure_stops=1.0)
