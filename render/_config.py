"""The render and edit stages' settings (``rigs.config``): what to render, and how to
edit a light field into a new run."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

from rigs.config import check, is_int, is_real, setting

from ._scene import RenderError

__all__ = ["EditConfig", "RenderConfig", "ViewerConfig"]


def _numbers(text: str, count: tuple[int, ...], what: str) -> tuple[float, ...]:
    try:
        values = tuple(float(part) for part in text.split(","))
    except ValueError:
        raise ValueError(f"expected {what}, found {text!r}") from None
    if len(values) not in count:
        raise ValueError(f"expected {what}, found {text!r}")
    return values


def _view(text: str) -> tuple[float, ...]:
    return _numbers(text, (2, 3), "AZ,EL[,DIST] (degrees, degrees, metres)")


def _angles(text: str) -> tuple[float, ...]:
    return _numbers(text, (3,), "AX,AY,AZ (degrees)")


def _size(text: str) -> tuple[int, int]:
    parts = text.lower().split("x")
    try:
        width, height = (int(p) for p in parts)
    except ValueError:
        raise ValueError(f"expected WxH, found {text!r}") from None
    return width, height


@dataclass(frozen=True)
class RenderConfig:
    """What ``render`` draws: photo poses, azimuth/elevation views, an orbit.

    With none of ``cameras``, ``views`` and ``orbit``, ``heldout`` is set: the report's
    held-out photos are rendered.
    """

    error: ClassVar[type] = RenderError

    slf: str | None = setting(
        None, "the light field, estimate/RUN/slf.npz (default: the newest)", metavar="RUN"
    )
    cameras: tuple[int, ...] = setting(
        (), "a photo's pose (repeatable): its render and a photo | render | difference sheet",
        flag="--camera", metavar="SHOT", repeat=True,
    )  # fmt: skip
    heldout: bool = setting(
        False, "every held-out photo of the estimate's report (the default when nothing "
        "else is asked for)",
    )  # fmt: skip
    views: tuple[tuple[float, ...], ...] = setting(
        (), "a view from azimuth and elevation (degrees) at a distance (metres; default the "
        "photos' median), repeatable", flag="--view", metavar="AZ,EL[,DIST]", parse=_view,
        repeat=True,
    )  # fmt: skip
    orbit: int = setting(0, "frames of an orbit around the object", metavar="N")
    elevation_deg: float = setting(20.0, "the orbit's elevation", aliases=("--elevation",))
    size: tuple[int, int] | None = setting(
        None, "image size (default the photos')", metavar="WxH", parse=_size
    )
    video: str | None = setting(
        None, "the orbit as an mp4 video (OpenCV, mp4v)", metavar="FILE.mp4"
    )
    fps: float = setting(30.0, "the video's frame rate (frames per second)")
    lod: bool = setting(
        False, "view-dependent level of detail (Sec. 5.2) for views and the orbit (photo "
        "poses stay on the uniform finest mesh, so their PSNR is the report's)",
    )  # fmt: skip
    lod_tolerance_px: float = setting(
        0.5, "level-of-detail screen-space error tolerance (0.4 of it at the silhouette)",
        aliases=("--lod-tolerance",), metavar="PX",
    )  # fmt: skip

    def __post_init__(self) -> None:
        object.__setattr__(self, "cameras", tuple(int(k) for k in self.cameras))
        object.__setattr__(self, "views", tuple(tuple(map(float, v)) for v in self.views))
        if not (self.cameras or self.views or self.orbit):
            object.__setattr__(self, "heldout", True)
        check(self, all(len(v) in (2, 3) for v in self.views), "views",
              "(azimuth, elevation[, distance]) per view")  # fmt: skip
        check(self, is_int(self.orbit, 0), "orbit",
              "a frame count >= 0")  # fmt: skip
        size = self.size
        check(self, size is None or (len(size) == 2 and all(8 <= s <= 8192 for s in size)),
              "size", "8 to 8192 pixels a side")  # fmt: skip
        check(self, is_real(self.fps) and self.fps > 0, "fps", "a frame rate > 0")
        check(self, is_real(self.lod_tolerance_px) and self.lod_tolerance_px > 0,
              "lod_tolerance_px", "a tolerance > 0 pixels")  # fmt: skip
        check(self, self.video is None or self.orbit > 0, "video",
              "an orbit of N > 0 frames (the video's frames)")  # fmt: skip
        check(self, self.video is None or str(self.video).lower().endswith(".mp4"), "video",
              "a .mp4 file")  # fmt: skip

    def manifest_settings(self) -> dict:
        """What the manifest compares (the view request; the run is named apart)."""
        from dataclasses import asdict

        values = asdict(self)
        del values["slf"]
        return values


@dataclass(frozen=True)
class ViewerConfig:
    """``slf-view``'s settings: which light field, where to serve it, or where to export it."""

    error: ClassVar[type] = RenderError

    slf: str | None = setting(
        None, "the light field, estimate/RUN/slf.npz (default: the newest)", metavar="RUN"
    )
    port: int = setting(8000, "the port on 127.0.0.1 (0: any free one)")
    export: str | None = setting(
        None, "write the page, its scripts, slf.json and the run's photograph.slf into DIR "
        "(for any static web server) and exit", metavar="DIR",
    )  # fmt: skip
    open_browser: bool = setting(True, "open the page in the default browser")

    def __post_init__(self) -> None:
        port = self.port
        check(self, is_int(port, 0, 65535), "port",
              "a port from 0 to 65535")  # fmt: skip


