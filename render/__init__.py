"""Viewing a surface light field: the two-pass renderer (Wood et al. 2000, Sec. 5.1)
and the ``slf-render`` command."""

from ._raster import BACKGROUND, OCCLUDER, Fragments, camera_rays, rasterize
from ._scene import Frame, RenderError, SlfScene, subdivision_faces

__all__ = [
    "BACKGROUND",
    "OCCLUDER",
    "Frame",
    "Fragments",
    "RenderError",
    "SlfScene",
    "camera_rays",
    "rasterize",
    "subdivision_faces",
]
