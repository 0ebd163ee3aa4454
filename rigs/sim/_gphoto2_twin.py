"""A simulated tethered camera that speaks the ``gphoto2`` binding's own API.

:class:`GPhoto2Twin` stands in for the ``gphoto2`` module: ``Camera`` (``init``,
``get_config``, ``set_config``, ``capture``, ``file_get``, ``file_delete``, ``exit``),
configuration widgets, ``PortInfoList``, ``GPhoto2Error`` with libgphoto2's error codes,
and the constants the driver uses, so :class:`rigs._gphoto2.GPhoto2Camera` runs its real
code against it. Its photos come from a scene callable (a fixed linear image, or the
simulated world seen from wherever the rig's axes are), exposed by the shutter, aperture
and ISO in force, and are written as the camera would deliver them: a DNG (a Bayer RAW
file libraw decodes, with black and white levels, as-shot white balance and a colour
matrix) or a JPEG. Faults a real session meets can be injected: a camera that drops off
the bus at a given capture, a setting the camera silently ignores, a port held by
another program.
"""

from __future__ import annotations

import io
import math
from collections.abc import Callable, Iterable

import cv2
import numpy as np

from .._color import linear_to_srgb

__all__ = ["GPhoto2Twin", "encode_dng", "world_scene"]

# libgphoto2's own values (gphoto2-result.h, gphoto2-port-result.h).
_ERRORS = {
    "GP_ERROR": (-1, "Unspecified error"),
    "GP_ERROR_BAD_PARAMETERS": (-2, "Bad parameters"),
    "GP_ERROR_IO": (-7, "I/O problem"),
    "GP_ERROR_TIMEOUT": (-10, "Timeout reading from or writing to the port"),
    "GP_ERROR_IO_USB_FIND": (-52, "Could not find the requested device on the USB port"),
    "GP_ERROR_IO_USB_CLAIM": (-53, "Could not claim the USB device"),
    "GP_ERROR_UNKNOWN_PORT": (-5, "Unknown port"),
    "GP_ERROR_MODEL_NOT_FOUND": (-105, "Unknown model"),
    "GP_ERROR_CAMERA_BUSY": (-110, "I/O in progress"),
    "GP_ERROR_FILE_NOT_FOUND": (-108, "File not found"),
}
_MESSAGES = {code: text for code, text in _ERRORS.values()}

_SHUTTERS = (
    "bulb 30 25 20 15 13 10 8 6 5 4 3.2 2.5 2 1.6 1.3 1 0.8 0.6 0.5 0.4 0.3 1/4 1/5 1/6 1/8 "
    "1/10 1/13 1/15 1/20 1/25 1/30 1/40 1/50 1/60 1/80 1/100 1/125 1/160 1/200 1/250 1/320 "
    "1/400 1/500 1/640 1/800 1/1000 1/1250 1/1600 1/2000 1/2500 1/3200 1/4000 1/8000"
).split()
_APERTURES = "2.8 3.2 3.5 4 4.5 5 5.6 6.3 7.1 8 9 10 11 13 14 16 18 20 22".split()
_ISOS = "Auto 100 125 160 200 250 320 400 500 640 800 1000 1250 1600 3200 6400".split()

