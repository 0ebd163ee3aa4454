"""Rig description files (``rigs/*.toml``): schema, loader and validation.

The schema is the set of frozen dataclasses below. Each field's metadata carries its
range, allowed values and documentation, so one definition drives validation, defaults
and the reference table in docs/rigs.md (``python -m rigs.reference``).
"""

from __future__ import annotations

import dataclasses
import difflib
import hashlib
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ._camera import CameraIntrinsics
from ._errors import RigError

__all__ = [
    "AxisConfig",
    "BracketConfig",
    "CameraConfig",
    "ChecksConfig",
    "GPhoto2Config",
    "KinematicsConfig",
    "LightConfig",
    "MaterialConfig",
    "PlanConfig",
    "RigConfig",
    "RigInfo",
    "SafetyConfig",
    "ScannerConfig",
    "SimConfig",
    "SimErrorsConfig",
    "SimFaultsConfig",
    "SimSensorConfig",
    "load_rig",
    "parse_rig",
    "rig_reference_markdown",
]

_REQUIRED = dataclasses.MISSING
_NOTHING = object()  # "found nothing": a missing key or table


def _spec(
    default: Any = _REQUIRED,
    *,
    doc: str,
    min: float | None = None,
    max: float | None = None,
    min_exclusive: bool = False,
    choices: tuple[str, ...] | None = None,
    length: int | None = None,
    unit: str = "",
) -> Any:
    """A schema field: default plus validation metadata."""
    metadata = {
        "doc": doc,
        "min": min,
        "max": max,
        "min_exclusive": min_exclusive,
        "choices": choices,
        "length": length,
        "unit": unit,
    }
    if isinstance(default, list | tuple):
        value = tuple(default)
        return field(default_factory=lambda: value, metadata=metadata)
    if default is _REQUIRED:
        return field(metadata=metadata)
    return field(default=default, metadata=metadata)


# ---------------------------------------------------------------------------------------
# Schema
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class RigInfo:
    name: str = _spec(doc="Rig name, recorded in every session's manifest.")
    kind: str = _spec(
        doc="`gantry`: two rotary axes carry the camera over a sphere around the object; "
        "`turntable`: the object turns, the camera tilts on an arm.",
        choices=("gantry", "turntable"),
    )


@dataclass(frozen=True, kw_only=True)
class AxisConfig:
    driver: str = _spec(
        "sim",
        doc="`sim`: simulated axis; `dynamixel`: a DYNAMIXEL servo (Protocol 2.0); `grbl`: "
        "an axis of a GRBL stepper controller.",
        choices=("sim", "dynamixel", "grbl"),
    )
    port: str = _spec(
        "",
        doc="dynamixel / grbl: serial device (`/dev/ttyUSB0`), or `emulator` for the built-in "
        "byte-level emulator behind a pseudo-terminal. Axes naming the same port share a bus.",
    )
    baud: int = _spec(
        57600, doc="dynamixel / grbl: serial baud rate.", min=9600, max=4_500_000, unit="baud"
    )
    servo_id: int = _spec(1, doc="dynamixel: servo ID on its bus.", min=0, max=252)
    model_number: int = _spec(
        1020, doc="dynamixel: expected model number (1020 = XM430-W350).", min=0, max=65535
    )
    gear_ratio: float = _spec(
        1.0,
        doc="dynamixel / grbl: motor turns per axis turn.",
        min=0.0,
        min_exclusive=True,
        max=1e4,
    )
    homing_offset_deg: float = _spec(
        0.0,
        doc="dynamixel / grbl: axis reading when the motor reads zero.",
        min=-720.0,
        max=720.0,
        unit="deg",
    )
    grbl_axis: str = _spec(
        "X", doc="grbl: the controller axis letter.", choices=("X", "Y", "Z", "A", "B", "C")
    )
    min_deg: float = _spec(doc="Lower travel limit.", min=-720.0, max=720.0, unit="deg")
    max_deg: float = _spec(doc="Upper travel limit.", min=-720.0, max=720.0, unit="deg")
    max_speed_deg_s: float = _spec(
        60.0, doc="Profile velocity.", min=0.0, min_exclusive=True, max=3600.0, unit="deg/s"
    )
    max_accel_deg_s2: float = _spec(
        120.0, doc="Profile acceleration.", min=0.0, min_exclusive=True, max=1e5, unit="deg/s^2"
    )
    settle_s: float = _spec(
        0.2, doc="Wait after motion stops before a shot (vibration).", min=0.0, max=60.0, unit="s"
    )


@dataclass(frozen=True, kw_only=True)
class SafetyConfig:
    max_temperature_c: float = _spec(
        70.0, doc="Pause the run when a motor reports a higher temperature.", min=0.0, max=150.0
    )
    min_voltage_v: float = _spec(
        10.0, doc="Pause the run below this supply voltage.", min=0.0, max=100.0, unit="V"
    )
    max_voltage_v: float = _spec(
        14.8, doc="Pause the run above this supply voltage.", min=0.0, max=100.0, unit="V"
    )
    comm_retries: int = _spec(
        3, doc="Retries of a failed packet or command before the run pauses.", min=0, max=100
    )
    allow_reboot: bool = _spec(
        False, doc="Reboot a servo that reports a hardware error (operator's consent)."
    )
    settle_timeout_s: float = _spec(
        120.0, doc="Pause the run when an axis has not settled after this long.", min=0.1
    )


