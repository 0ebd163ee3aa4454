"""Open the devices a rig file describes.

For simulated rigs this builds the world and wires the simulated twins together: the
camera photographs the world from wherever the axes are (simulated axes, or real
drivers talking to byte-level emulators), through the rig's TRUE kinematics, while the
pipeline only ever sees the nominal ones.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from ._camera import CameraIntrinsics
from ._config import RigConfig
from ._errors import RigError
from ._kinematics import RigKinematics

__all__ = ["DeviceHealth", "RigDevices", "SimAxisSet", "SimGroundTruth", "open_rig"]


@dataclass(frozen=True)
class DeviceHealth:
    """One device's health reading (None where the device cannot tell)."""

    device: str
    temperature_c: float | None = None
    voltage_v: float | None = None
    error: str | None = None


class SimGroundTruth:
    """What the simulated rig knows and the pipeline must recover (tests only).

    Attributes
    ----------
    world, truth : rigs.sim.World, rigs.sim.SimTruth
    """

    def __init__(self, world, truth, faults=None):
        self.world = world
        self.truth = truth
        # [sim.faults] keyed by shot index, and the shot the capture is taking now.
        self.faults = faults
        self.shot_index: int | None = None
        self.slipped = False

    def world_from_cam(
        self, horizontal_deg: float, elevation_deg: float, *, slip_deg: float = 0.0
    ) -> np.ndarray:
        """True camera pose for axis readings, (4, 4); ``slip_deg`` is how far the object
        has turned on the platform (``sim.faults.slip_deg``, see :meth:`slip_deg`)."""
        rig_from_cam = self.truth.kinematics.rig_from_cam(horizontal_deg + slip_deg, elevation_deg)
        return self.truth.world_from_rig @ rig_from_cam

    def begin_shot(self, index: int | None, recorded) -> None:
        """The capture is about to photograph shot ``index`` (None: a revisit), with the
        shot indices ``recorded`` already in the session; arms the scripted faults."""
        self.shot_index = index
        after = None if self.faults is None else self.faults.slip_after_shot
        self.slipped = after is not None and after in recorded

    def slip_deg(self, shot_index: int | None = None) -> float:
        """The object's slip (deg) in the photo of ``shot_index`` (default: the next one)."""
        after = None if self.faults is None else self.faults.slip_after_shot
        if after is None:
            return 0.0
        slipped = self.slipped if shot_index is None else shot_index > after
        return self.faults.slip_deg if slipped else 0.0

    def defocus_px(self) -> float:
        """Blur (px) of the next photo: ``sim.faults.defocus_px`` for ``defocus_shots``."""
        f = self.faults
        return f.defocus_px if f is not None and self.shot_index in f.defocus_shots else 0.0


class SimRigCamera:
    """The simulated camera mounted on the rig's axes (implements ``rigs.Camera``)."""

    def __init__(self, camera, ground_truth: SimGroundTruth, axes: dict, axis_names):
        self._camera = camera
        self._truth = ground_truth
        self._axes = axes
        self._names = axis_names
        self.settings: dict[str, Any] = {}

    def configure(self, **settings: Any) -> dict[str, Any]:
        self.settings = {
            "exposure": self._camera.exposure,
            "gain": 1.0,
            "white_balance": [1.0, 1.0, 1.0],
            "samples_per_pixel": self._camera.samples_per_pixel,
            "noise_sigma": self._camera.noise_sigma,
        }
        if self._camera.sensor is not None:
            self.settings.update(_sensor_settings(self._camera.sensor))
        return dict(self.settings)

    def capture(self, *, exposure_stops: float = 0.0) -> tuple[np.ndarray, dict[str, Any]]:
        readings = [math.degrees(self._axes[n].position()) for n in self._names]
        world_from_cam = self._truth.world_from_cam(*readings, slip_deg=self._truth.slip_deg())
        # Noise seeded by the pose, so a retaken shot (after a resume) is identical.
        tag = int(sum(round(r * 1e4) * 1_000_003**i for i, r in enumerate(readings)) % 2**31)
        if self._camera.sensor is None and exposure_stops == 0:
            blur_px = self._truth.defocus_px()
            if blur_px > 0:
                return self._defocused(world_from_cam, tag, blur_px), dict(self.settings)
            image = self._camera.photograph(world_from_cam, shot_index=tag)
            return image, dict(self.settings)
        # A sensor or a bracket (rigs/sim/_sensor.py): every exposure the camera is asked.
        image, extra = self._camera.shoot(
            world_from_cam, shot_index=tag, exposure_stops=exposure_stops
        )
        return image, {**self.settings, **extra}

    def _defocused(self, world_from_cam: np.ndarray, tag: int, blur_px: float) -> np.ndarray:
        """``photograph`` with the lens out of focus: the linear image (and its coverage,
        so that blurred light reaches the background) blurred before noise and encoding."""
        from .sim import RenderResult, encode_photo

        cam = self._camera
        render = cam.render_linear(world_from_cam)
        blur = functools.partial(cv2.GaussianBlur, ksize=(0, 0), sigmaX=blur_px)
        render = RenderResult(
            radiance=blur(render.radiance), coverage=blur(render.coverage),
            object_coverage=blur(render.object_coverage),
        )  # fmt: skip
        rng = np.random.default_rng([cam.seed, 5, tag])  # as photograph's
        return encode_photo(render, exposure=cam.exposure, noise_sigma=cam.noise_sigma, rng=rng)

    def close(self) -> None:
        pass