# Per brand: model, and per widget (section, present value, choices).
PROFILES: dict[str, dict] = {
    "canon": {
        "model": "Canon EOS 5D Mark IV",
        "folder": "/store_00020001/DCIM/100CANON",
        "widgets": {
            "shutterspeed": ("capturesettings", "1/60", _SHUTTERS),
            "aperture": ("capturesettings", "5.6", _APERTURES),
            "iso": ("imgsettings", "Auto", _ISOS),
            "whitebalance": (
                "imgsettings",
                "Auto",
                ("Auto", "AWB White", "Daylight", "Shadow", "Cloudy", "Tungsten", "Flash"),
            ),
            "focusmode": ("capturesettings", "One Shot", ("One Shot", "AI Servo", "Manual")),
            "imageformat": (
                "imgsettings",
                "RAW",
                ("Large Fine JPEG", "Large Normal JPEG", "RAW", "RAW + Large Fine JPEG"),
            ),
        },
    },
    "nikon": {
        "model": "Nikon DSC Z6",
        "folder": "/store_00010001/DCIM/100NZ6__",
        "widgets": {
            "shutterspeed2": ("capturesettings", "1/60", _SHUTTERS),
            "f-number": ("capturesettings", "f/5.6", tuple(f"f/{a}" for a in _APERTURES)),
            "iso": ("imgsettings", "Auto", _ISOS),
            "whitebalance": (
                "imgsettings",
                "Automatic",
                ("Automatic", "Daylight", "Fluorescent", "Tungsten", "Cloudy", "Shade"),
            ),
            "focusmode2": ("capturesettings", "AF-S", ("AF-S", "AF-C", "MF (fixed)")),
            "imagequality": (
                "capturesettings",
                "NEF (Raw)",
                ("JPEG Basic", "JPEG Normal", "JPEG Fine", "NEF (Raw)"),
            ),
        },
    },
}


class GPhoto2Error(Exception):
    """As ``gphoto2.GPhoto2Error``: ``code`` is libgphoto2's error code."""

    def __init__(self, code: int):
        self.code = code
        self.string = _MESSAGES.get(code, "Unspecified error")
        super().__init__(f"[{code}] {self.string}")


class TwinWidget:
    """A configuration widget: a window or section holding children, or a radio menu."""

    def __init__(self, name, kind, value=None, choices=(), children=(), readonly=False):
        self._name = name
        self._kind = kind
        self._value = value
        self._choices = list(choices)
        self._children = list(children)
        self._readonly = readonly

    def get_name(self):
        return self._name

    def get_type(self):
        return self._kind

    def get_value(self):
        return self._value

    def set_value(self, value):
        # libgphoto2 does not check a radio value against its choices; the camera may.
        self._value = value

    def get_readonly(self):
        return int(self._readonly)

    def count_choices(self):
        return len(self._choices)

    def get_choice(self, index):
        if not 0 <= index < len(self._choices):
            raise GPhoto2Error(_ERRORS["GP_ERROR_BAD_PARAMETERS"][0])
        return self._choices[index]

    def get_choices(self):
        return iter(self._choices)

    def get_children(self):
        return iter(self._children)

    def count_children(self):
        return len(self._children)

    def get_child_by_name(self, name):
        for child in self._children:
            if child._name == name:
                return child
            try:
                return child.get_child_by_name(name)
            except GPhoto2Error:
                continue
        raise GPhoto2Error(_ERRORS["GP_ERROR_BAD_PARAMETERS"][0])

    def leaves(self):
        for child in self._children:
            yield from ([child] if not child._children else child.leaves())


class _CameraList:
    def __init__(self, items):
        self._items = list(items)

    def count(self):
        return len(self._items)

    def get_name(self, index):
        return self._items[index][0]

    def get_value(self, index):
        return self._items[index][1]


class _PortInfo:
    def __init__(self, path):
        self._path = path

    def get_path(self):
        return self._path


class _FilePath:
    def __init__(self, folder, name):
        self.folder = folder
        self.name = name


class _File:
    def __init__(self, data: bytes):
        self._data = data

    def get_data_and_size(self):
        return memoryview(self._data)