@dataclass(frozen=True, kw_only=True)
class KinematicsConfig:
    arm_length_m: float = _spec(
        doc="Distance from the rotation centre to the camera's optical centre.",
        min=0.01,
        max=10.0,
        unit="m",
    )
    center_height_m: float = _spec(
        0.0,
        doc="Height of the rotation centre (where the camera points) above the rig origin "
        "(gantry base plate or turntable top).",
        min=-5.0,
        max=5.0,
        unit="m",
    )
    azimuth_offset_deg: float = _spec(
        0.0, doc="Azimuth axis reading at the rig's +x direction.", min=-180.0, max=180.0
    )
    elevation_offset_deg: float = _spec(
        0.0, doc="Elevation axis reading at the horizon.", min=-90.0, max=90.0
    )
    hand_eye_rpy_deg: tuple[float, ...] = _spec(
        (0.0, 0.0, 0.0),
        doc="Camera mount rotation (roll, pitch, yaw about the camera's x, y, z) relative "
        "to the ideal camera looking at the rotation centre.",
        length=3,
        min=-180.0,
        max=180.0,
        unit="deg",
    )
    hand_eye_xyz_m: tuple[float, ...] = _spec(
        (0.0, 0.0, 0.0),
        doc="Camera mount offset in the ideal camera's frame.",
        length=3,
        min=-1.0,
        max=1.0,
        unit="m",
    )


# Pixel formats the genicam driver turns into linear RGB (rigs/_genicam.py).
GENICAM_PIXEL_FORMATS = (
    "Mono8", "Mono10", "Mono12", "Mono16",
    "BayerRG8", "BayerBG8", "BayerGR8", "BayerGB8",
    "BayerRG10", "BayerBG10", "BayerGR10", "BayerGB10",
    "BayerRG12", "BayerBG12", "BayerGR12", "BayerGB12",
    "BayerRG16", "BayerBG16", "BayerGR16", "BayerGB16",
    "RGB8",
)  # fmt: skip


@dataclass(frozen=True, kw_only=True)
class GenICamConfig:
    cti: str = _spec(
        doc="genicam: the GenTL producer (.cti file) of the camera's vendor or transport, "
        "relative to the rig file or absolute; checked when the camera is opened."
    )
    serial_number: str = _spec(
        "", doc="genicam: the camera's serial number (default: the one at `device_index`)."
    )
    device_index: int = _spec(
        0,
        doc="genicam: index among the producer's cameras, when no serial number is given.",
        min=0,
        max=1000,
    )
    exposure_time_us: float = _spec(
        doc="genicam: ExposureTime to lock.", min=0.0, min_exclusive=True, max=1e8, unit="us"
    )
    gain_db: float = _spec(0.0, doc="genicam: Gain to lock.", min=-100.0, max=100.0, unit="dB")
    pixel_format: str = _spec(
        "BayerRG12",
        doc="genicam: PixelFormat (mono and Bayer formats become linear 16-bit RGB).",
        choices=GENICAM_PIXEL_FORMATS,
    )
    white_balance_ratios: tuple[float, ...] | None = _spec(
        None,
        doc="genicam: BalanceRatio of red, green, blue to lock (default: the camera's "
        "BalanceWhiteAuto run once, then locked).",
        length=3,
        min=0.0,
        max=100.0,
    )
    timeout_s: float = _spec(
        2.0, doc="genicam: wait for a frame after the trigger.", min=0.001, max=600.0, unit="s"
    )


@dataclass(frozen=True, kw_only=True)
class GPhoto2Config:
    port: str | None = _spec(
        None,
        doc="The camera's port as `gphoto2 --auto-detect` lists it (`usb:001,004`); default "
        "the first camera found.",
    )
    model: str | None = _spec(
        None, doc="Expected model (`Nikon Z 6`); checked against the camera found."
    )
    shutter: str | None = _spec(
        None,
        doc="Shutter speed as the camera offers it (`1/60`, `0.5`, `30`); default the "
        "camera's present value, refused when automatic.",
    )
    aperture: str | None = _spec(
        None, doc="Aperture f-number (`8`, or `f/8` as Nikon offers it); default as shutter."
    )
    iso: str | None = _spec(None, doc="ISO speed (`200`); default as shutter.")
    white_balance: str | None = _spec(
        None, doc="White balance preset as the camera names it (`Daylight`); default as shutter."
    )
    focus_mode: str | None = _spec(
        None,
        doc="Focus mode as the camera names it (`Manual`, Nikon `MF (fixed)`); default the "
        "camera's present value.",
    )
    image_format: str | None = _spec(
        None,
        doc="The camera's own image format value (Canon `imageformat`, Nikon and Sony "
        "`imagequality`: `RAW`, `NEF (Raw)`); default the camera's present value.",
    )
    format: str = _spec(
        "raw",
        doc="`raw`: the camera delivers RAW files, decoded to 16-bit linear through libraw; "
        "`jpeg`: the camera delivers JPEG files (8-bit sRGB).",
        choices=("raw", "jpeg"),
    )
    keep_on_card: bool = _spec(
        False, doc="Leave each photo on the camera's card after download (default: delete it)."
    )


