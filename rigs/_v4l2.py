"""A UVC camera through OpenCV's V4L2 backend, with exposure, gain and white balance
locked for the whole session.

Light fields are estimated from many photos at once, so every photo must share one
exposure, one gain and one white balance: automatic control is allowed to settle once,
its values are read, written back as manual values, verified by reading them back, and
recorded in every shot's metadata.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import cv2
import numpy as np

from ._config import CameraConfig
from ._errors import RigError

__all__ = ["V4L2Camera"]

# OpenCV's V4L2 backend passes the V4L2 menu values through.
_AUTO_EXPOSURE_MANUAL = 1.0
_AUTO_EXPOSURE_AUTO = 3.0


class V4L2Camera:
    """An OpenCV ``VideoCapture`` camera implementing ``rigs.Camera``.

    Parameters
    ----------
    device : str
        ``/dev/videoN`` or an index (``"0"``).
    width, height : int
        Requested (and verified) frame size.
    exposure, gain : float or None
        Manual values to lock; ``None`` locks what auto exposure settled on.
    warmup_frames : int
        Frames dropped after opening and after changing settings.
    awb_settle_frames : int
        Frames given to auto white balance before it is frozen.
    flush_frames : int
        Frames dropped before each photo: V4L2 queues a few buffers, and frames taken
        while the rig was still moving must not be used.
    open_capture : callable, optional
        ``open_capture(device) -> VideoCapture-like``; tests pass a fake.
    """

    def __init__(
        self,
        device: str,
        *,
        width: int,
        height: int,
        exposure: float | None = None,
        gain: float | None = None,
        warmup_frames: int = 10,
        awb_settle_frames: int = 30,
        flush_frames: int = 4,
        open_capture: Callable[[Any], Any] | None = None,
    ):
        self.device = device
        self.width = width
        self.height = height
        self.exposure = exposure
        self.gain = gain
        self.warmup_frames = warmup_frames
        self.awb_settle_frames = awb_settle_frames
        self.flush_frames = flush_frames
        self._open = open_capture or _open_v4l2
        self._cap = None
        self.settings: dict[str, Any] = {}

    @classmethod
    def from_config(cls, config: CameraConfig, **kwargs: Any) -> V4L2Camera:
        """From the rig file's ``[camera]`` table."""
        return cls(
            config.device,
            width=config.width,
            height=config.height,
            exposure=config.exposure_v4l2,
            gain=config.gain,
            warmup_frames=config.warmup_frames,
            awb_settle_frames=config.awb_settle_frames,
            **kwargs,
        )

    # -- helpers ---------------------------------------------------------------------------

    def _fail(self, what: str) -> RigError:
        return RigError(f"camera {self.device}: {what}")

    def _drop(self, count: int) -> None:
        for _ in range(count):
            if not self._cap.grab():
                raise self._fail("no frame while dropping warm-up frames (unplugged?)")

    def _set_verified(self, prop: int, name: str, value: float, *, tolerance: float) -> float:
        self._cap.set(prop, value)
        found = float(self._cap.get(prop))
        if not abs(found - value) <= tolerance:
            raise self._fail(
                f"setting {name}: expected {value:g}, found {found:g} when read back (the "
                "driver ignored it: is the control unsupported, or locked by another program?)"
            )
        return found

    # -- protocol --------------------------------------------------------------------------

    def configure(self, **_: Any) -> dict[str, Any]:
        """Open the camera, let auto exposure and white balance settle, then lock them.

        Returns
        -------
        dict
            The locked values, recorded in every shot.
        """
        self._cap = self._open(self.device)
        if self._cap is None or not self._cap.isOpened():
            raise self._fail(
                "cannot open the device (check the path, permissions, and that "
                "no other program holds it)"
            )
        cap = self._cap
        self._set_verified(cv2.CAP_PROP_FRAME_WIDTH, "frame width", self.width, tolerance=0)
        self._set_verified(cv2.CAP_PROP_FRAME_HEIGHT, "frame height", self.height, tolerance=0)
        cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)  # fewer stale frames where supported
        # Exposure and gain: auto first (unless both are given), then frozen.
        if self.exposure is None or self.gain is None:
            cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, _AUTO_EXPOSURE_AUTO)
            self._drop(self.warmup_frames)
        exposure = self.exposure if self.exposure is not None else cap.get(cv2.CAP_PROP_EXPOSURE)
        gain = self.gain if self.gain is not None else cap.get(cv2.CAP_PROP_GAIN)
        self._set_verified(
            cv2.CAP_PROP_AUTO_EXPOSURE,
            "auto exposure (manual mode)",
            _AUTO_EXPOSURE_MANUAL,
            tolerance=0,
        )
        exposure = self._set_verified(
            cv2.CAP_PROP_EXPOSURE, "exposure", float(exposure), tolerance=max(1.0, 0.01 * exposure)
        )
        gain = self._set_verified(cv2.CAP_PROP_GAIN, "gain", float(gain), tolerance=1.0)
        # White balance: settle once, freeze at the value found.
        cap.set(cv2.CAP_PROP_AUTO_WB, 1)
        self._drop(self.awb_settle_frames)
        temperature = float(cap.get(cv2.CAP_PROP_WB_TEMPERATURE))
        self._set_verified(cv2.CAP_PROP_AUTO_WB, "auto white balance (off)", 0, tolerance=0)
        temperature = self._set_verified(
            cv2.CAP_PROP_WB_TEMPERATURE, "white balance temperature", temperature, tolerance=50
        )
        self._drop(self.warmup_frames)
        self.settings = {
            "device": self.device,
            "width": self.width,
            "height": self.height,
            "exposure": exposure,
            "gain": gain,
            "white_balance_temperature_k": temperature,
            "auto_exposure": False,
            "auto_white_balance": False,
        }
        return dict(self.settings)

    def capture(self, *, exposure_stops: float = 0.0) -> tuple[np.ndarray, dict[str, Any]]:
        """One photo with the locked settings: (h, w, 3) uint8 RGB, metadata.

        ``exposure_stops``: the locked exposure times ``2**stops`` for this photo (a
        bracket), set and read back like every setting, then the locked one restored.
        V4L2's exposure is in the driver's units (usually 100 us), linear in time.
        """
        if self._cap is None:
            raise self._fail("capture before configure()")
        metadata = dict(self.settings)
        locked = float(self.settings["exposure"])
        if exposure_stops:
            asked = locked * 2.0**exposure_stops
            used = self._set_verified(
                cv2.CAP_PROP_EXPOSURE, "exposure_stops", asked, tolerance=max(1.0, 0.01 * asked)
            )
            metadata.update(exposure=used, exposure_stops=float(np.log2(used / locked)))
        try:
            self._drop(self.flush_frames)
            ok, frame = self._cap.read()
        finally:
            if exposure_stops:
                self._set_verified(
                    cv2.CAP_PROP_EXPOSURE, "exposure", locked, tolerance=max(1.0, 0.01 * locked)
                )
        if not ok or frame is None:
            raise self._fail("no frame (read failed)")
        if frame.shape[:2] != (self.height, self.width) or frame.ndim != 3:
            raise self._fail(f"frame of {frame.shape}, expected ({self.height}, {self.width}, 3)")
        return np.ascontiguousarray(frame[:, :, ::-1]), metadata

    def close(self) -> None:
        """Release the device; never raises."""
        if self._cap is not None:
            try:
                self._cap.release()
            finally:
                self._cap = None


def _open_v4l2(device: str):
    target: int | str = int(device) if str(device).isdigit() else device
    return cv2.VideoCapture(target, cv2.CAP_V4L2)
