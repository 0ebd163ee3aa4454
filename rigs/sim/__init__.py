"""The simulated world and the simulated twins of the rig's devices."""

from ._axis import SimAxis, VirtualClock, WallClock, move_distance, move_duration_s
from ._board import render_board_photo
from ._build import SimTruth, build_world, intrinsics_from_config, sample_truth
from ._camera import RenderResult, SimCamera, camera_rays, encode_photo
from ._material import Material, MaterialSample, ggx_specular
from ._scanner import RangeScan, SimRangeScanner, scanner_rays
from ._shapes import geodesic_sphere, make_shape, normalize_mesh, vertex_normals
from ._world import OBJECT_ID, PLATFORM_ID, Light, SurfaceHits, World

__all__ = [
    "OBJECT_ID",
    "PLATFORM_ID",
    "Light",
    "Material",
    "MaterialSample",
    "RangeScan",
    "RenderResult",
    "SimAxis",
    "SimCamera",
    "SimRangeScanner",
    "SimTruth",
    "SurfaceHits",
    "VirtualClock",
    "WallClock",
    "World",
    "build_world",
    "camera_rays",
    "encode_photo",
    "geodesic_sphere",
    "ggx_specular",
    "intrinsics_from_config",
    "make_shape",
    "render_board_photo",
    "move_distance",
    "move_duration_s",
    "normalize_mesh",
    "sample_truth",
    "scanner_rays",
    "vertex_normals",
]