@dataclass(frozen=True, kw_only=True)
class BracketConfig:
    """Exposure bracketing: ``count`` exposures per pose, ``stops`` apart, centred on the
    locked exposure (capture/_hdr.py)."""

    count: int = _spec(
        3,
        doc="Exposures per pose, an odd number centred on the locked one (3: -stops, 0, "
        "+stops); 1 only linearises each photo with the response.",
        min=1,
        max=9,
    )
    stops: float = _spec(
        2.0, doc="Exposure step between neighbouring exposures.", min=0.25, max=6.0, unit="EV"
    )
    response: str | None = _spec(
        None,
        doc="A camera response file (`slf-capture SESSION calibrate-response` writes one, "
        "`capture/response.json`), relative to the rig file: each pose is then merged to "
        "linear radiance. None: the exposures are stored, not merged.",
    )


@dataclass(frozen=True, kw_only=True)
class CameraConfig:
    driver: str = _spec(
        "sim",
        doc="`sim`: the simulated camera; `v4l2`: an OpenCV VideoCapture (UVC) camera; "
        "`gphoto2`: a tethered DSLR or mirrorless camera through libgphoto2 "
        "(`[camera.gphoto2]`); `genicam`: a GigE Vision / USB3 Vision camera through "
        "harvesters (`[camera.genicam]`).",
        choices=("sim", "v4l2", "gphoto2", "genicam"),
    )
    device: str = _spec("", doc="v4l2: device path (`/dev/video0`) or index (`0`).")
    gain: float | None = _spec(
        None, doc="v4l2: sensor gain to lock (default: the value found after warm-up)."
    )
    exposure_v4l2: float | None = _spec(
        None,
        doc="v4l2: manual exposure in the driver's units (default: the auto-exposure value "
        "found after warm-up, then locked).",
    )
    warmup_frames: int = _spec(
        10, doc="v4l2: frames dropped after opening and after every setting.", min=0, max=1000
    )
    awb_settle_frames: int = _spec(
        30, doc="v4l2: frames given to auto white balance before it is frozen.", min=0, max=1000
    )
    width: int = _spec(doc="Image width.", min=16, max=20000, unit="px")
    height: int = _spec(doc="Image height.", min=16, max=20000, unit="px")
    fx: float = _spec(doc="Focal length along x.", min=1.0, max=1e6, unit="px")
    fy: float = _spec(doc="Focal length along y.", min=1.0, max=1e6, unit="px")
    cx: float = _spec(doc="Principal point x (pixel centres at integers).", unit="px")
    cy: float = _spec(doc="Principal point y.", unit="px")
    dist: tuple[float, ...] = _spec(
        (0.0, 0.0, 0.0, 0.0, 0.0),
        doc="OpenCV distortion k1, k2, p1, p2, k3.",
        length=5,
        min=-10.0,
        max=10.0,
    )
    exposure: float = _spec(
        1.0,
        doc="Linear scale from radiance to pixel value before sRGB encoding.",
        min=0.0,
        min_exclusive=True,
        max=1e6,
    )
    gphoto2: GPhoto2Config | None = _spec(
        None, doc="gphoto2: the camera and the settings locked for the session."
    )
    genicam: GenICamConfig | None = _spec(
        None, doc='The genicam driver\'s settings (`driver = "genicam"` only).'
    )
    bracket: BracketConfig | None = _spec(
        None, doc="Exposure bracketing and HDR merge at every pose (optional)."
    )


@dataclass(frozen=True, kw_only=True)
class ScannerConfig:
    driver: str = _spec("sim", doc="Range scanner driver.", choices=("sim",))
    views_deg: tuple[tuple[float, ...], ...] = _spec(
        doc="Scanner positions as [azimuth, elevation] pairs around the object's centre, "
        "in the object (world) frame.",
        length=2,
        min=-360.0,
        max=360.0,
        unit="deg",
    )
    distance_m: float = _spec(
        doc="Scanner distance from the object's centre.", min=0.01, max=100.0, unit="m"
    )
    grid_cols: int = _spec(256, doc="Range grid columns.", min=8, max=8192)
    grid_rows: int = _spec(200, doc="Range grid rows.", min=8, max=8192)
    fov_deg: float = _spec(30.0, doc="Horizontal field of view.", min=1.0, max=170.0, unit="deg")
    depth_noise_m: float = _spec(
        0.0002, doc="Standard deviation of range noise along the ray.", min=0.0, max=1.0, unit="m"
    )
    dropout_start_deg: float = _spec(
        60.0,
        doc="Incidence angle where dropouts begin; their probability rises linearly to 1 "
        "at `dropout_end_deg`.",
        min=0.0,
        max=90.0,
        unit="deg",
    )
    dropout_end_deg: float = _spec(
        80.0, doc="Incidence angle beyond which nothing is returned.", min=0.0, max=90.0
    )


@dataclass(frozen=True, kw_only=True)
class PlanConfig:
    num_shots: int = _spec(100, doc="Gantry: photos on the Fibonacci spiral.", min=1, max=100000)
    min_elevation_deg: float | None = _spec(
        None, doc="Gantry: lowest elevation planned (default: the axis limit).", min=-90, max=90
    )
    max_elevation_deg: float | None = _spec(
        None, doc="Gantry: highest elevation planned (default: the axis limit).", min=-90, max=90
    )
    ring_elevations_deg: tuple[float, ...] = _spec(
        (15.0, 35.0, 55.0), doc="Turntable: one ring of photos per elevation.", min=-90, max=90
    )
    shots_per_ring: int = _spec(24, doc="Turntable: photos per ring.", min=1, max=100000)


