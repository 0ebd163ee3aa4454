"""Synthetic range grids of surfaces whose symmetries are known exactly.

Each scan is an orthographic height-field scan (lines of sight along the world's +z) of
a window of the surface ``z = f(x, y)``, 48 x 48 samples 0.8 mm apart, windows 8 mm
apart so that neighbours overlap by some 80 %; scanner frames are turned by 8 degrees
about random axes, priors are off the truth by 1 degree and about 1.7 mm, range noise
is 0.05 mm along the line of sight. ``unit`` scales every length (1000: millimetres).
"""

from __future__ import annotations

import numpy as np

from reconstruct import RangeGrid

SPHERE_R = 0.08
CYLINDER_R = 0.05


def rotation(axis, degrees: float) -> np.ndarray:
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    a = np.radians(degrees)
    return np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * (k @ k)


def rigid(r: np.ndarray, t) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = r, t
    return m


def height(kind: str, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """The surfaces, metres: a plane, a sphere of radius 80 mm centred at (0, 0, -80 mm),
    a cylinder of radius 50 mm about the line y through (0, *, -50 mm), and four
    Gaussian bumps (no symmetry)."""
    if kind == "plane":
        return np.zeros_like(x)
    if kind == "sphere":
        return np.sqrt(SPHERE_R**2 - x**2 - y**2) - SPHERE_R
    if kind == "cylinder":
        return np.sqrt(CYLINDER_R**2 - x**2) - CYLINDER_R
    if kind == "bumps":
        z = np.zeros_like(x)
        for cx, cy, h, s in [
            (0.01, 0.005, 0.008, 0.012),
            (-0.015, -0.01, -0.006, 0.01),
            (0.0, -0.02, 0.005, 0.008),
            (-0.02, 0.02, 0.007, 0.015),
        ]:
            z += h * np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * s * s))
        return z
    raise ValueError(kind)


def scans(
    kind: str,
    *,
    n: int = 3,
    cells: int = 48,
    spacing: float = 0.0008,
    noise: float = 5e-5,
    unit: float = 1.0,
    seed: int = 0,
    dtype=np.float64,
    distance: float = 0.3,
) -> tuple[list[RangeGrid], list[np.ndarray]]:
    """``n`` overlapping scans of surface ``kind`` and their true world_from_scan.

    ``dtype`` of the scanner-frame points (float32: as a capture stores them);
    ``distance`` from the scanner to the surface, metres.
    """
    rng = np.random.default_rng(seed)
    offsets = [(-0.008, 0.0), (0.008, 0.004), (0.0, -0.008), (0.004, 0.008)][:n]
    to_unit = np.diag([unit, unit, unit, 1.0])
    out, truth = [], []
    for k, (ox, oy) in enumerate(offsets):
        u = (np.arange(cells) - (cells - 1) / 2) * spacing
        x, y = np.meshgrid(u + ox, u + oy)
        world = np.stack([x, y, height(kind, x, y)], -1).reshape(-1, 3)
        true = rigid(rotation(rng.normal(size=3), 8.0 * (k > 0)), [ox, oy, distance])
        points = (world - true[:3, 3]) @ true[:3, :3]
        sight = true[:3, :3].T @ np.array([0.0, 0.0, 1.0])
        points += noise * rng.normal(size=(len(points), 1)) * sight
        prior = true.copy()
        if k > 0:
            prior = rigid(rotation(rng.normal(size=3), 1.0), 0.001 * rng.normal(size=3)) @ true
        points = (points * unit).astype(dtype)
        out.append(
            RangeGrid(
                name=f"capture/scans/{k:03d}.ply",
                points_scan=points,
                grid_index=np.arange(cells * cells),
                grid_shape=(cells, cells),
                world_from_scan_prior=to_unit @ prior @ np.linalg.inv(to_unit),
                sensor_model="orthographic",
                sensor_scan=sight,
            )
        )
        truth.append(to_unit @ true @ np.linalg.inv(to_unit))
    return out, truth


def pose_error(estimate: np.ndarray, truth: np.ndarray, unit: float = 1.0) -> tuple[float, float]:
    """(degrees, metres) of ``estimate @ inv(truth)``."""
    e = estimate @ np.linalg.inv(truth)
    cos = np.clip((np.trace(e[:3, :3]) - 1) / 2, -1.0, 1.0)
    return float(np.degrees(np.arccos(cos))), float(np.linalg.norm(e[:3, 3]) / unit)