def _sensor_settings(sensor) -> dict[str, Any]:
    """The simulated sensor's locked settings, as a shot's metadata records them."""
    return {
        "encoding": "linear16" if sensor.raw else "srgb8",
        "exposure_s": sensor.exposure_s,
        "full_well_e": sensor.full_well_e,
        "read_noise_e": sensor.read_noise_e,
        "bit_depth": sensor.bit_depth,
    }


class SimRigScanner:
    """The simulated range scanner at its list of views (implements ``rigs.RangeScanner``)."""

    def __init__(self, scanner, truth):
        self._scanner = scanner
        self._truth = truth

    @property
    def num_views(self) -> int:
        return len(self._truth.world_from_scan)

    def scan(self, index: int):
        return self._scanner.scan(
            self._truth.world_from_scan[index],
            self._truth.world_from_scan_prior[index],
            scan_index=index,
        )


class SimAxisSet:
    """Simulated axes as a set (the interface hardware axis sets share)."""

    def __init__(self, axes: dict):
        self.axes = axes

    def move_together(self, targets_rad: dict[str, float]) -> None:
        for name, angle in targets_rad.items():
            self.axes[name].move_to(angle)

    def health(self) -> list[DeviceHealth]:
        return []

    def close(self) -> None:
        for axis in self.axes.values():
            axis.disable()


@dataclass
class RigDevices:
    """The opened devices of a rig.

    Attributes
    ----------
    axis_sets : list
        Groups of axes sharing a bus or controller; each has ``axes``,
        ``move_together(targets_rad)``, ``health()`` and ``close()``.
    camera : Camera
    scanner : RangeScanner or None
    clock : Clock
    intrinsics : CameraIntrinsics
        As the rig file gives them (from calibration).
    kinematics : RigKinematics
        Nominal kinematics: what ``rig_from_cam_prior`` is computed with.
    ground_truth : SimGroundTruth or None
        Simulated worlds only.
    """

    axis_sets: list
    camera: Any
    scanner: Any
    clock: Any
    intrinsics: CameraIntrinsics
    kinematics: RigKinematics
    ground_truth: SimGroundTruth | None = None
    _closed: bool = field(default=False, repr=False)

    @property
    def axes(self) -> dict:
        """Every axis by name."""
        out: dict = {}
        for axis_set in self.axis_sets:
            out.update(axis_set.axes)
        return out

    def move_together(self, targets_rad: dict[str, float]) -> None:
        """Start moving several axes at once (one sync write per bus where possible)."""
        for axis_set in self.axis_sets:
            mine = {n: a for n, a in targets_rad.items() if n in axis_set.axes}
            if mine:
                axis_set.move_together(mine)

    def health(self) -> list[DeviceHealth]:
        """Health readings of every device that reports them."""
        readings: list[DeviceHealth] = []
        for axis_set in self.axis_sets:
            for item in axis_set.health():
                # Drivers report either DeviceHealth-like readings or problem sentences.
                readings.append(
                    DeviceHealth(device="axis", error=item) if isinstance(item, str) else item
                )
        return readings

    def begin_shot(self, index: int | None, recorded) -> None:
        """Say which shot is photographed next (None: a revisit of the first pose) and
        which are recorded; only a simulated world listens (its ``[sim.faults]`` are
        keyed by shot index)."""
        if self.ground_truth is not None:
            self.ground_truth.begin_shot(index, set(recorded))

    def comm_retries(self) -> int:
        """Packets or lines the drivers had to repeat so far (communication faults)."""
        total = 0
        for axis_set in self.axis_sets:
            for bus in getattr(axis_set, "buses", []):
                total += getattr(getattr(bus, "stats", None), "retries", 0)
            controllers = getattr(axis_set, "controllers", {})
            for controller in controllers.values() if isinstance(controllers, dict) else []:
                total += controller.resends + controller.lost_oks
        return total

    def close(self) -> None:
        """Torque off every axis and release every device; never raises (error paths)."""
        if self._closed:
            return
        self._closed = True
        for axis_set in self.axis_sets:
            try:
                axis_set.close()
            except Exception:  # noqa: BLE001 - best effort on the way out
                pass
        try:
            self.camera.close()
        except Exception:  # noqa: BLE001
            pass

    # Kept for callers of the first version.
    disable_all = close