@dataclass(frozen=True, kw_only=True)
class MaterialConfig:
    albedo: str | tuple[float, ...] = _spec(
        "gold-paint",
        doc="Diffuse albedo: a procedural texture (`gold-paint`, `checker`, `marble`) or an "
        "RGB triple in [0, 1]. Textures also modulate `specular` and `roughness`.",
        choices=("gold-paint", "checker", "marble"),
        length=3,
        min=0.0,
        max=1.0,
    )
    specular: float = _spec(
        0.5, doc="Strength of the glossy lobe (0: purely diffuse).", min=0.0, max=10.0
    )
    roughness: float = _spec(0.3, doc="GGX roughness of the glossy lobe.", min=0.02, max=1.0)


@dataclass(frozen=True, kw_only=True)
class LightConfig:
    position_m: tuple[float, ...] = _spec(
        doc="Point light position in the object (world) frame; lights move with the object, "
        "as a surface light field assumes.",
        length=3,
        min=-100.0,
        max=100.0,
        unit="m",
    )
    color: tuple[float, ...] = _spec(
        doc="Radiant intensity, linear RGB (may exceed 1): irradiance at distance d facing "
        "the light is color / d^2.",
        length=3,
        min=0.0,
        max=1e6,
    )


@dataclass(frozen=True, kw_only=True)
class SimErrorsConfig:
    axis_offset_deg: float = _spec(
        0.2, doc="Std. dev. of the true axis offsets from nominal.", min=0.0, max=10.0
    )
    arm_length_m: float = _spec(
        0.002, doc="Std. dev. of the true arm length from nominal.", min=0.0, max=0.1
    )
    hand_eye_deg: float = _spec(
        0.1, doc="Std. dev. of the true hand-eye rotation (per angle).", min=0.0, max=10.0
    )
    hand_eye_m: float = _spec(
        0.001, doc="Std. dev. of the true hand-eye offset (per axis).", min=0.0, max=0.1
    )
    scan_prior_deg: float = _spec(
        3.0, doc="Rotation error of the scan pose priors (angle of a random axis).", min=0.0
    )
    scan_prior_m: float = _spec(
        0.003, doc="Translation error of the scan pose priors (norm).", min=0.0, max=1.0
    )
    placement_yaw_deg: float = _spec(
        180.0, doc="Object yaw on the platform, uniform in +-this.", min=0.0, max=180.0
    )
    placement_offset_m: float = _spec(
        0.03, doc="Object offset from the rig axis, uniform in a disc of this radius.", min=0.0
    )


@dataclass(frozen=True, kw_only=True)
class SimFaultsConfig:
    drop_rate: float = _spec(
        0.0,
        doc='Byte-level emulators (`port = "emulator"`): fraction of replies lost.',
        min=0.0,
        max=0.5,
    )
    corrupt_rate: float = _spec(
        0.0,
        doc="Byte-level emulators: fraction of replies corrupted (or garbage sent, GRBL).",
        min=0.0,
        max=0.5,
    )
    # Scripted faults of the simulated camera and world, to exercise the per-shot checks.
    defocus_shots: tuple[int, ...] = _spec(
        (),
        doc="Simulated camera: shot indices photographed out of focus (every photo of "
        "those shots, retakes too: a fault that stays until the operator acts).",
        min=0,
    )
    defocus_px: float = _spec(
        2.0,
        doc="Simulated camera: standard deviation of the Gaussian blur of `defocus_shots`.",
        min=0.0,
        min_exclusive=True,
        max=50.0,
        unit="px",
    )
    slip_after_shot: int | None = _spec(
        None,
        doc="Simulated world: after this shot is recorded the object turns on the platform "
        "by `slip_deg` about the rig's vertical axis (a slipped object, or a turntable's "
        "missed steps), for every later photo and in the ground truth.",
        min=0,
    )
    slip_deg: float = _spec(
        3.0, doc="Simulated world: the turn of `slip_after_shot`.", min=-180.0, max=180.0
    )


@dataclass(frozen=True, kw_only=True)
class ChecksConfig:
    blur_ratio: float = _spec(
        0.5,
        doc="Pause the run when a shot's sharpness is below this fraction of the median of "
        "the session's shots so far (0: never).",
        min=0.0,
        max=1.0,
    )
    blur_min_shots: int = _spec(
        5, doc="Shots recorded before the sharpness median is trusted.", min=1, max=10000
    )
    background_level: int = _spec(
        0,
        doc="Pixels whose every channel is at or below this 8-bit level are background, "
        "left out of the sharpness and the revisit comparison (0: exactly black, as the "
        "simulator's and a black backdrop's; raise it for a backdrop that is not black).",
        min=0,
        max=254,
    )
    roi: tuple[float, ...] = _spec(
        (0.0, 0.0, 1.0, 1.0),
        doc="Region the checks look at, [left, top, right, bottom] as fractions of the "
        "image: frame the object so that the turntable and the room are left out.",
        length=4,
        min=0.0,
        max=1.0,
    )
    revisit_every: int = _spec(
        0,
        doc="Return to the first shot's pose and compare after every this many shots (0: "
        "only when a capture is resumed).",
        min=0,
        max=100000,
    )
    revisit_max_shift_px: float = _spec(
        1.0,
        doc="Pause when a revisit's photo is shifted from the first shot's by more than this.",
        min=0.0,
        min_exclusive=True,
        max=1000.0,
        unit="px",
    )
    revisit_max_difference: float = _spec(
        0.05,
        doc="Pause when a revisit's photo differs from the first shot's by more than this "
        "(RMS difference over the object, relative to the first photo's RMS level).",
        min=0.0,
        min_exclusive=True,
        max=10.0,
    )


