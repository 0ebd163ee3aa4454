"""Geometry: range-scan registration, volumetric merge, base mesh, photo-to-mesh poses."""

from ._camera_file import CameraSet, heldout_positions, read_cameras
from ._config import BasemeshConfig, CamerasConfig, MergeConfig, PhotoMeshConfig, RegisterConfig
from ._errors import ReconstructError
from ._merge import MergeResult, merge_scans, range_surface
from ._mesh import (
    SubdivisionMesh,
    build_base_mesh,
    clean_mesh,
    read_subdivision_npz,
    vertex_normals,
)
from ._photo_mesh import silhouette
from ._register import PreparedScan, RegistrationOptions, ScanPose, prepare_scan, register_scans
from ._scans import (
    DEFAULT_SMOOTH_CELLS,
    RangeGrid,
    grid_normals,
    load_scans,
    sample_weights,
    sight_directions,
    smooth_ranges,
)
from ._solve import CamerasSolution, solve_cameras
from ._stages import (
    BASE,
    MERGED,
    REGISTRATION,
    SUBDIV,
    run_basemesh,
    run_cameras,
    run_merge,
    run_photo_mesh,
    run_register,
)

__all__ = [
    "CamerasSolution",
    "solve_cameras",
    "BasemeshConfig",
    "CamerasConfig",
    "MergeConfig",
    "RegisterConfig",
    "CameraSet",
    "heldout_positions",
    "read_cameras",
    "vertex_normals",
    "BASE",
    "SUBDIV",
    "SubdivisionMesh",
    "build_base_mesh",
    "read_subdivision_npz",
    "run_basemesh",
    "silhouette",
    "run_cameras",
    "run_photo_mesh",
    "PhotoMeshConfig",
    "MERGED",
    "REGISTRATION",
    "MergeResult",
    "clean_mesh",
    "merge_scans",
    "range_surface",
    "run_merge",
    "run_register",
    "PreparedScan",
    "RangeGrid",
    "ReconstructError",
    "RegistrationOptions",
    "ScanPose",
    "grid_normals",
    "load_scans",
    "prepare_scan",
    "register_scans",
    "sample_weights",
    "sight_directions",
    "smooth_ranges",
    "DEFAULT_SMOOTH_CELLS",
]
