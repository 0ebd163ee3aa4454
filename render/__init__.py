"""Viewing a surface light field: the two-pass renderer (Wood et al. 2000, Sec. 5.1)
and the ``slf-render`` command."""

from ._config import EditConfig, RenderConfig
from ._raster import BACKGROUND, OCCLUDER, Fragments, camera_rays, rasterize
from ._scene import Frame, RenderError, SlfScene, subdivision_faces

__all__ = [
    "EditConfig",
    "RenderConfig",
    "run_edit",
    "run_render",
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


def __getattr__(name: str):
    # The stages load the estimate package; the renderer alone does not need it.
    if name == "run_render":
        from ._views import run_render

        return run_render
    if name == "run_edit":
        from ._edit import run_edit

        return run_edit
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