@dataclass(frozen=True, kw_only=True)
class SimSensorConfig:
    """The simulated camera's sensor (rigs/sim/_sensor.py). Without this table the
    photos are the plain sRGB encoding of ``noise_sigma``'s noise model."""

    exposure_s: float = _spec(0.01, doc="Locked exposure time.", min=1e-6, max=60.0, unit="s")
    full_well_e: float = _spec(
        20000.0,
        doc="Electrons at which a pixel saturates; at the locked exposure a linear value of "
        "1 (the 8-bit white of `camera.exposure` times radiance) fills it.",
        min=10.0,
        max=1e7,
        unit="e-",
    )
    read_noise_e: float = _spec(
        5.0, doc="Read noise std. dev. (Gaussian).", min=0.0, max=1e4, unit="e-"
    )
    bit_depth: int = _spec(
        12, doc="ADC bits; a raw photo's white level is 2^bit_depth - 1.", min=8, max=16
    )
    response_k: float = _spec(
        30.0,
        doc="Camera response f(x) = ln(1 + k x) / ln(1 + k), x the linear signal over the "
        "full well: a concave tone curve, not sRGB (rigs/sim/_sensor.py).",
        min=0.5,
        max=1e4,
    )
    raw: bool = _spec(
        False, doc="Return linear16 raw (the ADC values, no response) instead of 8-bit."
    )
    saturate: bool = _spec(
        True,
        doc="false: an ideal sensor that never saturates (a benchmark's reference; raw "
        "only): the white level is then 1/16 of the 16-bit range, with headroom above it.",
    )


@dataclass(frozen=True, kw_only=True)
class SimConfig:
    seed: int = _spec(0, doc="Seed of every random choice of the simulated world.", min=0)
    object: str = _spec(
        "blob",
        doc="A built-in shape (`blob`: smooth bumps and a self-occluding dimple; `torus`; "
        "`sphere`; `cup`: a deep concavity; `leaf`: a thin part, both sides seen; `bumpy`: "
        "fine surface detail) or a path to a PLY mesh (relative to the rig file).",
    )
    object_up: str = _spec(
        "+z",
        doc="The axis of the object's own frame that points up on the platform: `+y` for "
        "the many PLY files that are y-up (the Stanford bunny).",
        choices=("+x", "-x", "+y", "-y", "+z", "-z"),
    )
    object_size_m: float = _spec(
        0.12, doc="Largest extent of the object's bounding box.", min=1e-4, max=100.0, unit="m"
    )
    object_triangles: int = _spec(
        20000, doc="Built-in shapes: approximate triangle count.", min=80, max=5_000_000
    )
    ambient: float = _spec(0.03, doc="Uniform ambient radiance (times albedo).", min=0.0, max=1e3)
    platform: bool = _spec(True, doc="A disc under the object (in photos, not in scans).")
    platform_radius_m: float = _spec(
        0.15, doc="Platform disc radius, centred on the rig axis.", min=0.001, max=100.0
    )
    platform_cover: str = _spec(
        "checker",
        doc="The platform's top: `checker` (grey squares, features for the cameras stage) "
        "or `black` (covered in matte black, for geometry from silhouettes).",
        choices=("checker", "black"),
    )
    noise_sigma: float = _spec(1.0, doc="Image noise std. dev. in 8-bit levels.", min=0.0, max=64.0)
    samples_per_pixel: int = _spec(
        4, doc="Stratified supersamples per pixel (a square number).", min=1, max=256
    )
    material: MaterialConfig = _spec(MaterialConfig(), doc="Object material.")
    lights: tuple[LightConfig, ...] = _spec(doc="Point lights (at least one).")
    errors: SimErrorsConfig = _spec(
        SimErrorsConfig(), doc="Seeded differences between the true and nominal rig."
    )
    faults: SimFaultsConfig = _spec(
        SimFaultsConfig(), doc="Communication faults injected into the emulators."
    )
    sensor: SimSensorConfig | None = _spec(
        None, doc="Sensor physics: exposure time, full well, noise, response (optional)."
    )