class GPhoto2Twin:
    """A fake ``gphoto2`` module with one simulated camera on it.

    Parameters
    ----------
    scene : callable() -> (h, w, 3) float64
        Linear scene radiance (linear sRGB), scaled so that 1.0 decodes to the white level
        at the reference exposure.
    brand : str
        ``"canon"`` or ``"nikon"``: widget names, value spellings and model (``PROFILES``).
    port : str
    reference : (shutter_s, iso, f_number)
        The exposure at which ``scene`` is given; others scale it by time, ISO and the
        inverse square of the f-number.
    neutral : (3,) float
        The sensor's response to white (DNG AsShotNeutral): RAW files carry it and the
        decode divides it out.
    fail_capture_at : iterable of int
        Capture numbers (1-based, counted over the twin's life) at which the camera drops
        off the bus: that capture and every call after it fail with ``GP_ERROR_IO`` until
        :meth:`reconnect`.
    ignore : iterable of str
        Widget names whose new values the camera silently keeps its old value for.
    claimed : bool
        Another program holds the camera: ``init`` fails with ``GP_ERROR_IO_USB_CLAIM``.
    missing : iterable of str
        Widget names of the profile this camera does not offer.
    values : dict, optional
        Widget values to start from instead of the profile's.
    """

    def __init__(
        self,
        scene: Callable[[], np.ndarray],
        *,
        brand: str = "canon",
        port: str = "usb:001,004",
        reference: tuple[float, float, float] = (1 / 60, 100.0, 8.0),
        neutral: tuple[float, float, float] = (0.5, 1.0, 0.7),
        fail_capture_at: Iterable[int] = (),
        ignore: Iterable[str] = (),
        claimed: bool = False,
        missing: Iterable[str] = (),
        values: dict[str, str] | None = None,
    ):
        for name, (code, _) in _ERRORS.items():
            setattr(self, name, code)
        self.GP_OK = 0
        self.GP_CAPTURE_IMAGE = 0
        self.GP_FILE_TYPE_NORMAL = 1
        self.GP_WIDGET_WINDOW, self.GP_WIDGET_SECTION, self.GP_WIDGET_RADIO = 0, 1, 5
        self.GPhoto2Error = GPhoto2Error
        profile = PROFILES[brand]
        widgets = {n: w for n, w in profile["widgets"].items() if n not in set(missing)}
        self.profile = {**profile, "widgets": widgets}
        self.scene = scene
        self.port = port
        self.reference = reference
        self.neutral = neutral
        self.fail_capture_at = set(fail_capture_at)
        self.ignore = set(ignore)
        self.claimed = claimed
        self.values = {name: w[1] for name, w in self.profile["widgets"].items()}
        self.values.update(values or {})
        self.connected = True
        self.card: dict[tuple[str, str], bytes] = {}
        self.captures = 0
        self.files_made = 0
        self.open_cameras = 0
        self.Camera = type("Camera", (_TwinCamera,), {"_twin": self})
        self.PortInfoList = type("PortInfoList", (_PortInfoList,), {"_twin": self})

    def reconnect(self) -> None:
        """The operator plugged the camera back in."""
        self.connected = True

    def config_tree(self) -> TwinWidget:
        """The camera's configuration as ``get_config`` returns it: a fresh copy."""
        sections: dict[str, list] = {}
        for name, (section, _, choices) in self.profile["widgets"].items():
            widget = TwinWidget(name, self.GP_WIDGET_RADIO, self.values[name], choices)
            sections.setdefault(section, []).append(widget)
        children = [TwinWidget(s, self.GP_WIDGET_SECTION, children=w) for s, w in sections.items()]
        return TwinWidget("main", self.GP_WIDGET_WINDOW, children=children)

    def _value(self, *names: str, default: str = "") -> str:
        return next((self.values[n] for n in names if n in self.values), default)

    def exposure_factor(self) -> float:
        """Sensor exposure relative to the reference (time x ISO / f-number squared)."""
        from .._gphoto2 import parse_aperture, parse_shutter

        shutter = parse_shutter(self._value("shutterspeed", "shutterspeed2"))
        f_number = parse_aperture(self._value("aperture", "f-number"))
        iso_text = self._value("iso", default="Auto")
        iso = float(iso_text) if iso_text.isdigit() else self.reference[1]
        t0, iso0, n0 = self.reference
        return (shutter or t0) / t0 * iso / iso0 * (n0 / (f_number or n0)) ** 2

    def photograph(self) -> tuple[str, bytes]:
        """(file name, file bytes) of one photo at the settings in force."""
        linear = np.asarray(self.scene(), dtype=np.float64) * self.exposure_factor()
        fmt = self._value("imageformat", "imagequality", default="RAW")
        self.files_made += 1
        if "RAW" in fmt.upper():
            return f"IMG_{self.files_made:04d}.DNG", encode_dng(linear, neutral=self.neutral)
        srgb = np.rint(linear_to_srgb(linear) * 255.0).astype(np.uint8)
        ok, data = cv2.imencode(".jpg", np.ascontiguousarray(srgb[:, :, ::-1]), [95, 95])
        return f"IMG_{self.files_made:04d}.JPG", data.tobytes()


