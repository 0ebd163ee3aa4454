"""Spatially varying materials of the simulated world: solid procedural textures and a
Lambertian + GGX reflectance, evaluated exactly at any surface point.

A texture maps a point (object frame, metres) to diffuse albedo, a specular-strength map
and a roughness map; the rig file's ``specular`` and ``roughness`` scale those maps. The
``gold-paint`` texture imitates the paper's fish: dull paint with patches of glossy gold.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Material", "MaterialSample", "ggx_specular"]


@dataclass(frozen=True)
class MaterialSample:
    """Material values at n points.

    Attributes
    ----------
    albedo : (n, 3) float64
        Diffuse albedo in [0, 1], linear RGB.
    specular : (n,) float64
        Strength of the glossy lobe.
    roughness : (n,) float64
        GGX roughness (alpha = roughness**2).
    specular_tint : (n, 3) float64
        Colour of the glossy lobe.
    """

    albedo: np.ndarray
    specular: np.ndarray
    roughness: np.ndarray
    specular_tint: np.ndarray


def _waves(seed: int, count: int, frequency: float) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    directions = rng.normal(size=(count, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    freqs = directions * frequency * rng.uniform(0.7, 1.4, size=(count, 1))
    return freqs, rng.uniform(0, 2 * np.pi, size=count)


# Smooth band-limited "noise": a sum of plane waves with fixed random directions, cheap to
# evaluate exactly anywhere (no lattice, no interpolation).
_PAINT_WAVES = _waves(31, 9, 2 * np.pi * 2.2)
_MARBLE_WAVES = _waves(47, 6, 2 * np.pi * 3.0)
# Brush marks and flecks a few millimetres across: the fine detail that photo matching
# (SIFT) needs, as the paper's hand-painted fish had.
_FLECK_WAVES = _waves(53, 16, 2 * np.pi * 11.0)


def _noise(q: np.ndarray, waves: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    freqs, phases = waves
    return np.sin(q @ freqs.T + phases).sum(axis=1) / np.sqrt(len(phases) / 2.0)


def _smoothstep(edge0: float, edge1: float, x: np.ndarray) -> np.ndarray:
    t = np.clip((x - edge0) / (edge1 - edge0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


@dataclass(frozen=True)
class Material:
    """A material: texture name or constant albedo, with specular and roughness scales.

    Parameters
    ----------
    albedo : str or (3,) float
        ``"gold-paint"``, ``"checker"``, ``"marble"`` or a constant RGB albedo.
    specular, roughness : float
        Scales of the texture's specular and roughness maps.
    scale_m : float
        Size of the object; textures are defined on ``point / scale_m`` so the pattern
        follows the object's size.
    """

    albedo: str | tuple[float, float, float]
    specular: float
    roughness: float
    scale_m: float

    def sample(self, points: np.ndarray) -> MaterialSample:
        """Material at (n, 3) points (object frame, metres)."""
        n = len(points)
        q = points / self.scale_m
        ones = np.ones(n)
        white = np.ones((n, 3))
        if not isinstance(self.albedo, str):
            albedo = np.broadcast_to(np.asarray(self.albedo, float), (n, 3)).copy()
            spec_map, rough_map, tint = ones, ones, white
        elif self.albedo == "gold-paint":
            gold = _smoothstep(0.15, 0.45, _noise(q, _PAINT_WAVES))[:, None]
            fleck = 1.0 + 0.45 * np.tanh(1.2 * _noise(q, _FLECK_WAVES))[:, None]
            paint = (np.array([0.10, 0.18, 0.45]) + 0.05 * np.sin(9.0 * q[:, :1])) * fleck
            albedo = (1 - gold) * paint + gold * np.array([0.50, 0.36, 0.10]) * (0.5 + 0.5 * fleck)
            spec_map = 0.15 + 0.85 * gold[:, 0]
            rough_map = 1.6 - 0.9 * gold[:, 0]
            tint = (1 - gold) * white + gold * np.array([1.0, 0.78, 0.36])
        elif self.albedo == "checker":
            cells = np.floor(q * 8.0).astype(np.int64).sum(axis=1) % 2
            albedo = np.where(cells[:, None] == 1, [0.75, 0.72, 0.62], [0.18, 0.30, 0.22])
            spec_map, rough_map, tint = ones, ones, white
        elif self.albedo == "marble":
            vein = np.sin(
                2 * np.pi * (2.0 * q[:, 0] + 1.5 * q[:, 2]) + 2.5 * _noise(q, _MARBLE_WAVES)
            )
            t = (0.5 + 0.5 * vein)[:, None] ** 3
            albedo = (1 - t) * np.array([0.80, 0.77, 0.70]) + t * np.array([0.25, 0.24, 0.30])
            spec_map, rough_map, tint = ones, 1.0 + 0.5 * t[:, 0], white
        else:
            raise ValueError(f"unknown texture {self.albedo!r}")
        return MaterialSample(
            albedo=albedo,
            specular=self.specular * spec_map,
            roughness=np.clip(self.roughness * rough_map, 0.02, 1.0),
            specular_tint=tint,
        )


def ggx_specular(
    normals: np.ndarray, to_light: np.ndarray, to_viewer: np.ndarray, roughness: np.ndarray
) -> np.ndarray:
    """GGX microfacet lobe ``D * V`` (the BRDF's glossy term without colour), (n,) float64.

    Parameters
    ----------
    normals, to_light, to_viewer : (n, 3) float64
        Unit vectors.
    roughness : (n,) float64
        alpha = roughness**2.

    Notes
    -----
    Height-correlated Smith visibility ``V = G / (4 n.l n.v)``; ``n.v`` is clamped at 0 so
    the lobe stays finite and continuous for directions below the surface (which the
    surface light field is also defined on).
    """
    alpha2 = (roughness * roughness) ** 2
    half = to_light + to_viewer
    half /= np.maximum(np.linalg.norm(half, axis=1, keepdims=True), 1e-12)
    n_h = np.clip(np.einsum("ij,ij->i", normals, half), 0.0, 1.0)
    n_l = np.clip(np.einsum("ij,ij->i", normals, to_light), 0.0, 1.0)
    n_v = np.clip(np.einsum("ij,ij->i", normals, to_viewer), 0.0, 1.0)
    denom = n_h * n_h * (alpha2 - 1.0) + 1.0
    d = alpha2 / (np.pi * denom * denom)
    vis = 0.5 / np.maximum(
        n_l * np.sqrt(n_v * n_v * (1 - alpha2) + alpha2)
        + n_v * np.sqrt(n_l * n_l * (1 - alpha2) + alpha2),
        1e-12,
    )
    return d * vis