@dataclass(frozen=True, kw_only=True)
class RigConfig:
    rig: RigInfo = _spec(doc="Name and kind.")
    axes: dict[str, AxisConfig] = _spec(
        doc="Named axes: `azimuth` and `elevation` for a gantry; `turntable` and "
        "`elevation` for a turntable."
    )
    kinematics: KinematicsConfig = _spec(doc="Nominal kinematics.")
    camera: CameraConfig = _spec(doc="Camera and its calibrated intrinsics.")
    scanner: ScannerConfig | None = _spec(None, doc="Range scanner (optional).")
    plan: PlanConfig = _spec(PlanConfig(), doc="Pose planning.")
    safety: SafetyConfig = _spec(SafetyConfig(), doc="Limits that pause a run.")
    checks: ChecksConfig | None = _spec(
        None, doc="Per-shot checks: sharpness and repeated pose (on when the table is present)."
    )
    sim: SimConfig | None = _spec(None, doc="The simulated world (simulated rigs only).")
    # Not part of the file: where it came from, for error messages and relative paths.
    source: str = field(default="<string>", compare=False, metadata={"internal": True})
    sha256: str = field(default="", compare=False, metadata={"internal": True})

    @property
    def is_simulated(self) -> bool:
        """True when any device is simulated (the world is then ``[sim]``)."""
        drivers = [a.driver for a in self.axes.values()] + [self.camera.driver]
        if self.scanner is not None:
            drivers.append(self.scanner.driver)
        return "sim" in drivers

    def axis_names(self) -> tuple[str, str]:
        """The (horizontal, elevation) axis names for this rig kind."""
        return ("azimuth", "elevation") if self.rig.kind == "gantry" else ("turntable", "elevation")

    def intrinsics(self) -> CameraIntrinsics:
        """The camera's intrinsics as the rig file gives them (from calibration)."""
        c = self.camera
        return CameraIntrinsics(c.width, c.height, c.fx, c.fy, c.cx, c.cy, tuple(c.dist))

    def resolve_path(self, value: str) -> Path:
        """A path from the rig file, relative to the rig file's folder."""
        path = Path(value)
        if not path.is_absolute() and self.source != "<string>":
            path = Path(self.source).parent / path
        return path


# ---------------------------------------------------------------------------------------
# Validation
# ---------------------------------------------------------------------------------------


def _fail(source: str, key: str, expected: str, found: Any, hint: str = "") -> RigError:
    if found is _NOTHING:
        found_text = "nothing"
    else:
        found_text = repr(found) if not isinstance(found, str) or len(found) < 60 else found
    message = f"{source}: key '{key}': expected {expected}, found {found_text}"
    if hint:
        message += f" ({hint})"
    return RigError(message, file=source, key=key)


def _type_name(value: Any) -> str:
    return {bool: "a boolean", int: "an integer", float: "a number", str: "a string"}.get(
        type(value), f"a {type(value).__name__}"
    )


def _range_text(meta: dict) -> str:
    lo, hi = meta.get("min"), meta.get("max")
    if lo is not None and hi is not None:
        left = "(" if meta.get("min_exclusive") else "["
        return f" in {left}{lo}, {hi}]"
    if lo is not None:
        return f" {'>' if meta.get('min_exclusive') else '>='} {lo}"
    if hi is not None:
        return f" <= {hi}"
    return ""


def _check_number(value: Any, kind: type, meta: dict, source: str, key: str) -> float | int:
    expected = ("an integer" if kind is int else "a number") + _range_text(meta)
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise _fail(source, key, expected, value, f"{_type_name(value)} was given")
    if kind is int and not isinstance(value, int):
        raise _fail(source, key, expected, value)
    if value != value or value in (float("inf"), float("-inf")):
        raise _fail(source, key, expected, value)
    lo, hi = meta.get("min"), meta.get("max")
    if lo is not None and (value < lo or (meta.get("min_exclusive") and value == lo)):
        raise _fail(source, key, expected, value)
    if hi is not None and value > hi:
        raise _fail(source, key, expected, value)
    return kind(value)


def _check_vector(value: Any, meta: dict, source: str, key: str) -> tuple[float, ...]:
    length = meta.get("length")
    expected = f"a list of {length} numbers" if length else "a list of numbers"
    expected += _range_text(meta)
    if not isinstance(value, list):
        raise _fail(source, key, expected, value)
    if length is not None and len(value) != length:
        raise _fail(source, key, expected, value, f"{len(value)} values")
    return tuple(_check_number(v, float, meta, source, f"{key}[{i}]") for i, v in enumerate(value))


def _check_str(value: Any, meta: dict, source: str, key: str) -> str:
    choices = meta.get("choices")
    expected = "one of " + ", ".join(f"'{c}'" for c in choices) if choices else "a string"
    if not isinstance(value, str):
        raise _fail(source, key, expected, value)
    if choices and value not in choices:
        close = difflib.get_close_matches(value, choices, n=1)
        raise _fail(source, key, expected, value, f"did you mean '{close[0]}'?" if close else "")
    return value


def _convert(annotation: Any, value: Any, meta: dict, source: str, key: str) -> Any:
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if origin in (typing.Union, types.UnionType):
        non_none = [a for a in args if a is not type(None)]
        if value is None and len(non_none) < len(args):
            return None
        if str in non_none and tuple[float, ...] in non_none:
            # A texture name or an RGB triple.
            if isinstance(value, str):
                return _check_str(value, meta, source, key)
            if isinstance(value, list):
                return _check_vector(value, meta, source, key)
            names = ", ".join(f"'{c}'" for c in meta.get("choices") or ())
            raise _fail(source, key, f"one of {names} or a list of 3 numbers", value)
        return _convert(non_none[0], value, meta, source, key)
    if dataclasses.is_dataclass(annotation):
        return _build(annotation, value, source, key)
    if origin is dict:
        if not isinstance(value, dict) or not value:
            raise _fail(source, key, "a table of named tables", value)
        return {name: _build(args[1], sub, source, f"{key}.{name}") for name, sub in value.items()}
    if origin is tuple and args and dataclasses.is_dataclass(args[0]):
        if not isinstance(value, list) or not value:
            raise _fail(source, key, "an array of tables [[...]] with at least one entry", value)
        return tuple(_build(args[0], sub, source, f"{key}[{i}]") for i, sub in enumerate(value))
    if origin is tuple and args and typing.get_origin(args[0]) is tuple:
        if not isinstance(value, list) or not value:
            raise _fail(source, key, "a non-empty list of lists", value)
        return tuple(_check_vector(v, meta, source, f"{key}[{i}]") for i, v in enumerate(value))
    if origin is tuple and args == (int, ...):
        if not isinstance(value, list):
            raise _fail(source, key, "a list of integers" + _range_text(meta), value)
        return tuple(
            _check_number(v, int, meta, source, f"{key}[{i}]") for i, v in enumerate(value)
        )
    if origin is tuple:
        return _check_vector(value, meta, source, key)
    if annotation is bool:
        if not isinstance(value, bool):
            raise _fail(source, key, "true or false", value)
        return value
    if annotation in (int, float):
        return _check_number(value, annotation, meta, source, key)
    if annotation is str:
        return _check_str(value, meta, source, key)
    raise TypeError(f"schema annotation {annotation!r} not supported")  # a bug in the schema