class _PortInfoList:
    _twin: GPhoto2Twin

    def __init__(self):
        self._paths: list[str] = []

    def load(self):
        self._paths = ["ptpip:", "usb:", self._twin.port]

    def lookup_path(self, path):
        if path not in self._paths:
            raise GPhoto2Error(self._twin.GP_ERROR_UNKNOWN_PORT)
        return self._paths.index(path)

    def __getitem__(self, index):
        return _PortInfo(self._paths[index])


class _TwinCamera:
    """As ``gphoto2.Camera``; ``_twin`` is set per twin."""

    _twin: GPhoto2Twin

    def __init__(self):
        self._port: str | None = None
        self._open = False

    @classmethod
    def autodetect(cls):
        twin = cls._twin
        return _CameraList([(twin.profile["model"], twin.port)] if twin.connected else [])

    def set_port_info(self, info):
        self._port = info.get_path()

    def _check(self):
        twin = self._twin
        if not self._open:
            raise GPhoto2Error(twin.GP_ERROR_BAD_PARAMETERS)
        if not twin.connected:
            raise GPhoto2Error(twin.GP_ERROR_IO)

    def init(self):
        twin = self._twin
        if not twin.connected or self._port not in (None, twin.port):
            raise GPhoto2Error(twin.GP_ERROR_MODEL_NOT_FOUND)
        if twin.claimed:
            raise GPhoto2Error(twin.GP_ERROR_IO_USB_CLAIM)
        self._open = True
        twin.open_cameras += 1

    def get_abilities(self):
        self._check()
        return type("CameraAbilities", (), {"model": self._twin.profile["model"]})()

    def get_port_info(self):
        self._check()
        return _PortInfo(self._twin.port)

    def get_config(self):
        self._check()
        return self._twin.config_tree()

    def set_config(self, tree):
        self._check()
        twin = self._twin
        for widget in tree.leaves():
            name, value = widget.get_name(), widget.get_value()
            if name not in twin.values or value == twin.values[name] or name in twin.ignore:
                continue
            if value not in twin.profile["widgets"][name][2]:
                raise GPhoto2Error(twin.GP_ERROR_BAD_PARAMETERS)
            twin.values[name] = value

    def capture(self, kind):
        self._check()
        twin = self._twin
        twin.captures += 1
        if twin.captures in twin.fail_capture_at:
            twin.connected = False
            raise GPhoto2Error(twin.GP_ERROR_IO)
        name, data = twin.photograph()
        folder = twin.profile["folder"]
        twin.card[(folder, name)] = data
        return _FilePath(folder, name)

    def file_get(self, folder, name, kind):
        self._check()
        if (folder, name) not in self._twin.card:
            raise GPhoto2Error(self._twin.GP_ERROR_FILE_NOT_FOUND)
        return _File(self._twin.card[(folder, name)])

    def file_delete(self, folder, name):
        self._check()
        if self._twin.card.pop((folder, name), None) is None:
            raise GPhoto2Error(self._twin.GP_ERROR_FILE_NOT_FOUND)

    def exit(self):
        if self._open:
            self._open = False
            self._twin.open_cameras -= 1
        if not self._twin.connected:
            raise GPhoto2Error(self._twin.GP_ERROR_IO)


def _rationals(values: Iterable[float], denominator: int = 1_000_000) -> list[int]:
    out: list[int] = []
    for value in values:
        out += [int(round(value * denominator)), denominator]
    return out


# XYZ (D65) to linear sRGB: as a DNG ColorMatrix1, camera RGB is then linear sRGB.
_XYZ_TO_SRGB = np.array(
    [
        [3.2404542, -1.5371385, -0.4985314],
        [-0.9692660, 1.8760108, 0.0415560],
        [0.0556434, -0.2040259, 1.0572252],
    ]
)


