"""A machine-vision camera (GigE Vision, USB3 Vision) through harvesters and a GenTL
producer, with every setting locked, read back and recorded.

A GenICam camera describes its features in a node map (SFNC names: ``ExposureTime``,
``Gain``, ``PixelFormat``, ``BalanceRatio``, ...). The driver turns every automatic
control off, writes each value the rig file asks for, reads it back, and refuses to
start when the camera lacks a feature, rejects a value or reports another one: a light
field needs one exposure, one gain and one white balance for every photo. Frames are
taken on a software trigger sent after the rig has settled, so no frame exposed while
the arm was moving (or queued before the shot) is ever used.

Raw sensor data (mono or Bayer, 8 to 16 bits) is linear in radiance times exposure
time: it becomes ``linear16`` RGB, scaled so that the sensor's white level is
``white_level`` in the metadata. Bayer mosaics are demosaiced by OpenCV's bilinear
``cvtColor``.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ._config import RigConfig
from ._errors import RigError

__all__ = ["GenICamCamera", "frame_to_rgb", "pixel_format_layout"]

try:  # the binding harvesters is built on; its exceptions are what a camera raises
    from genicam import genapi as _genapi
    from genicam import gentl as _gentl

    _GENICAM_ERRORS: tuple[type[BaseException], ...] = (
        _genapi.GenericException,
        _gentl.GenericException,
    )
    _TIMEOUTS: tuple[type[BaseException], ...] = (_gentl.TimeoutException, _genapi.TimeoutException)
except ImportError:  # pragma: no cover - genicam is a dependency; only a fake can run then
    _GENICAM_ERRORS = ()
    _TIMEOUTS = ()

# GenICam (PFNC) names a Bayer pattern by its first row's first two pixels; OpenCV's
# old constants name it by the second row's second and third pixels, one pixel down and
# right: PFNC BayerRG (R G / G B) is OpenCV's "BG". tests/rigs/test_genicam.py checks
# every pattern on a synthetic mosaic.
_BAYER_TO_CV = {
    "RG": cv2.COLOR_BayerBG2RGB,
    "BG": cv2.COLOR_BayerRG2RGB,
    "GR": cv2.COLOR_BayerGB2RGB,
    "GB": cv2.COLOR_BayerGR2RGB,
}
_CHANNELS = ("Red", "Green", "Blue")  # BalanceRatioSelector entries (SFNC)
_DRAIN_S = 0.001  # wait for a stale buffer before each trigger (harvesters needs > 0)


def pixel_format_layout(pixel_format: str) -> tuple[str, str, int]:
    """``(kind, bayer_pattern, bits)`` of a PFNC name: ``("bayer", "RG", 12)`` for
    ``BayerRG12``, ``("mono", "", 8)``, ``("rgb", "", 8)``.

    Raises
    ------
    ValueError
        For a format the driver cannot turn into linear RGB.
    """
    match = re.fullmatch(r"(Mono|Bayer(RG|BG|GR|GB))(8|10|12|14|16)|RGB8", pixel_format)
    if match is None:
        raise ValueError(f"pixel format {pixel_format!r} is not supported")
    if pixel_format == "RGB8":
        return "rgb", "", 8
    kind = "mono" if match.group(1) == "Mono" else "bayer"
    return kind, match.group(2) or "", int(match.group(3))


def frame_to_rgb(
    data: np.ndarray, width: int, height: int, pixel_format: str, *, gamma_encoded: bool = False
) -> tuple[np.ndarray, str, int | None]:
    """A camera frame as the contract's RGB image.

    Parameters
    ----------
    data : (height * width * c,) uint8 or uint16
        The buffer component's pixel values as harvesters expands them (one value per
        pixel and channel, least significant bits aligned).
    width, height : int
        Frame size, px.
    pixel_format : str
        The frame's PFNC format (``component.data_format``).
    gamma_encoded : bool
        The camera reports gamma applied to its RGB8 output.

    Returns
    -------
    image : (height, width, 3) uint16 linear or uint8 sRGB
    encoding : str
        ``"linear16"``, or ``"srgb8"`` for gamma-encoded RGB8.
    white_level : int or None
        The sensor's full scale in ``image``'s units, ``(2**bits - 1) << (16 - bits)``
        (65520 for 12 bits); None for srgb8.
    """
    kind, pattern, bits = pixel_format_layout(pixel_format)
    channels = 3 if kind == "rgb" else 1
    values = np.asarray(data).reshape(height, width, channels) if channels == 3 else None
    if kind == "rgb" and gamma_encoded:
        return np.ascontiguousarray(values, dtype=np.uint8), "srgb8", None
    shift = 16 - bits
    white_level = ((1 << bits) - 1) << shift
    if kind == "rgb":
        return values.astype(np.uint16) << shift, "linear16", white_level
    plane = np.asarray(data).reshape(height, width).astype(np.uint16)
    # Values above the format's bit depth are not pixels the sensor can produce.
    plane = np.minimum(plane, (1 << bits) - 1) << shift
    if kind == "mono":
        return np.repeat(plane[:, :, None], 3, axis=2), "linear16", white_level
    rgb = cv2.cvtColor(plane, _BAYER_TO_CV[pattern])
    return np.minimum(rgb, white_level).astype(np.uint16), "linear16", white_level


class GenICamCamera:
    """A GenTL camera through harvesters implementing ``rigs.Camera``.

    Parameters
    ----------
    cti : path
        The GenTL producer (.cti).
    width, height : int
        Frame size to set and verify, px.
    exposure_time_us : float
        ExposureTime to lock, microseconds.
    gain_db : float
        Gain to lock, dB.
    pixel_format : str
        PixelFormat to lock (see :func:`pixel_format_layout`).
    serial_number : str
        The camera to open; empty: the one at ``device_index``.
    device_index : int
    white_balance_ratios : (3,) float or None
        BalanceRatio of red, green and blue; None runs BalanceWhiteAuto once and locks
        what it found.
    timeout_s : float
        Wait for a frame after the trigger, s.
    awb_frames : int
        Frames given to BalanceWhiteAuto ``Once`` before its result is read.
    harvester_factory : callable, optional
        ``harvester_factory() -> Harvester-like``; tests pass a twin.
    """

    def __init__(
        self,
        cti: str | Path,
        *,
        width: int,
        height: int,
        exposure_time_us: float,
        gain_db: float = 0.0,
        pixel_format: str = "BayerRG12",
        serial_number: str = "",
        device_index: int = 0,
        white_balance_ratios: tuple[float, ...] | None = None,
        timeout_s: float = 2.0,
        awb_frames: int = 5,
        harvester_factory: Callable[[], Any] | None = None,
    ):
        self.cti = str(cti)
        self.width = width
        self.height = height
        self.exposure_time_us = float(exposure_time_us)
        self.gain_db = float(gain_db)
        self.pixel_format = pixel_format
        self.serial_number = serial_number
        self.device_index = device_index
        self.white_balance_ratios = white_balance_ratios
        self.timeout_s = timeout_s
        self.awb_frames = awb_frames
        self._factory = harvester_factory or _default_harvester
        self.name = f"serial {serial_number}" if serial_number else f"device {device_index}"
        self._harvester = None
        self._ia = None
        self._nodes = None
        self._gamma_encoded = False
        self.settings: dict[str, Any] = {}

    @classmethod
    def from_rig(cls, rig: RigConfig, **kwargs: Any) -> GenICamCamera:
        """From the rig file's ``[camera]`` and ``[camera.genicam]`` tables.

        The producer is checked here, when the camera is opened, not when the rig file
        is loaded: a rig file is also read where no camera is attached (planning,
        ``--plan-only``, the reference docs), and a producer is a per-machine install.

        Raises
        ------
        RigError
            Naming ``camera.genicam.cti`` and the path when the file does not exist.
        """
        config = rig.camera.genicam
        if config is None:
            raise RigError(
                f"{rig.source}: key 'camera.genicam': expected a table [camera.genicam] "
                "(driver = 'genicam'), found nothing",
                file=rig.source,
                key="camera.genicam",
            )
        path = rig.resolve_path(config.cti)
        if not path.is_file():
            raise RigError(
                f"{rig.source}: key 'camera.genicam.cti': expected an existing GenTL producer "
                f"file (.cti), found {str(path)!r}, which does not exist (install the camera "
                "vendor's producer, or correct the path: relative paths start at the rig file)",
                file=rig.source,
                key="camera.genicam.cti",
            )
        return cls(
            path,
            width=rig.camera.width,
            height=rig.camera.height,
            exposure_time_us=config.exposure_time_us,
            gain_db=config.gain_db,
            pixel_format=config.pixel_format,
            serial_number=config.serial_number,
            device_index=config.device_index,
            white_balance_ratios=config.white_balance_ratios,
            timeout_s=config.timeout_s,
            **kwargs,
        )

    # -- nodes -----------------------------------------------------------------------------

    def _fail(self, what: str) -> RigError:
        return RigError(f"camera genicam ({self.name}): {what}")

    def _node(self, name: str, *, required: bool = True, why: str = ""):
        node = getattr(self._nodes, name, None)  # GenApi's node map: AttributeError if absent
        if node is None and required:
            raise self._fail(
                f"node {name}: the camera has no such feature{' (' + why + ')' if why else ''}"
            )
        return node

    def _read(self, name: str, node=None) -> Any:
        node = node if node is not None else self._node(name)
        try:
            return node.value
        except _GENICAM_ERRORS as exc:
            raise self._fail(f"node {name}: cannot be read: {_short(exc)}") from None

    def _write(
        self, name: str, value: Any, *, tolerance: float = 0.0, required: bool = True, why=""
    ) -> Any:
        """Write a node, read it back, and return what the camera reports.

        ``tolerance`` is relative (numbers): cameras round an exposure to their line
        time, a gain to their step.
        """
        node = self._node(name, required=required, why=why)
        if node is None:
            return None
        try:
            node.value = value
        except _GENICAM_ERRORS as exc:
            raise self._fail(
                f"node {name}: cannot set {value!r}: {_short(exc)}{_allowed(node)}"
            ) from None
        found = self._read(name, node)
        if isinstance(value, str | bool | int):  # entries, flags, sizes: exactly
            same = found == value
        else:
            step = _number(getattr(node, "inc", None)) if _has_inc(node) else 0.0
            same = abs(float(found) - float(value)) <= max(tolerance * abs(value), step or 0.0)
        if not same:
            raise self._fail(
                f"node {name}: asked {value!r}, found {found!r} when read back (the camera "
                f"changed or ignored it: is another program or an auto mode controlling it?)"
                f"{_allowed(node)}"
            )
        return found

    def _write_if_present(self, name: str, value: Any) -> Any:
        """For features SFNC makes optional (auto modes, gamma, black level)."""
        node = self._node(name, required=False)
        if node is None:
            return None
        entries = _symbolics(node)
        if isinstance(value, str) and entries is not None and value not in entries:
            return None  # the camera has the node but not this mode (e.g. no "Once")
        return self._write(name, value)

    # -- protocol --------------------------------------------------------------------------

    def configure(self, **_: Any) -> dict[str, Any]:
        """Open the camera, lock every setting, verify each, start the acquisition.

        Returns
        -------
        dict
            The locked values, recorded in every shot.
        """
        self._open()
        try:
            return self._lock()
        except BaseException:
            self.close()
            raise

    def _open(self) -> None:
        try:
            harvester = self._factory()
        except ImportError:  # pragma: no cover - harvesters is a dependency
            raise self._fail(
                "the genicam driver needs harvesters: pip install harvesters"
            ) from None
        self._harvester = harvester
        try:
            harvester.add_file(self.cti)
            harvester.update()
            found = list(harvester.device_info_list)
        except _GENICAM_ERRORS as exc:
            self.close()
            raise self._fail(
                f"GenTL producer {self.cti}: cannot be loaded: {_short(exc)}"
            ) from None
        serials = [str(getattr(d, "serial_number", "?")) for d in found]
        if not found:
            self.close()
            raise self._fail(
                f"the GenTL producer {self.cti} finds no camera (check the cable, the power, "
                "and for GigE Vision the network interface's address)"
            )
        if self.serial_number:
            if self.serial_number not in serials:
                self.close()
                raise self._fail(
                    f"setting serial_number: expected {self.serial_number!r}, found cameras "
                    f"with serial numbers {', '.join(serials)}"
                )
            key: Any = {"serial_number": self.serial_number}
            info = found[serials.index(self.serial_number)]
        else:
            if self.device_index >= len(found):
                self.close()
                raise self._fail(
                    f"setting device_index: expected one of 0..{len(found) - 1}, found "
                    f"{self.device_index} (serial numbers: {', '.join(serials)})"
                )
            key = self.device_index
            info = found[self.device_index]
        model = " ".join(str(getattr(info, k, "") or "") for k in ("vendor", "model")).strip()
        self.name = f"{model or 'camera'}, serial {getattr(info, 'serial_number', '?')}"
        try:
            self._ia = harvester.create(key)
        except (*_GENICAM_ERRORS, ValueError) as exc:
            self.close()
            raise self._fail(
                f"cannot be opened: {_short(exc)} (is another program using it?)"
            ) from None
        self._nodes = self._ia.remote_device.node_map

    def _lock(self) -> dict[str, Any]:
        kind, _, _ = pixel_format_layout(self.pixel_format)
        # Auto modes first, or they would overwrite the values written after them.
        self._write_if_present("ExposureAuto", "Off")
        self._write_if_present("GainAuto", "Off")
        self._write_if_present("BalanceWhiteAuto", "Off")
        self._write("Width", self.width)
        self._write("Height", self.height)
        self._write("PixelFormat", self.pixel_format)
        exposure = self._write("ExposureTime", self.exposure_time_us, tolerance=0.01)
        gain = self._write("Gain", self.gain_db, tolerance=0.01, why="the gain must be locked")
        black = self._write_if_present("BlackLevel", 0.0)
        gamma = self._lock_gamma(kind)
        self._write_if_present("AcquisitionMode", "Continuous")
        self._write_if_present("TriggerSelector", "FrameStart")
        why = "frames are taken on a software trigger once the rig has settled"
        self._write("TriggerMode", "On", why=why)
        self._write("TriggerSource", "Software", why=why)
        self._node("TriggerSoftware", why=why)
        self._call("start acquisition", self._ia.start)
        ratios = self._lock_white_balance(kind)
        self.settings = {
            "driver": "genicam",
            "camera": self.name,
            "pixel_format": self.pixel_format,
            "width": self.width,
            "height": self.height,
            "exposure_time_us": float(exposure),
            "gain_db": float(gain),
            "white_balance_ratios": ratios,
            "black_level": None if black is None else float(black),
            "gamma": gamma,
            "trigger": "software",
            "auto_exposure": False,
            "auto_gain": False,
            "auto_white_balance": False,
        }
        return dict(self.settings)

    def _lock_gamma(self, kind: str) -> float | None:
        """Gamma off where the camera has it: the value in force (1.0: linear), None for
        a camera without the feature (raw data is linear)."""
        enable = self._node("GammaEnable", required=False)
        gamma = self._node("Gamma", required=False)
        if enable is None and gamma is None:
            return None
        try:
            if enable is not None:
                self._write("GammaEnable", False)
            else:
                self._write("Gamma", 1.0, tolerance=1e-3)
        except RigError:
            if kind != "rgb":
                raise  # mono and Bayer data must stay linear
        value = float(self._read("Gamma")) if gamma is not None else None
        if enable is not None:
            self._gamma_encoded = bool(self._read("GammaEnable")) and value != 1.0
        else:
            self._gamma_encoded = value != 1.0
        return value if self._gamma_encoded else 1.0

    def _lock_white_balance(self, kind: str) -> list[float] | None:
        """Lock BalanceRatio per channel: as given, or as BalanceWhiteAuto found once."""
        if kind == "mono":
            return None
        asked = self.white_balance_ratios
        why = "white_balance_ratios is set in the rig file"
        if asked is None and self._node("BalanceRatio", required=False) is None:
            return None  # a camera without white balance: its raw colours are recorded
        self._node("BalanceRatioSelector", why=why)
        self._node("BalanceRatio", why=why)
        if asked is None:
            if self._write_if_present("BalanceWhiteAuto", "Once") is not None:
                for _ in range(self.awb_frames):
                    self._frame()  # auto white balance measures on real frames
                self._write("BalanceWhiteAuto", "Off")
            asked = []
            for channel in _CHANNELS:
                self._write("BalanceRatioSelector", channel)
                asked.append(float(self._read("BalanceRatio")))
        found = []
        for channel, ratio in zip(_CHANNELS, asked, strict=True):
            self._write("BalanceRatioSelector", channel)
            found.append(float(self._write("BalanceRatio", float(ratio), tolerance=0.01)))
        return found

    def capture(self, *, exposure_stops: float = 0.0) -> tuple[np.ndarray, dict[str, Any]]:
        """One photo with the locked settings, ``exposure_stops`` from the locked exposure.

        Returns
        -------
        image : (h, w, 3) uint16 linear (or uint8 sRGB for gamma-encoded RGB8)
        metadata : dict
            The locked settings, ``encoding``, ``white_level``, ``exposure_s`` (used) and
            ``exposure_stops`` (used: the camera clamps to its ExposureTime range).
        """
        if self._ia is None:
            raise self._fail("capture before configure()")
        locked = self.settings["exposure_time_us"]
        used = locked
        if exposure_stops != 0.0:
            node = self._node("ExposureTime")
            target = locked * 2.0**exposure_stops
            try:
                target = min(max(target, float(node.min)), float(node.max))
            except _GENICAM_ERRORS as exc:
                raise self._fail(
                    f"node ExposureTime: no range to bracket in: {_short(exc)}"
                ) from None
            used = float(self._write("ExposureTime", target, tolerance=0.01))
        try:
            image, encoding, white_level = self._frame()
        except BaseException:
            if used != locked:
                try:
                    self._write("ExposureTime", locked, tolerance=0.01)
                except RigError:
                    pass  # the frame's own error says more (a lost camera refuses both)
            raise
        if used != locked:
            self._write("ExposureTime", locked, tolerance=0.01)
        metadata = dict(self.settings)
        metadata.update(
            encoding=encoding,
            white_level=white_level,
            exposure_s=used * 1e-6,
            exposure_stops=math.log2(used / locked),
        )
        return image, metadata

    def _frame(self) -> tuple[np.ndarray, str, int | None]:
        """Trigger, fetch and convert one frame (stale buffers dropped first)."""
        ia = self._ia
        while (
            stale := self._call("drop a stale frame", ia.try_fetch, timeout=_DRAIN_S)
        ) is not None:
            self._call("requeue a stale frame", stale.queue)
        self._call("node TriggerSoftware: execute", self._node("TriggerSoftware").execute)
        try:
            with ia.fetch(timeout=self.timeout_s) as buffer:
                component = buffer.payload.components[0]
                data = np.array(component.data, copy=True)
                width, height = int(component.width), int(component.height)
                data_format = str(component.data_format)
        except _TIMEOUTS:
            raise self._fail(
                f"no frame within timeout_s = {self.timeout_s:g} s of the software trigger "
                "(disconnected, or a bandwidth or power problem?)"
            ) from None
        except _GENICAM_ERRORS as exc:
            raise self._fail(f"fetching a frame failed (disconnected?): {_short(exc)}") from None
        if (width, height) != (self.width, self.height):
            raise self._fail(f"frame of {width}x{height}, expected {self.width}x{self.height}")
        if data_format != self.pixel_format:
            raise self._fail(f"frame in {data_format}, expected {self.pixel_format}")
        return frame_to_rgb(data, width, height, data_format, gamma_encoded=self._gamma_encoded)

    def _call(self, what: str, function: Callable, *args: Any, **kwargs: Any) -> Any:
        try:
            return function(*args, **kwargs)
        except _GENICAM_ERRORS as exc:
            raise self._fail(f"{what} failed (disconnected?): {_short(exc)}") from None

    def close(self) -> None:
        """Stop, release the camera and the producer; never raises (error paths, and a
        disconnected camera refuses each of these)."""
        ia, harvester = self._ia, self._harvester
        self._ia = self._nodes = self._harvester = None
        for step in (
            getattr(ia, "stop", None),
            getattr(ia, "destroy", None),
            getattr(harvester, "reset", None),
        ):
            if step is None:
                continue
            try:
                step()
            except Exception:  # noqa: BLE001 - best effort on the way out
                pass


def _default_harvester():
    from harvesters.core import Harvester

    return Harvester()


def _short(exc: BaseException) -> str:
    """GenApi's message without its source-file trailer."""
    text = re.sub(r"\s*:\s*\w+Exception thrown\b.*$", "", str(exc), flags=re.S).strip()
    return text or type(exc).__name__


def _number(value: Any) -> float | None:
    try:
        return float(value)
    except (TypeError, ValueError):
        return None


def _has_inc(node) -> bool:
    try:
        has = getattr(node, "has_inc", None)
        return bool(has()) if callable(has) else getattr(node, "inc", None) is not None
    except _GENICAM_ERRORS:
        return False


def _symbolics(node) -> tuple[str, ...] | None:
    try:
        entries = getattr(node, "symbolics", None)
        return tuple(entries) if entries is not None else None
    except _GENICAM_ERRORS:
        return None


def _allowed(node) -> str:
    """`` (the camera allows ...)`` from the node's entries or range, where it has them."""
    entries = _symbolics(node)
    if entries is not None:
        return f" (the camera allows {', '.join(entries)})"
    try:
        low, high = float(node.min), float(node.max)
    except (AttributeError, TypeError, ValueError, *_GENICAM_ERRORS):
        return ""
    return f" (the camera allows [{low:g}, {high:g}])"