def _build(cls: type, table: Any, source: str, prefix: str) -> Any:
    where = prefix or "(top level)"
    if not isinstance(table, dict):
        raise _fail(source, where, "a table", table)
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if not f.metadata.get("internal")}
    for name in table:
        if name not in fields:
            key = f"{prefix}.{name}" if prefix else name
            close = difflib.get_close_matches(name, list(fields), n=1)
            hint = f"did you mean '{close[0]}'?" if close else ""
            allowed = "one of " + ", ".join(sorted(fields))
            raise _fail(source, key, f"a known key ({allowed})", name, hint or "unknown key")
    values = {}
    for name, spec in fields.items():
        key = f"{prefix}.{name}" if prefix else name
        if name not in table:
            if spec.default is _REQUIRED and spec.default_factory is _REQUIRED:
                raise _fail(source, key, f"a value ({spec.metadata['doc']})", _NOTHING)
            continue
        values[name] = _convert(hints[name], table[name], spec.metadata, source, key)
    return cls(**values)


def _cross_check(config: RigConfig) -> None:
    source = config.source
    for name, axis in config.axes.items():
        if axis.min_deg >= axis.max_deg:
            raise _fail(
                source, f"axes.{name}.max_deg", f"a value > min_deg ({axis.min_deg})", axis.max_deg
            )
    required = config.axis_names()
    for name in required:
        if name not in config.axes:
            raise _fail(
                source,
                f"axes.{name}",
                f"a table [axes.{name}] (a {config.rig.kind} has axes {', '.join(required)})",
                _NOTHING,
            )
    for name in config.axes:
        if name not in required:
            raise _fail(
                source,
                f"axes.{name}",
                f"one of the {config.rig.kind}'s axes ({', '.join(required)})",
                name,
            )
    for name, axis in config.axes.items():
        if axis.driver in ("dynamixel", "grbl") and not axis.port:
            raise _fail(
                source,
                f"axes.{name}.port",
                "a serial device path or 'emulator' for a hardware driver",
                _NOTHING,
            )
    safety = config.safety
    if safety.min_voltage_v >= safety.max_voltage_v:
        raise _fail(
            source,
            "safety.max_voltage_v",
            f"a value > safety.min_voltage_v ({safety.min_voltage_v})",
            safety.max_voltage_v,
        )
    cam = config.camera
    if cam.driver == "genicam" and cam.genicam is None:
        raise _fail(
            source, "camera.genicam", "a table [camera.genicam] (driver = 'genicam')", _NOTHING
        )
    if not 0 <= cam.cx < cam.width:
        raise _fail(source, "camera.cx", f"a value in [0, {cam.width})", cam.cx)
    if not 0 <= cam.cy < cam.height:
        raise _fail(source, "camera.cy", f"a value in [0, {cam.height})", cam.cy)
    if config.scanner is not None:
        scanner = config.scanner
        if scanner.dropout_end_deg < scanner.dropout_start_deg:
            raise _fail(
                source,
                "scanner.dropout_end_deg",
                f"a value >= dropout_start_deg ({scanner.dropout_start_deg})",
                scanner.dropout_end_deg,
            )
    if config.checks is not None:
        left, top, right, bottom = config.checks.roi
        if right <= left or bottom <= top:
            raise _fail(
                source, "checks.roi", "[left, top, right, bottom] with left < right and "
                "top < bottom (fractions of the image)", list(config.checks.roi),
            )  # fmt: skip
    _check_hdr(config)
    if config.is_simulated and config.sim is None:
        raise _fail(source, "sim", "a [sim] table (this rig has simulated devices)", _NOTHING)
    if config.sim is not None:
        spp = config.sim.samples_per_pixel
        if round(spp**0.5) ** 2 != spp:
            raise _fail(source, "sim.samples_per_pixel", "a square number (1, 4, 9, ...)", spp)
        from .sim._shapes import SHAPES

        if config.sim.object not in SHAPES:
            path = config.resolve_path(config.sim.object)
            if path.suffix.lower() != ".ply" or not path.is_file():
                names = ", ".join(f"'{name}'" for name in SHAPES)
                raise _fail(
                    source,
                    "sim.object",
                    f"one of {names} or the path of an existing .ply file",
                    config.sim.object,
                )
    plan = config.plan
    elevation = config.axes.get("elevation")
    if plan.min_elevation_deg is not None and plan.max_elevation_deg is not None:
        if plan.min_elevation_deg > plan.max_elevation_deg:
            raise _fail(
                source,
                "plan.max_elevation_deg",
                f"a value >= plan.min_elevation_deg ({plan.min_elevation_deg})",
                plan.max_elevation_deg,
            )
    if elevation is not None:
        for key in ("min_elevation_deg", "max_elevation_deg"):
            value = getattr(plan, key)
            if value is not None and not elevation.min_deg <= value <= elevation.max_deg:
                raise _fail(
                    source,
                    f"plan.{key}",
                    f"a value within the elevation axis limits "
                    f"[{elevation.min_deg}, {elevation.max_deg}]",
                    value,
                )


