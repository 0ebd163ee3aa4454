"""Pose planning: where to take photos, and in which order.

A gantry spreads its photos evenly over the reachable zone of the sphere with a
Fibonacci spiral (equal area per photo); a turntable takes rings. The order is chosen to
keep the rig's motion time short: greedy nearest neighbour, then 2-opt, under the rig's
own motion-time metric (axes move together, so a move lasts as long as its slowest axis).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from rigs import RigConfig, RigKinematics

from ._errors import CaptureError

__all__ = ["CapturePlan", "PlannedShot", "fibonacci_zone", "order_poses", "plan_capture"]

_GOLDEN_ANGLE = math.pi * (3.0 - math.sqrt(5.0))


@dataclass(frozen=True)
class PlannedShot:
    """One planned photo.

    Attributes
    ----------
    index : int
        Shot number, in the order it will be taken.
    axes_deg : dict of str to float
        Axis readings to move to.
    """

    index: int
    axes_deg: dict[str, float]

    def to_json(self) -> dict:
        return {"index": self.index, "axes_deg": dict(self.axes_deg)}


@dataclass(frozen=True)
class CapturePlan:
    """A capture plan and its figures.

    Attributes
    ----------
    shots : tuple of PlannedShot
    num_scans : int
    motion_s : float
        Estimated motion + settle time in the planned order.
    motion_unordered_s : float
        The same in the generating order (spiral / ring order), for comparison.
    skipped_unreachable : int
        Generated poses that lie outside the axis limits.
    """

    kind: str
    shots: tuple[PlannedShot, ...]
    num_scans: int
    motion_s: float
    motion_unordered_s: float
    skipped_unreachable: int

    def to_json(self) -> dict:
        return {
            "schema": 1,
            "kind": self.kind,
            "num_shots": len(self.shots),
            "num_scans": self.num_scans,
            "motion_s": round(self.motion_s, 3),
            "motion_unordered_s": round(self.motion_unordered_s, 3),
            "skipped_unreachable": self.skipped_unreachable,
            "shots": [s.to_json() for s in self.shots],
        }

    def summary_lines(self) -> list[str]:
        """Human-readable summary (for ``--plan-only``)."""
        names = list(self.shots[0].axes_deg) if self.shots else []
        lines = [f"plan: {len(self.shots)} photos ({self.kind}), {self.num_scans} range scans"]
        for name in names:
            values = np.array([s.axes_deg[name] for s in self.shots])
            lines.append(f"  {name}: {values.min():.1f} .. {values.max():.1f} deg")
        saved = 1 - self.motion_s / self.motion_unordered_s if self.motion_unordered_s else 0
        lines.append(
            f"  motion + settle: {self.motion_s:.0f} s in planned order "
            f"({saved:.0%} less than in generated order, {self.motion_unordered_s:.0f} s)"
        )
        if self.skipped_unreachable:
            lines.append(f"  {self.skipped_unreachable} generated poses are out of reach (skipped)")
        return lines


def fibonacci_zone(num_points: int, min_elevation_rad: float, max_elevation_rad: float):
    """Evenly spread directions over a spherical zone (Fibonacci spiral, equal area).

    Returns
    -------
    azimuth_rad, elevation_rad : (n,) float64
        Azimuth in [-pi, pi).
    """
    i = np.arange(num_points)
    z_lo, z_hi = math.sin(min_elevation_rad), math.sin(max_elevation_rad)
    z = z_lo + (i + 0.5) / num_points * (z_hi - z_lo)
    azimuth = np.mod(i * _GOLDEN_ANGLE + math.pi, 2 * math.pi) - math.pi
    return azimuth, np.arcsin(z)


def _motion_matrix(poses_rad: np.ndarray, speeds: np.ndarray, accels: np.ndarray):
    """(n, n) seconds to move between poses (rest to rest, slowest axis)."""
    d = np.abs(poses_rad[:, None, :] - poses_rad[None, :, :])
    v, a = speeds[None, None, :], accels[None, None, :]
    triangular = 2 * np.sqrt(d / a)
    trapezoid = d / v + v / a
    return np.where(d * a <= v * v, triangular, trapezoid).max(axis=2)


def _path_time(order: np.ndarray, times: np.ndarray, start_times: np.ndarray) -> float:
    return float(start_times[order[0]] + times[order[:-1], order[1:]].sum())


def order_poses(
    poses_rad: np.ndarray,
    speeds_rad_s: np.ndarray,
    accels_rad_s2: np.ndarray,
    start_rad: np.ndarray,
    *,
    max_passes: int = 50,
) -> np.ndarray:
    """Order poses for short total motion: greedy nearest neighbour, then 2-opt.

    Parameters
    ----------
    poses_rad : (n, k) float64
        Axis readings of each pose.
    speeds_rad_s, accels_rad_s2 : (k,) float64
        Profile speed and acceleration per axis.
    start_rad : (k,) float64
        Where the axes are before the first move.

    Returns
    -------
    (n,) int64
        The visiting order (an open path starting near ``start_rad``).
    """
    n = len(poses_rad)
    if n <= 1:
        return np.arange(n)
    # Node 0 is the start pose: fixed at the head of the path, so 2-opt may also change
    # which pose comes first. Moves never return to it.
    times = _motion_matrix(np.vstack([start_rad[None], poses_rad]), speeds_rad_s, accels_rad_s2)
    path = [0]
    free = np.ones(n + 1, dtype=bool)
    free[0] = False
    for _ in range(n):
        nxt = int(np.argmin(np.where(free, times[path[-1]], np.inf)))
        path.append(nxt)
        free[nxt] = False
    path = np.array(path)
    # 2-opt on the open path: reversing path[i+1..j] replaces edges (i, i+1), (j, j+1)
    # by (i, j), (i+1, j+1); the last edge of the path has no successor. The metric is
    # symmetric, so the reversed segment costs what it did.
    m = n + 1
    for _ in range(max_passes):
        improved = False
        for i in range(m - 2):
            a, b = path[i], path[i + 1]
            c = path[i + 2 :]
            d = np.append(path[i + 3 :], -1)
            has_next = d >= 0
            old = times[a, b] + np.where(has_next, times[c, np.maximum(d, 0)], 0.0)
            new = times[a, c] + np.where(has_next, times[b, np.maximum(d, 0)], 0.0)
            gain = old - new
            k = int(np.argmax(gain))
            if gain[k] > 1e-9:
                j = i + 2 + k
                path[i + 1 : j + 1] = path[i + 1 : j + 1][::-1]
                improved = True
        if not improved:
            break
    return path[1:] - 1


def _reachable(angle_deg: float, lo: float, hi: float) -> float | None:
    """The reading for a physical angle within [lo, hi], trying whole turns; else None."""
    for turns in (0, -1, 1, -2, 2):
        value = angle_deg + 360.0 * turns
        if lo - 1e-9 <= value <= hi + 1e-9:
            return value
    return None


def plan_capture(rig: RigConfig, *, num_shots: int | None = None) -> CapturePlan:
    """Plan a capture for a rig.

    Parameters
    ----------
    rig : RigConfig
    num_shots : int, optional
        Gantry: override ``plan.num_shots``. Turntable: override ``shots_per_ring``.

    Raises
    ------
    CaptureError
        When no planned pose is reachable, or a planned elevation is outside the axis.
    """
    kinematics = RigKinematics.from_config(rig.rig.kind, rig.kinematics)
    horizontal, elevation = rig.axis_names()
    h_axis, e_axis = rig.axes[horizontal], rig.axes[elevation]
    plan = rig.plan
    if rig.rig.kind == "gantry":
        lo = plan.min_elevation_deg if plan.min_elevation_deg is not None else e_axis.min_deg
        hi = plan.max_elevation_deg if plan.max_elevation_deg is not None else e_axis.max_deg
        # Physical elevations of the zone, from the axis readings.
        el_lo = kinematics.camera_angles_rad(0.0, lo)[1]
        el_hi = kinematics.camera_angles_rad(0.0, hi)[1]
        azimuth, elev = fibonacci_zone(num_shots or plan.num_shots, el_lo, el_hi)
    else:
        per_ring = num_shots or plan.shots_per_ring
        azimuth_list, elev_list = [], []
        for ring, el_deg in enumerate(plan.ring_elevations_deg):
            if not e_axis.min_deg <= el_deg <= e_axis.max_deg:
                raise CaptureError(
                    f"{rig.source}: key 'plan.ring_elevations_deg': expected elevations "
                    f"within the elevation axis [{e_axis.min_deg}, {e_axis.max_deg}], "
                    f"found {el_deg}"
                )
            # Stagger the rings by half a step so photos interleave in azimuth.
            offset = 0.5 * (ring % 2) * 2 * math.pi / per_ring
            a = np.arange(per_ring) * 2 * math.pi / per_ring + offset
            azimuth_list.append(np.mod(a + math.pi, 2 * math.pi) - math.pi)
            elev_list.append(np.full(per_ring, kinematics.camera_angles_rad(0.0, el_deg)[1]))
        azimuth, elev = np.concatenate(azimuth_list), np.concatenate(elev_list)

    readings, skipped = [], 0
    for az, el in zip(azimuth, elev, strict=True):
        h_deg, e_deg = kinematics.axes_for_camera_deg(float(az), float(el))
        h_ok = _reachable(h_deg, h_axis.min_deg, h_axis.max_deg)
        if h_ok is None or not e_axis.min_deg - 1e-9 <= e_deg <= e_axis.max_deg + 1e-9:
            skipped += 1
            continue
        readings.append((h_ok, min(max(e_deg, e_axis.min_deg), e_axis.max_deg)))
    if not readings:
        raise CaptureError(
            f"{rig.source}: no planned pose is within the axis limits "
            f"({horizontal} [{h_axis.min_deg}, {h_axis.max_deg}], "
            f"{elevation} [{e_axis.min_deg}, {e_axis.max_deg}])"
        )
    poses = np.radians(np.array(readings))
    speeds = np.radians([h_axis.max_speed_deg_s, e_axis.max_speed_deg_s])
    accels = np.radians([h_axis.max_accel_deg_s2, e_axis.max_accel_deg_s2])
    start = np.radians(
        [
            min(max(0.0, h_axis.min_deg), h_axis.max_deg),
            min(max(0.0, e_axis.min_deg), e_axis.max_deg),
        ]
    )
    order = order_poses(poses, speeds, accels, start)
    settle = max(h_axis.settle_s, e_axis.settle_s)
    times = _motion_matrix(poses, speeds, accels)
    start_times = _motion_matrix(np.vstack([start[None], poses]), speeds, accels)[0, 1:]
    n = len(poses)
    motion = _path_time(order, times, start_times) + settle * n
    motion_unordered = _path_time(np.arange(n), times, start_times) + settle * n
    shots = tuple(
        PlannedShot(
            index=k,
            axes_deg={
                horizontal: round(float(np.degrees(poses[i, 0])), 6),
                elevation: round(float(np.degrees(poses[i, 1])), 6),
            },
        )
        for k, i in enumerate(order)
    )
    num_scans = len(rig.scanner.views_deg) if rig.scanner is not None else 0
    return CapturePlan(rig.rig.kind, shots, num_scans, motion, motion_unordered, skipped)
