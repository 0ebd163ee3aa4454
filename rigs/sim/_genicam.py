"""A simulated GenICam camera that speaks harvesters' API, for the genicam driver's tests.

No GenTL producer installable here has the features the driver locks: the one the
``genicam`` wheel ships (``viky.cti``) has Width, Height and PixelFormat (RGBa8, Mono8)
but no ExposureTime, Gain, white balance or trigger. So this twin plays the part of
harvesters' ``Harvester`` and ``ImageAcquirer`` one level up: a node map with SFNC
names whose nodes validate like GenApi's (ranges, enumeration entries, locked while
streaming, raising genicam's own exception classes), a software trigger, and buffers
whose payload component holds a 12-bit Bayer (or mono) mosaic of the simulated world's
linear radiance times the exposure time and gain, clipped at the white level.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any

import numpy as np
from genicam import genapi, gentl

from .._config import GENICAM_PIXEL_FORMATS
from ._camera import SimCamera

__all__ = ["GenICamTwin", "TwinHarvester", "TwinNode", "world_scene"]

_LOCKED_WHILE_STREAMING = ("Width", "Height", "PixelFormat")  # TLParamsLocked in GenTL
_COLOUR = {"R": 0, "G": 1, "B": 2}
_OTHER_ROW = {"RG": "GB", "BG": "GR", "GR": "BG", "GB": "RG"}


class TwinNode:
    """One feature, with GenApi's node interface: ``value``, ``min``/``max``/``inc``,
    ``symbolics`` (enumerations), ``execute()`` (commands)."""

    def __init__(
        self,
        name: str,
        value: Any = None,
        *,
        low: float | None = None,
        high: float | None = None,
        inc: float | None = None,
        entries: tuple[str, ...] | None = None,
        command: Callable[[], None] | None = None,
        store: Callable[[Any], Any] | None = None,
        writable: Callable[[], bool] | None = None,
    ):
        self.name = name
        self._value = value
        self._low, self._high, self._inc = low, high, inc
        self._entries = entries
        self._command = command
        self._store = store
        self._writable = writable
        self.on_write: Callable[[Any], None] | None = None

    @property
    def value(self) -> Any:
        if self._command is not None:
            raise AttributeError(f"{self.name} is a command")
        return self._value

    @value.setter
    def value(self, value: Any) -> None:
        if self._writable is not None and not self._writable():
            raise genapi.AccessException(
                f"Node is not writable. : AccessException thrown in node '{self.name}'"
            )
        if self._entries is not None:
            if value not in self._entries:
                raise genapi.InvalidArgumentException(
                    f"Feature '{self.name}' : cannot convert value '{value}', the value is "
                    f"invalid. : InvalidArgumentException thrown in node '{self.name}'"
                )
        elif self._low is not None:
            if value < self._low:
                raise genapi.OutOfRangeException(
                    f"Value = {value} must be equal or greater than Min = {self._low}. : "
                    f"OutOfRangeException thrown in node '{self.name}'"
                )
            if value > self._high:
                raise genapi.OutOfRangeException(
                    f"Value = {value} must be equal or smaller than Max = {self._high}. : "
                    f"OutOfRangeException thrown in node '{self.name}'"
                )
        self._value = self._store(value) if self._store is not None else value
        if self.on_write is not None:
            self.on_write(self._value)

    def set_quietly(self, value: Any) -> None:
        """The camera's own change (an auto mode), not a client's write."""
        self._value = value

    @property
    def min(self) -> float:
        return self._low

    @property
    def max(self) -> float:
        return self._high

    @property
    def inc(self) -> float | None:
        return self._inc

    def has_inc(self) -> bool:
        return self._inc is not None

    @property
    def symbolics(self) -> tuple[str, ...]:
        if self._entries is None:
            raise AttributeError(f"{self.name} is not an enumeration")
        return self._entries

    def execute(self) -> None:
        self._command()


@dataclass
class _Component:
    data: np.ndarray
    width: int
    height: int
    data_format: str


class _Buffer:
    def __init__(self, component: _Component):
        self.payload = SimpleNamespace(components=[component])
        self.queued = False

    def queue(self) -> None:
        self.queued = True

    def __enter__(self) -> _Buffer:
        return self

    def __exit__(self, *exc) -> None:
        self.queue()


class GenICamTwin:
    """The camera: a node map and a sensor that photographs ``scene()``.

    Parameters
    ----------
    scene : callable
        ``scene() -> (h, w, 3) float64`` linear radiance seen now (called at the trigger,
        i.e. where the rig is when the shot is taken).
    width, height : int
        Sensor size, px (the node's maximum).
    serial_number, vendor, model : str
    radiance_us_at_white : float
        Radiance times exposure time (us) that reaches the white level at 0 dB gain and
        a balance ratio of 1.
    exposure_range_us : (float, float)
    line_time_us : float
        ExposureTime is rounded to a multiple of it, as sensors do.
    gain_range_db : (float, float)
    read_noise_dn : float
        Gaussian read noise in DN of the 12-bit scale (0: the exact mosaic).
    pixel_formats : tuple of str
        PixelFormat entries.
    white_balance : bool
        Has BalanceWhiteAuto, BalanceRatioSelector and BalanceRatio.
    disconnect_at_fetch : int or None
        The n-th fetch (from 0) raises ``fault`` and the camera is gone from then on.
    fault : exception
        A genicam exception (a lost camera times out in harvesters' fetch).
    quirks : dict
        ``{node name: store(value) -> stored}``: a camera that keeps another value than
        the one written (read back differs).
    seed : int
    """

    def __init__(
        self,
        scene: Callable[[], np.ndarray],
        *,
        width: int,
        height: int,
        serial_number: str = "SIM0001",
        vendor: str = "SLF Simulated",
        model: str = "GX-12",
        radiance_us_at_white: float = 10000.0,
        exposure_range_us: tuple[float, float] = (20.0, 1_000_000.0),
        line_time_us: float = 0.5,
        gain_range_db: tuple[float, float] = (0.0, 24.0),
        read_noise_dn: float = 0.0,
        pixel_formats: tuple[str, ...] = GENICAM_PIXEL_FORMATS,
        white_balance: bool = True,
        disconnect_at_fetch: int | None = None,
        fault: BaseException | None = None,
        quirks: dict[str, Callable[[Any], Any]] | None = None,
        seed: int = 0,
    ):
        self.scene = scene
        self.serial_number, self.vendor, self.model = serial_number, vendor, model
        self.radiance_us_at_white = radiance_us_at_white
        self.read_noise_dn = read_noise_dn
        self.disconnect_at_fetch = disconnect_at_fetch
        self.fault = fault if fault is not None else gentl.TimeoutException()
        self.seed = seed
        self.streaming = False
        self.connected = True
        self.queue: list[_Buffer] = []
        self.fetches = 0
        self.frames_rendered = 0
        self.exposures_used_us: list[float] = []
        self._awb_frames_left = 0
        quirks = quirks or {}

        def writable_when_idle() -> bool:
            return not self.streaming

        def node(name, value, **kwargs):
            if name in _LOCKED_WHILE_STREAMING:
                kwargs["writable"] = writable_when_idle
            store = quirks.get(name, kwargs.pop("store", None))
            return TwinNode(name, value, store=store, **kwargs)

        line = line_time_us
        auto = ("Off", "Once", "Continuous")
        nodes = {
            "DeviceSerialNumber": TwinNode("DeviceSerialNumber", serial_number),
            "Width": node("Width", width, low=16, high=width, inc=1),
            "Height": node("Height", height, low=16, high=height, inc=1),
            "PixelFormat": node("PixelFormat", pixel_formats[0], entries=pixel_formats),
            "ExposureAuto": node("ExposureAuto", "Continuous", entries=auto),
            "ExposureTime": node(
                "ExposureTime",
                5000.0,
                low=exposure_range_us[0],
                high=exposure_range_us[1],
                store=lambda v: round(v / line) * line,
            ),
            "GainAuto": node("GainAuto", "Continuous", entries=auto),
            "Gain": node("Gain", 6.0, low=gain_range_db[0], high=gain_range_db[1]),
            "BlackLevel": node("BlackLevel", 4.0, low=0.0, high=64.0),
            "AcquisitionMode": node(
                "AcquisitionMode", "Continuous", entries=("SingleFrame", "Continuous")
            ),
            "TriggerSelector": node("TriggerSelector", "FrameStart", entries=("FrameStart",)),
            "TriggerMode": node("TriggerMode", "Off", entries=("Off", "On")),
            "TriggerSource": node("TriggerSource", "Line0", entries=("Line0", "Software")),
            "TriggerSoftware": TwinNode("TriggerSoftware", command=self._trigger),
        }
        if white_balance:
            self._ratios = {"Red": 1.6, "Green": 1.0, "Blue": 1.9}  # power-on defaults
            nodes["BalanceWhiteAuto"] = node("BalanceWhiteAuto", "Continuous", entries=auto)
            nodes["BalanceRatioSelector"] = node(
                "BalanceRatioSelector", "Red", entries=("Red", "Green", "Blue")
            )
            nodes["BalanceRatio"] = node("BalanceRatio", 1.6, low=0.0, high=8.0)
            nodes["BalanceRatioSelector"].on_write = lambda ch: nodes["BalanceRatio"].set_quietly(
                self._ratios[ch]
            )
            nodes["BalanceRatio"].on_write = self._store_ratio
            nodes["BalanceWhiteAuto"].on_write = self._start_awb
        self.nodes = nodes
        self.node_map = SimpleNamespace(**nodes)

    # -- GenICam behaviour -----------------------------------------------------------------

    def _store_ratio(self, value: float) -> None:
        self._ratios[self.nodes["BalanceRatioSelector"].value] = value

    def _start_awb(self, mode: str) -> None:
        self._awb_frames_left = 3 if mode == "Once" else 0

    def _value(self, name: str) -> Any:
        return self.nodes[name].value

    def _trigger(self) -> None:
        if not self.connected:
            raise gentl.IoException("device not reachable")
        if (
            self.streaming
            and self._value("TriggerMode") == "On"
            and self._value("TriggerSource") == "Software"
        ):
            self.queue.append(_Buffer(self.render()))

    def render(self) -> _Component:
        """A frame of the scene as the sensor's current settings record it."""
        from rigs._genicam import pixel_format_layout  # the same table the driver reads

        radiance = np.asarray(self.scene(), dtype=np.float64)
        fmt = self._value("PixelFormat")
        kind, pattern, bits = pixel_format_layout(fmt)
        exposure_us = float(self._value("ExposureTime"))
        self.exposures_used_us.append(exposure_us)
        full = (1 << bits) - 1
        scale = full * exposure_us * 10 ** (self._value("Gain") / 20) / self.radiance_us_at_white
        if "BalanceRatio" in self.nodes:
            self._auto_white_balance(radiance)
            radiance = radiance * np.array([self._ratios[c] for c in ("Red", "Green", "Blue")])
        signal = radiance * scale
        h, w = signal.shape[:2]
        if kind == "bayer":
            plane = np.empty((h, w))
            for dy, row in enumerate((pattern, _OTHER_ROW[pattern])):
                for dx, colour in enumerate(row):
                    plane[dy::2, dx::2] = signal[dy::2, dx::2, _COLOUR[colour]]
        elif kind == "mono":
            plane = signal.mean(axis=2)
        else:
            plane = signal
        if self.read_noise_dn > 0:
            rng = np.random.default_rng([self.seed, self.frames_rendered])
            plane = plane + rng.normal(0.0, self.read_noise_dn * full / 4095, plane.shape)
        self.frames_rendered += 1
        values = np.clip(np.rint(plane), 0, full).astype(np.uint8 if bits == 8 else np.uint16)
        return _Component(values.reshape(-1), w, h, fmt)

    def _auto_white_balance(self, radiance: np.ndarray) -> None:
        """Grey world, as a camera's BalanceWhiteAuto Once does; then back to Off."""
        if self._value("BalanceWhiteAuto") == "Off" or self._awb_frames_left <= 0:
            return
        mean = radiance.reshape(-1, 3).mean(axis=0)
        self._ratios.update(Red=mean[1] / mean[0], Green=1.0, Blue=mean[1] / mean[2])
        self._awb_frames_left -= 1
        if self._awb_frames_left == 0 and self._value("BalanceWhiteAuto") == "Once":
            self.nodes["BalanceWhiteAuto"].set_quietly("Off")

    # -- harvesters' ImageAcquirer ---------------------------------------------------------

    def start(self) -> None:
        self._alive()
        self.streaming = True

    def stop(self) -> None:
        self._alive()
        self.streaming = False
        self.queue.clear()

    def try_fetch(self, *, timeout: float) -> _Buffer | None:
        self._alive()
        return self.queue.pop(0) if self.queue else None

    def fetch(self, *, timeout: float = 0.0) -> _Buffer:
        index = self.fetches
        self.fetches += 1
        if self.disconnect_at_fetch is not None and index >= self.disconnect_at_fetch:
            self.connected = False
            raise self.fault
        if not self.streaming:
            raise gentl.TimeoutException()
        if self._value("TriggerMode") == "Off":
            return _Buffer(self.render())  # free running
        if not self.queue:
            raise gentl.TimeoutException()  # no trigger: nothing arrives
        return self.queue.pop(0)

    def _alive(self) -> None:
        if not self.connected:
            raise gentl.AccessDeniedException("no access to the device (disconnected)")

    @property
    def remote_device(self) -> SimpleNamespace:
        return SimpleNamespace(node_map=self.node_map)


class TwinHarvester:
    """harvesters' ``Harvester`` over twin cameras: add_file, update, device_info_list,
    create (by index or ``{"serial_number": ...}``), reset."""

    def __init__(self, *cameras: GenICamTwin):
        self.cameras = list(cameras)
        self.files: list[str] = []
        self.device_info_list: list[SimpleNamespace] = []
        self.in_use: set[str] = set()
        self.destroyed: list[str] = []
        self.was_reset = False

    def add_file(self, path: str) -> None:
        self.files.append(str(path))

    def update(self) -> None:
        self.device_info_list = [
            SimpleNamespace(
                serial_number=c.serial_number,
                vendor=c.vendor,
                model=c.model,
                id_=f"{c.model}-{c.serial_number}",
                access_status=1,
            )
            for c in self.cameras
            if c.connected and self.files
        ]

    def create(self, search_key: Any = None) -> _Acquirer:
        if isinstance(search_key, int):
            info = self.device_info_list[search_key]
        elif isinstance(search_key, dict):
            matches = [
                d
                for d in self.device_info_list
                if all(getattr(d, k) == v for k, v in search_key.items())
            ]
            if len(matches) != 1:
                raise ValueError("no device found: provide sufficient search key")
            info = matches[0]
        else:
            info = self.device_info_list[0]
        if info.serial_number in self.in_use:
            raise gentl.ResourceInUseException("the device is opened by another client")
        camera = next(c for c in self.cameras if c.serial_number == info.serial_number)
        self.in_use.add(info.serial_number)
        return _Acquirer(self, camera)

    def reset(self) -> None:
        self.was_reset = True
        self.device_info_list = []
        self.files = []


class _Acquirer:
    """harvesters' ``ImageAcquirer`` for one twin camera."""

    def __init__(self, harvester: TwinHarvester, camera: GenICamTwin):
        self._harvester = harvester
        self.camera = camera
        self.remote_device = camera.remote_device

    def start(self) -> None:
        self.camera.start()

    def stop(self) -> None:
        self.camera.stop()

    def fetch(self, *, timeout: float = 0.0) -> _Buffer:
        return self.camera.fetch(timeout=timeout)

    def try_fetch(self, *, timeout: float) -> _Buffer | None:
        return self.camera.try_fetch(timeout=timeout)

    def destroy(self) -> None:
        self._harvester.in_use.discard(self.camera.serial_number)
        self._harvester.destroyed.append(self.camera.serial_number)
        self.camera._alive()  # a lost camera refuses, as real ones do; the driver ignores it


def world_scene(
    ground_truth, intrinsics, axes: dict, axis_names, *, samples_per_pixel: int = 4, seed: int = 0
) -> Callable[[], np.ndarray]:
    """``scene()`` for a twin on a simulated rig: the world's linear radiance from where
    the axes are, through the rig's true kinematics (as ``SimRigCamera`` photographs).

    Parameters
    ----------
    ground_truth : rigs.SimGroundTruth
        ``open_rig(...).ground_truth`` of a simulated rig.
    intrinsics : CameraIntrinsics
    axes : dict
        The rig's axes by name.
    axis_names : (str, str)
        ``rig.axis_names()``.
    """
    camera = SimCamera(
        ground_truth.world, intrinsics, samples_per_pixel=samples_per_pixel, seed=seed
    )

    def scene() -> np.ndarray:
        readings = [math.degrees(axes[n].position()) for n in axis_names]
        return camera.render_linear(ground_truth.world_from_cam(*readings)).radiance

    return scene