def _check_hdr(config: RigConfig) -> None:
    """The bracket and sensor tables' cross-checks (an odd bracket; an ideal sensor
    is raw)."""
    source = config.source
    bracket = config.camera.bracket
    if bracket is not None and bracket.count % 2 == 0:
        raise _fail(source, "camera.bracket.count", "an odd number (1, 3, 5, ...)", bracket.count)
    sensor = config.sim.sensor if config.sim is not None else None
    if sensor is not None and not sensor.saturate and not sensor.raw:
        raise _fail(source, "sim.sensor.saturate", "true unless raw = true", False)


def parse_rig(text: str, *, source: str = "<string>") -> RigConfig:
    """Parse and validate a rig description.

    Parameters
    ----------
    text : str
        TOML text.
    source : str
        File name used in error messages and to resolve relative paths.

    Returns
    -------
    RigConfig

    Raises
    ------
    RigError
        Naming the file, the dotted key, what was expected and what was found.
    """
    try:
        table = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise RigError(f"{source}: not valid TOML: {exc}", file=source) from None
    config = _build(RigConfig, table, source, "")
    config = dataclasses.replace(
        config, source=source, sha256="sha256:" + hashlib.sha256(text.encode()).hexdigest()
    )
    _cross_check(config)
    return config


def load_rig(path: str | Path) -> RigConfig:
    """Read and validate ``rigs/NAME.toml``; see :func:`parse_rig`."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise RigError(f"{path}: rig file not found", file=str(path)) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise RigError(f"{path}: cannot read rig file: {exc}", file=str(path)) from None
    return parse_rig(text, source=str(path))


# ---------------------------------------------------------------------------------------
# Reference documentation
# ---------------------------------------------------------------------------------------


def _describe_type(annotation: Any, meta: dict) -> str:
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if origin in (typing.Union, types.UnionType):
        parts = [_describe_type(a, meta) for a in args if a is not type(None)]
        return " or ".join(parts) + (" (optional)" if type(None) in args else "")
    if origin is tuple and args and typing.get_origin(args[0]) is tuple:
        return f"list of [{meta.get('length')} numbers]"
    if origin is tuple and args == (int, ...):
        return "[n integers]"
    if origin is tuple:
        return f"[{meta.get('length') or 'n'} numbers]"
    if meta.get("choices") and annotation is str:
        return " \\| ".join(f"`{c}`" for c in meta["choices"])
    return {float: "number", int: "integer", str: "string", bool: "bool"}.get(
        annotation, str(annotation)
    )


def rig_reference_markdown() -> str:
    """Markdown tables of every rig-file key, its type, default and meaning."""
    lines: list[str] = []

    def nested_target(annotation: Any) -> tuple[type | None, str]:
        origin = typing.get_origin(annotation)
        args = [a for a in typing.get_args(annotation) if a is not type(None)]
        if origin is dict and dataclasses.is_dataclass(args[1]):
            return args[1], "[{}.NAME]"
        if origin is tuple and args and dataclasses.is_dataclass(args[0]):
            return args[0], "[[{}]]"
        if origin in (typing.Union, types.UnionType) and dataclasses.is_dataclass(args[0]):
            return args[0], "[{}]"
        if dataclasses.is_dataclass(annotation):
            return annotation, "[{}]"
        return None, ""

    def table(cls: type, dotted: str, header: str) -> None:
        hints = typing.get_type_hints(cls)
        rows, nested = [], []
        for f in dataclasses.fields(cls):
            if f.metadata.get("internal"):
                continue
            annotation = hints[f.name]
            target, style = nested_target(annotation)
            if target is not None:
                name = f"{dotted}.{f.name}" if dotted else f.name
                nested.append((target, name, style.format(name)))
                continue
            meta = f.metadata
            if f.default is not _REQUIRED:
                default = f"`{f.default}`" if f.default is not None else "none"
            elif f.default_factory is not _REQUIRED:
                default = f"`{list(f.default_factory())}`"
            else:
                default = "required"
            unit = f" ({meta['unit']})" if meta.get("unit") else ""
            kind = _describe_type(annotation, meta) + _range_text(meta)
            rows.append(f"| `{f.name}` | {kind}{unit} | {default} | {meta['doc']} |")
        if rows:
            lines.extend(
                [f"`{header}`", "", "| key | type | default | meaning |", "|---|---|---|---|"]
            )
            lines.extend(rows)
            lines.append("")
        for target, name, sub_header in nested:
            table(target, name.replace(".NAME", ""), sub_header)

    table(RigConfig, "", "")
    return "\n".join(lines)
