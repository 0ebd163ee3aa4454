"""OpenCV pinhole camera with Brown-Conrady distortion (k1, k2, p1, p2, k3).

Conventions (DESIGN.md section 5): the camera looks down +z with y down and x right;
pixel centres sit at integer coordinates, so pixel (0, 0) spans [-0.5, 0.5] in u and v.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field

import numpy as np

__all__ = ["CameraIntrinsics"]


@dataclass(frozen=True)
class CameraIntrinsics:
    """Intrinsics of an OpenCV camera.

    Parameters
    ----------
    width, height : int
        Image size in pixels.
    fx, fy : float
        Focal lengths in pixels.
    cx, cy : float
        Principal point in pixels (pixel centres at integers).
    dist : tuple of 5 float
        Distortion ``(k1, k2, p1, p2, k3)`` as in ``cv2.projectPoints``.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    dist: tuple[float, float, float, float, float] = field(default=(0.0, 0.0, 0.0, 0.0, 0.0))

    @property
    def matrix(self) -> np.ndarray:
        """(3, 3) float64 camera matrix K."""
        return np.array(
            [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=np.float64
        )

    def to_json(self) -> dict:
        """The ``intrinsics`` object of ``cameras.json``."""
        return {
            "width": self.width,
            "height": self.height,
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
            "dist": list(self.dist),
        }

    @classmethod
    def from_json(cls, obj: dict, source: str = "intrinsics") -> CameraIntrinsics:
        """Inverse of :meth:`to_json`, checked.

        Raises
        ------
        ValueError
            ``"{source}: {field}: expected ..., found ..."`` for a missing field, a size
            that is not a positive integer, a focal length that is not finite and
            positive, a principal point or distortion coefficient that is not finite
            (a NaN would otherwise put every projection off the image, silently).
        """
        if not isinstance(obj, dict):
            raise ValueError(f"{source}: expected an object, found {type(obj).__name__}")
        missing = [k for k in ("width", "height", "fx", "fy", "cx", "cy", "dist") if k not in obj]
        if missing:
            raise ValueError(f"{source}: expected fields {', '.join(missing)}, not found")

        def number(key, value):
            if isinstance(value, bool) or not isinstance(value, numbers.Real):
                raise ValueError(f"{source}: {key}: expected a number, found {value!r}")
            if not math.isfinite(value):
                raise ValueError(f"{source}: {key}: expected a finite number, found {value}")
            return float(value)

        size = {}
        for key in ("width", "height"):
            value = obj[key]
            if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 1:
                raise ValueError(f"{source}: {key}: expected a positive integer, found {value!r}")
            size[key] = int(value)
        focal = {k: number(k, obj[k]) for k in ("fx", "fy")}
        for key, value in focal.items():
            if value <= 0:
                raise ValueError(f"{source}: {key}: expected > 0 pixels, found {value}")
        dist = obj["dist"]
        if not isinstance(dist, list | tuple) or len(dist) != 5:
            raise ValueError(f"{source}: dist: expected 5 coefficients, found {dist!r}")
        return cls(
            width=size["width"],
            height=size["height"],
            fx=focal["fx"],
            fy=focal["fy"],
            cx=number("cx", obj["cx"]),
            cy=number("cy", obj["cy"]),
            dist=tuple(number(f"dist[{i}]", d) for i, d in enumerate(dist)),
        )

    # -- forward model -------------------------------------------------------------------

    def distort(self, xy_normalized: np.ndarray) -> np.ndarray:
        """Apply lens distortion to normalised image coordinates.

        Parameters
        ----------
        xy_normalized : (n, 2) float64
            Undistorted coordinates ``(x/z, y/z)``.

        Returns
        -------
        (n, 2) float64
            Distorted normalised coordinates.
        """
        k1, k2, p1, p2, k3 = self.dist
        x = xy_normalized[..., 0]
        y = xy_normalized[..., 1]
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
        return np.stack([xd, yd], axis=-1)

    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """Project points given in the camera frame to pixels.

        Parameters
        ----------
        points_cam : (n, 3) float64, metres
            Points in the camera frame; ``z`` must be positive for a meaningful result.

        Returns
        -------
        (n, 2) float64, pixels
            ``(u, v)`` with pixel centres at integers; agrees with ``cv2.projectPoints``.
        """
        points_cam = np.asarray(points_cam, dtype=np.float64)
        xy = points_cam[..., :2] / points_cam[..., 2:3]
        xd = self.distort(xy)
        u = self.fx * xd[..., 0] + self.cx
        v = self.fy * xd[..., 1] + self.cy
        return np.stack([u, v], axis=-1)

    # -- inverse model -------------------------------------------------------------------

    def undistort(
        self, xy_distorted: np.ndarray, *, max_iterations: int = 20, tolerance: float = 1e-14
    ) -> np.ndarray:
        """Invert :meth:`distort` by Newton's method.

        Parameters
        ----------
        xy_distorted : (n, 2) float64
            Distorted normalised coordinates.

        Returns
        -------
        (n, 2) float64
            Undistorted normalised coordinates, accurate to about 1e-12 (far below
            1e-6 px) wherever the distortion is invertible, i.e. inside the image of
            any sane lens.

        Notes
        -----
        ``cv2.undistortPoints`` runs a fixed small number of fixed-point iterations and
        can leave errors of 1e-3 px at the image corners; the simulated camera needs its
        rays to re-project onto their pixels to 1e-6 px, hence Newton with the exact
        2x2 Jacobian.
        """
        k1, k2, p1, p2, k3 = self.dist
        target = np.asarray(xy_distorted, dtype=np.float64)
        xy = target.copy()
        if not any(self.dist):
            return xy
        for _ in range(max_iterations):
            x = xy[..., 0]
            y = xy[..., 1]
            r2 = x * x + y * y
            radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            dradial = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)  # d radial / d r2
            fx_ = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x) - target[..., 0]
            fy_ = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y - target[..., 1]
            j11 = radial + 2.0 * x * x * dradial + 2.0 * p1 * y + 6.0 * p2 * x
            j12 = 2.0 * x * y * dradial + 2.0 * p1 * x + 2.0 * p2 * y
            j21 = 2.0 * x * y * dradial + 2.0 * p1 * x + 2.0 * p2 * y
            j22 = radial + 2.0 * y * y * dradial + 6.0 * p1 * y + 2.0 * p2 * x
            det = j11 * j22 - j12 * j21
            dx = (j22 * fx_ - j12 * fy_) / det
            dy = (j11 * fy_ - j21 * fx_) / det
            xy[..., 0] -= dx
            xy[..., 1] -= dy
            if (
                np.max(np.abs(dx), initial=0.0) < tolerance
                and np.max(np.abs(dy), initial=0.0) < tolerance
            ):
                break
        return xy

    def pixel_rays(self, pixels: np.ndarray) -> np.ndarray:
        """Unit ray directions in the camera frame through the given pixels.

        Parameters
        ----------
        pixels : (n, 2) float64
            ``(u, v)`` pixel coordinates (centres at integers; fractions allowed).

        Returns
        -------
        (n, 3) float64
            Unit directions with positive ``z``; ``project(t * ray) == pixel``.
        """
        pixels = np.asarray(pixels, dtype=np.float64)
        xd = np.stack(
            [(pixels[..., 0] - self.cx) / self.fx, (pixels[..., 1] - self.cy) / self.fy], axis=-1
        )
        xy = self.undistort(xd)
        rays = np.concatenate([xy, np.ones(xy.shape[:-1] + (1,))], axis=-1)
        return rays / np.linalg.norm(rays, axis=-1, keepdims=True)