DEFORMATIONS = ("bend", "twist")


@dataclass(frozen=True)
class EditConfig:
    """An edit of a light field into a new run (Wood et al. 2000, Sec. 6); the source
    run is never changed."""

    error: ClassVar[type] = RenderError

    slf: str | None = setting(
        None, "the light field, estimate/RUN/slf.npz (default: the newest)", metavar="RUN"
    )
    bias: float | None = setting(
        None, "Perlin bias of the view-dependent part, 0 < B < 1 (0.5: none)", metavar="B"
    )
    rotate_environment_deg: tuple[float, ...] | None = setting(
        None, "rotate the environment about the world's x, y and z axes",
        aliases=("--rotate-environment",), metavar="AX,AY,AZ", parse=_angles,
    )  # fmt: skip
    relight_median: bool = setting(
        True, "with a rotated environment: relight the medians by a fitted irradiance of "
        "the normal (off: leave them as photographed, the paper's edit)",
        aliases=("!--keep-median",),
    )  # fmt: skip
    match_normals: bool = setting(
        False, "with a rotated environment, for an object of one material: each point "
        "takes the view-dependent part of the point whose normal is nearest R^T n",
    )  # fmt: skip
    deform: str | None = setting(
        None, "bend or twist the geometry by K degrees over the object's height (z up)",
        metavar="bend:K|twist:K",
    )  # fmt: skip

    def __post_init__(self) -> None:
        b = self.bias
        check(self, b is None or (is_real(b) and 0 < b < 1), "bias", "0 < B < 1")
        r = self.rotate_environment_deg
        check(self, r is None or (len(r) == 3 and all(is_real(a) for a in r)),
              "rotate_environment_deg", "three angles (degrees)")  # fmt: skip
        if r is not None:
            object.__setattr__(self, "rotate_environment_deg", tuple(float(a) for a in r))
        if b is None and r is None and self.deform is None:
            raise RenderError(
                "nothing to do: expected an edit (a bias, a rotated environment or a "
                "deformation), found none"
            )
        check(self, not self.match_normals or r is not None, "match_normals",
              "a rotated environment to match the normals under", "no rotation")  # fmt: skip
        _ = self.deformation  # a bad one raises here, not when the edit runs

    @property
    def deformation(self) -> tuple[str, float] | None:
        """``deform`` as (kind, degrees), or None."""
        if self.deform is None:
            return None
        kind, _, amount = str(self.deform).partition(":")
        try:
            degrees = float(amount)
        except ValueError:
            degrees = float("nan")
        check(self, kind in DEFORMATIONS and math.isfinite(degrees), "deform",
              "bend:K or twist:K (K in degrees)")  # fmt: skip
        return kind, degrees
