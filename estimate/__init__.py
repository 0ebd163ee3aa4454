"""Appearance: data lumispheres, pointwise fairing, function quantization, principal
function analysis and a hybrid of the two (Wood et al. 2000, Sec. 4 and 7)."""

from ._field import METHODS, SurfaceLightField, read_slf_npz, reflect
from ._fit import (
    Codebook,
    DataLumispheres,
    Prototypes,
    SubspaceCodebook,
    dist_energy,
    energy,
    evaluate_faired,
    evaluate_fq,
    evaluate_hybrid,
    evaluate_pfa,
    fair,
    hybrid,
    median_and_reflect,
    principal_functions,
    project_codebook,
    project_hybrid,
    project_prototypes,
    quantize,
    thin_energy,
)
from ._gather import GatherStats, PhotoError, depth_images, gather, load_photo
from ._grid import GridPoints, grid_points, grid_weights, texel_of
from ._lumisphere import (
    EstimateError,
    LumisphereBasis,
    direction_from_octahedron,
    octahedron_from_direction,
)
from ._stages import run_estimate
from ._views import ViewRenderer, psnr_db

__all__ = [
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
