"""The simulated camera: photographs the simulated world through an OpenCV camera model.

Rendering is ray casting with stratified supersampling: each pixel is split into a
k x k grid of strata with one jittered ray per stratum. Radiance is averaged in linear
light, scaled by the exposure, encoded to sRGB, given Gaussian noise in 8-bit levels and
quantised. The background is exactly black; a pixel that sees any surface never is.

With a sensor (``[sim.sensor]``, :mod:`rigs.sim._sensor`) the encoding is replaced by
sensor physics instead: exposure time, shot and read noise, a full well, an ADC and a
camera response; :meth:`SimCamera.shoot` then takes any exposure of a bracket.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from .._camera import CameraIntrinsics
from .._color import linear_to_srgb
from ._world import World

__all__ = ["RenderResult", "SimCamera", "camera_rays", "encode_photo"]


@dataclass(frozen=True)
class RenderResult:
    """A linear render.

    Attributes
    ----------
    radiance : (h, w, 3) float64
        Mean linear radiance over each pixel's samples (0 for background samples).
    coverage : (h, w) float64
        Fraction of each pixel's samples that hit a surface.
    object_coverage : (h, w) float64
        Fraction that hit the object (not the platform).
    """

    radiance: np.ndarray
    coverage: np.ndarray
    object_coverage: np.ndarray


@lru_cache(maxsize=8)
def _cached_rays(
    intrinsics: CameraIntrinsics, samples_per_pixel: int, seed: int | None
) -> np.ndarray:
    return camera_rays(intrinsics, samples_per_pixel, seed=seed)


def camera_rays(
    intrinsics: CameraIntrinsics, samples_per_pixel: int, *, seed: int | None = 0
) -> np.ndarray:
    """Unit ray directions in the camera frame, stratified over each pixel.

    Parameters
    ----------
    intrinsics : CameraIntrinsics
    samples_per_pixel : int
        A square number k * k.
    seed : int or None
        Seed of the jitter within strata; ``None`` puts every sample at its stratum's
        centre (with one sample: the pixel centre, exactly).

    Returns
    -------
    (h, w, s, 3) float64
    """
    k = int(round(samples_per_pixel**0.5))
    if k * k != samples_per_pixel:
        raise ValueError(f"samples_per_pixel must be a square number, got {samples_per_pixel}")
    h, w = intrinsics.height, intrinsics.width
    strata = np.stack(np.meshgrid(np.arange(k), np.arange(k), indexing="xy"), -1).reshape(-1, 2)
    if seed is None:
        jitter = np.full((h, w, k * k, 2), 0.5)
    else:
        jitter = np.random.default_rng(seed).random((h, w, k * k, 2))
    offsets = (strata[None, None] + jitter) / k - 0.5  # in [-0.5, 0.5) pixels
    v, u = np.mgrid[0:h, 0:w]
    pixels = np.stack([u, v], -1)[:, :, None, :] + offsets
    return intrinsics.pixel_rays(pixels.reshape(-1, 2)).reshape(h, w, k * k, 3)


class SimCamera:
    """Photographs a :class:`World` from given poses.

    Parameters
    ----------
    world : World
    intrinsics : CameraIntrinsics
    samples_per_pixel : int
        Stratified samples per pixel (square number).
    noise_sigma : float
        Gaussian noise, in 8-bit levels, added to the sRGB value before quantisation.
    exposure : float
        Linear scale from radiance to pixel value.
    seed : int
        Seed of the sample jitter and, with the shot index, of the noise.
    sensor : rigs.SimSensorConfig, optional
        Sensor physics (:mod:`rigs.sim._sensor`); ``noise_sigma`` is then unused.
    """

    def __init__(
        self,
        world: World,
        intrinsics: CameraIntrinsics,
        *,
        samples_per_pixel: int = 4,
        noise_sigma: float = 1.0,
        exposure: float = 1.0,
        seed: int = 0,
        sensor=None,
    ):
        self.sensor = sensor
        self._last_render: tuple[bytes, RenderResult] | None = None
        self.world = world
        self.intrinsics = intrinsics
        self.samples_per_pixel = samples_per_pixel
        self.noise_sigma = noise_sigma
        self.exposure = exposure
        self.seed = seed

    def render_linear(
        self, world_from_cam: np.ndarray, *, pixel_centres: bool = False
    ) -> RenderResult:
        """Render mean linear radiance per pixel.

        Parameters
        ----------
        world_from_cam : (4, 4) float64
            Camera pose.
        pixel_centres : bool
            One ray through each pixel centre, no jitter (the exactness reference).
        """
        if pixel_centres:
            rays_cam = _cached_rays(self.intrinsics, 1, None)
        else:
            rays_cam = _cached_rays(self.intrinsics, self.samples_per_pixel, self.seed)
        h, w, s, _ = rays_cam.shape
        directions = rays_cam.reshape(-1, 3) @ world_from_cam[:3, :3].T
        origins = np.broadcast_to(world_from_cam[:3, 3], directions.shape)
        hits = self.world.cast_rays(origins, directions)
        radiance = self.world.shade(hits.geometry_ids, hits.primitive_ids, hits.points, -directions)
        return RenderResult(
            radiance=radiance.reshape(h, w, s, 3).mean(axis=2),
            coverage=hits.hit.reshape(h, w, s).mean(axis=2),
            object_coverage=(hits.geometry_ids == 0).reshape(h, w, s).mean(axis=2),
        )

    def photograph(self, world_from_cam: np.ndarray, *, shot_index: int) -> np.ndarray:
        """An 8-bit sRGB photo, (h, w, 3) uint8 in RGB order.

        The noise is seeded by ``(seed, shot_index)`` so a retaken shot is identical.
        """
        render = self.render_linear(world_from_cam)
        return encode_photo(
            render,
            exposure=self.exposure,
            noise_sigma=self.noise_sigma,
            rng=np.random.default_rng([self.seed, 5, shot_index]),
        )

    def shoot(
        self, world_from_cam: np.ndarray, *, shot_index: int, exposure_stops: float = 0.0
    ) -> tuple[np.ndarray, dict]:
        """A photo at ``exposure_stops`` from the locked exposure, and its metadata.

        The render of the last pose is kept, so a bracket renders its pose once; the
        noise is seeded by ``(seed, shot_index, exposure_stops)``, so a retaken shot is
        identical. Without a sensor the exposure scales the sRGB encoding's input.

        Returns
        -------
        image : (h, w, 3) uint8 or uint16 (a raw sensor)
        metadata : dict
            ``exposure_stops``; with a sensor also ``encoding``, ``exposure_s`` and, raw,
            ``white_level``.
        """
        key = np.asarray(world_from_cam, np.float64).tobytes()
        if self._last_render is None or self._last_render[0] != key:
            self._last_render = (key, self.render_linear(world_from_cam))
        render = self._last_render[1]
        code = int(round(float(exposure_stops) * 1000)) + 100_000
        if self.sensor is None:
            image = encode_photo(
                render,
                exposure=self.exposure * 2.0**exposure_stops,
                noise_sigma=self.noise_sigma,
                rng=np.random.default_rng([self.seed, 5, shot_index, code]),
            )
            return image, {"exposure_stops": float(exposure_stops)}
        from ._sensor import expose

        rng = np.random.default_rng([self.seed, 6, shot_index, code])
        return expose(render, self.sensor, exposure=self.exposure, stops=exposure_stops, rng=rng)

    def project(self, world_from_cam: np.ndarray, points_world: np.ndarray) -> np.ndarray:
        """Pixels (n, 2) of world points seen from ``world_from_cam``."""
        cam_from_world_r = world_from_cam[:3, :3].T
        points_cam = (points_world - world_from_cam[:3, 3]) @ cam_from_world_r.T
        return self.intrinsics.project(points_cam)


def encode_photo(
    render: RenderResult, *, exposure: float, noise_sigma: float, rng: np.random.Generator
) -> np.ndarray:
    """Linear render to an 8-bit sRGB photo with noise; background stays exactly 0.

    Returns
    -------
    (h, w, 3) uint8
    """
    levels = linear_to_srgb(render.radiance * exposure) * 255.0
    if noise_sigma > 0:
        levels = levels + rng.normal(0.0, noise_sigma, size=levels.shape)
    covered = render.coverage > 0
    # Object pixels are never black, so black means "background" to every later stage.
    low = np.where(covered, 1.0, 0.0)[..., None]
    high = np.where(covered, 255.0, 0.0)[..., None]
    return np.clip(np.rint(levels), low, high).astype(np.uint8)
