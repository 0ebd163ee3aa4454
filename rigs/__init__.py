"""Hardware: device protocols, drivers, their simulated twins and rig description files."""

from ._arrays import unique_edges, unique_pairs
from ._camera import CameraIntrinsics
from ._color import linear_to_srgb, srgb_to_linear
from ._config import (
    AxisConfig,
    CameraConfig,
    KinematicsConfig,
    LightConfig,
    MaterialConfig,
    PlanConfig,
    RigConfig,
    RigInfo,
    SafetyConfig,
    ScannerConfig,
    SimConfig,
    SimErrorsConfig,
    SimFaultsConfig,
    load_rig,
    parse_rig,
    rig_reference_markdown,
)
from ._errors import RigError, SlfError
from ._image import ImageError, decode_image, read_image
from ._kinematics import RigKinematics
from ._transforms import (
    invert_transform,
    make_transform,
    rot_x,
    rot_y,
    rot_z,
    rotation_angle_deg,
    rotation_from_rpy,
    transform_points,
)

# Loaded on first use (PEP 562): the PLY codec compiles with numba and the device layer
# pulls in the drivers, which a rig file check or a plan does not need.
_LAZY = {
    "PlyData": "._ply", "PlyError": "._ply", "encode_ply": "._ply", "read_mesh": "._ply",
    "read_ply": "._ply", "RigDevices": "._devices", "open_rig": "._devices",
}  # fmt: skip


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name], __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "PlyData",
    "PlyError",
    "RigDevices",
    "RigKinematics",
    "decode_image",
    "encode_ply",
    "linear_to_srgb",
    "open_rig",
    "read_image",
    "read_mesh",
    "read_ply",
    "srgb_to_linear",
    "unique_edges",
    "unique_pairs",
    "AxisConfig",
    "CameraConfig",
    "CameraIntrinsics",
    "ImageError",
    "KinematicsConfig",
    "LightConfig",
    "MaterialConfig",
    "PlanConfig",
    "RigConfig",
    "RigError",
    "RigInfo",
    "SafetyConfig",
    "ScannerConfig",
    "SimConfig",
    "SimErrorsConfig",
    "SimFaultsConfig",
    "SlfError",
    "invert_transform",
    "load_rig",
    "make_transform",
    "parse_rig",
    "rig_reference_markdown",
    "rot_x",
    "rot_y",
    "rot_z",
    "rotation_angle_deg",
    "rotation_from_rpy",
    "transform_points",
]