def _open_axis_sets(rig: RigConfig, clock, emulator_faults: dict) -> list:
    from .sim import SimAxis

    by_driver: dict[str, dict] = {}
    for name, config in rig.axes.items():
        by_driver.setdefault(config.driver, {})[name] = config
    sets = []
    try:
        if "sim" in by_driver:
            axes = {}
            for name, config in by_driver["sim"].items():
                # Park at azimuth 0 and the lowest elevation (or the nearest limit).
                start = min(max(0.0, math.radians(config.min_deg)), math.radians(config.max_deg))
                axes[name] = SimAxis(name, config, clock, initial_rad=start)
            sets.append(SimAxisSet(axes))
        if "dynamixel" in by_driver:
            from .dynamixel import open_dynamixel_axes

            sets.append(
                open_dynamixel_axes(
                    by_driver["dynamixel"], rig.safety, faults=emulator_faults.get("dynamixel")
                )
            )
        if "grbl" in by_driver:
            from .grbl import open_grbl_axes

            sets.append(
                open_grbl_axes(by_driver["grbl"], rig.safety, faults=emulator_faults.get("grbl"))
            )
    except BaseException:
        for axis_set in sets:
            try:
                axis_set.close()
            except Exception:  # noqa: BLE001
                pass
        raise
    return sets


def open_rig(
    rig: RigConfig, *, real_time: bool = False, emulator_faults: dict | None = None
) -> RigDevices:
    """Open a rig's devices.

    Parameters
    ----------
    rig : RigConfig
    real_time : bool
        Simulated axes move on the wall clock instead of a virtual one. Hardware drivers
        (and their emulators) always run on the wall clock.
    emulator_faults : dict, optional
        ``{"dynamixel": EmulatorFaults, "grbl": GrblFaults}`` injected into the
        byte-level emulators of ``port = "emulator"`` axes (tests).

    Raises
    ------
    RigError
        When a device cannot be opened; every device already opened is closed again.
    """
    from .sim import VirtualClock, WallClock

    hardware = any(a.driver != "sim" for a in rig.axes.values())
    clock = WallClock() if (real_time or hardware) else VirtualClock()
    faults = dict(emulator_faults or {})
    if rig.sim is not None and not faults:
        faults = _faults_from_rig(rig)
    axis_sets = _open_axis_sets(rig, clock, faults)
    try:
        return _open_rest(rig, axis_sets, clock)
    except BaseException:
        for axis_set in axis_sets:
            try:
                axis_set.close()
            except Exception:  # noqa: BLE001
                pass
        raise


def _faults_from_rig(rig: RigConfig) -> dict:
    """Emulator faults from ``[sim.faults]`` (a rehearsal of a flaky bus)."""
    f = rig.sim.faults
    if f.drop_rate == 0 and f.corrupt_rate == 0:
        return {}
    out = {}
    if any(a.driver == "dynamixel" for a in rig.axes.values()):
        from .dynamixel import EmulatorFaults

        out["dynamixel"] = EmulatorFaults(
            drop_rate=f.drop_rate, corrupt_rate=f.corrupt_rate, seed=rig.sim.seed
        )
    if any(a.driver == "grbl" for a in rig.axes.values()):
        from .grbl import GrblFaults

        out["grbl"] = GrblFaults(
            drop_ok_rate=f.drop_rate, garbage_rate=f.corrupt_rate, seed=rig.sim.seed
        )
    return out


def _open_rest(rig: RigConfig, axis_sets: list, clock) -> RigDevices:
    nominal = RigKinematics.from_config(rig.rig.kind, rig.kinematics)
    axes: dict = {}
    for axis_set in axis_sets:
        axes.update(axis_set.axes)
    intrinsics = rig.intrinsics()
    ground_truth = None
    scanner = None
    if rig.camera.driver == "sim" or (rig.scanner is not None and rig.scanner.driver == "sim"):
        from .sim import SimCamera, SimRangeScanner, build_world

        world, truth = build_world(rig)
        ground_truth = SimGroundTruth(world, truth, None if rig.sim is None else rig.sim.faults)
    if rig.camera.driver == "sim":
        sim = rig.sim
        camera = SimRigCamera(
            SimCamera(
                ground_truth.world,
                intrinsics,
                samples_per_pixel=sim.samples_per_pixel,
                noise_sigma=sim.noise_sigma,
                exposure=rig.camera.exposure,
                seed=sim.seed,
                sensor=sim.sensor,
            ),
            ground_truth,
            axes,
            rig.axis_names(),
        )
    elif rig.camera.driver == "v4l2":
        from ._v4l2 import V4L2Camera

        camera = V4L2Camera.from_config(rig.camera)
    elif rig.camera.driver == "gphoto2":
        from ._gphoto2 import GPhoto2Camera

        camera = GPhoto2Camera.from_config(rig.camera)
    elif rig.camera.driver == "genicam":
        from ._genicam import GenICamCamera

        camera = GenICamCamera.from_rig(rig)
    else:  # pragma: no cover - the schema allows no other value
        raise RigError(f"{rig.source}: key 'camera.driver': unsupported {rig.camera.driver!r}")
    if rig.scanner is not None:
        if rig.scanner.driver != "sim":  # pragma: no cover - the schema allows no other value
            raise RigError(f"{rig.source}: key 'scanner.driver': unsupported")
        scanner = SimRigScanner(
            SimRangeScanner(ground_truth.world, rig.scanner, seed=rig.sim.seed), ground_truth.truth
        )
    return RigDevices(axis_sets, camera, scanner, clock, intrinsics, nominal, ground_truth)
