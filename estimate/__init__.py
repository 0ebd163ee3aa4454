"""Appearance: data lumispheres, pointwise fairing, function quantization, principal
function analysis and a hybrid of the two (Wood et al. 2000, Sec. 4 and 7)."""

from ._compress import (
    Codebook,
    Prototypes,
    SubspaceCodebook,
    hybrid,
    principal_functions,
    project_codebook,
    project_hybrid,
    project_prototypes,
    quantize,
)
from ._config import DEFAULT_CODEWORDS, DEFAULT_DIFFUSE_RMS, DEFAULT_LAMBDA, PRESETS, EstimateConfig
from ._data import DataLumispheres, median_and_reflect
from ._evaluate import evaluate_faired, evaluate_fq, evaluate_hybrid, evaluate_pfa
from ._fairing import dist_energy, energy, fair, thin_energy
from ._field import METHODS, PER_POINT_ARRAYS, SurfaceLightField, encode_unit, read_slf_npz, reflect
from ._gather import GatherStats, PhotoError, depth_images, gather, load_photo
from ._grid import (
    GridPoints,
    child_corner_bary,
    face_lattice,
    finest_face_parameters,
    grid_points,
    grid_weights,
    locate_finest,
    texel_of,
)
from ._heldout import HeldoutScore, heldout_photos, interior_mask, score_heldout
from ._lumisphere import (
    EstimateError,
    LumisphereBasis,
    direction_from_octahedron,
    octahedron_from_direction,
)
from ._photograph import PHOTOGRAPH, read_photograph, write_photograph
from ._stages import run_estimate, scene_occluders
from ._views import ViewRenderer, blend_grid_points, psnr_db, to_srgb8

__all__ = [
    "HeldoutScore",
    "heldout_photos",
    "score_heldout",
    "DEFAULT_CODEWORDS",
    "DEFAULT_DIFFUSE_RMS",
    "DEFAULT_LAMBDA",
    "PRESETS",
    "EstimateConfig",
    "PER_POINT_ARRAYS",
    "PHOTOGRAPH",
    "blend_grid_points",
    "child_corner_bary",
    "encode_unit",
    "face_lattice",
    "finest_face_parameters",
    "interior_mask",
    "locate_finest",
    "read_photograph",
    "scene_occluders",
    "to_srgb8",
    "write_photograph",
    "METHODS",
    "Codebook",
    "DataLumispheres",
    "EstimateError",
    "GatherStats",
    "GridPoints",
    "LumisphereBasis",
    "PhotoError",
    "Prototypes",
    "SubspaceCodebook",
    "SurfaceLightField",
    "ViewRenderer",
    "depth_images",
    "direction_from_octahedron",
    "dist_energy",
    "energy",
    "evaluate_faired",
    "evaluate_fq",
    "evaluate_hybrid",
    "evaluate_pfa",
    "fair",
    "gather",
    "grid_points",
    "grid_weights",
    "hybrid",
    "load_photo",
    "median_and_reflect",
    "octahedron_from_direction",
    "principal_functions",
    "project_codebook",
    "project_hybrid",
    "project_prototypes",
    "psnr_db",
    "quantize",
    "read_slf_npz",
    "reflect",
    "run_estimate",
    "texel_of",
    "thin_energy",
]