def encode_dng(
    linear: np.ndarray,
    *,
    neutral: tuple[float, float, float] = (0.5, 1.0, 0.7),
    black: int = 256,
    white: int = 16383,
) -> bytes:
    """A minimal Bayer (RGGB) DNG of a linear image, as a camera with 14-bit data writes.

    Parameters
    ----------
    linear : (h, w, 3) float64
        Linear sRGB; 1.0 in a channel reaches ``white`` once multiplied by ``neutral``.
        h and w even.
    neutral : (3,) float
        The sensor's response to white (AsShotNeutral); a decoder's white balance divides
        it out again.
    black, white : int
        BlackLevel and WhiteLevel, in sensor units.

    Returns
    -------
    bytes
        A TIFF with the DNG tags libraw needs: DNGVersion, the CFA pattern, BlackLevel,
        WhiteLevel, ColorMatrix1 (D65), AsShotNeutral.
    """
    import tifffile

    h, w, _ = linear.shape
    sensor = np.clip(linear * np.asarray(neutral), 0.0, 1.0)
    mosaic = np.empty((h, w))
    mosaic[0::2, 0::2] = sensor[0::2, 0::2, 0]
    mosaic[0::2, 1::2] = sensor[0::2, 1::2, 1]
    mosaic[1::2, 0::2] = sensor[1::2, 0::2, 1]
    mosaic[1::2, 1::2] = sensor[1::2, 1::2, 2]
    counts = np.rint(black + mosaic * (white - black)).astype(np.uint16)
    tags = [
        (271, "s", 0, "SLF", True),  # Make
        (272, "s", 0, "gphoto2 twin", True),  # Model
        (33421, "H", 2, (2, 2), True),  # CFARepeatPatternDim
        (33422, "B", 4, (0, 1, 1, 2), True),  # CFAPattern: R G / G B
        (50706, "B", 4, (1, 4, 0, 0), True),  # DNGVersion
        (50707, "B", 4, (1, 1, 0, 0), True),  # DNGBackwardVersion
        (50708, "s", 0, "SLF gphoto2 twin", True),  # UniqueCameraModel
        (50710, "B", 3, (0, 1, 2), True),  # CFAPlaneColor
        (50711, "H", 1, 1, True),  # CFALayout: rectangular
        (50714, "H", 1, black, True),  # BlackLevel
        (50717, "H", 1, white, True),  # WhiteLevel
        (50721, 10, 9, _rationals(_XYZ_TO_SRGB.ravel()), True),  # ColorMatrix1, SRATIONAL
        (50728, 5, 3, _rationals(neutral), True),  # AsShotNeutral, RATIONAL
        (50778, "H", 1, 21, True),  # CalibrationIlluminant1: D65
    ]
    buffer = io.BytesIO()
    tifffile.imwrite(buffer, counts, photometric=32803, subfiletype=0, extratags=tags)
    return buffer.getvalue()


def world_scene(devices, rig) -> Callable[[], np.ndarray]:
    """The simulated world seen from wherever the rig's axes are, as a twin's scene.

    Parameters
    ----------
    devices : rigs.RigDevices
        An opened simulated rig (its ``ground_truth`` and axes).
    rig : rigs.RigConfig

    Returns
    -------
    callable() -> (h, w, 3) float64
        Linear radiance times the rig file's ``camera.exposure``, noise-free, so that a
        retaken shot is identical.
    """
    from ._camera import SimCamera

    truth = devices.ground_truth
    camera = SimCamera(
        truth.world,
        devices.intrinsics,
        samples_per_pixel=rig.sim.samples_per_pixel,
        noise_sigma=0.0,
        exposure=rig.camera.exposure,
        seed=rig.sim.seed,
    )
    names = rig.axis_names()

    def scene() -> np.ndarray:
        readings = [math.degrees(devices.axes[n].position()) for n in names]
        render = camera.render_linear(truth.world_from_cam(*readings))
        return render.radiance * rig.camera.exposure

    return scene
