"""Build the simulated world and its hidden truth from a rig file.

The truth is what the pipeline must recover and may never read (only tests and
benchmarks do, through ``ground_truth/``): the object's placement on the platform, the
rig's true kinematics (nominal plus seeded errors), and the true scanner poses.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from .._camera import CameraIntrinsics
from .._config import RigConfig, SimConfig
from .._errors import RigError
from .._kinematics import RigKinematics
from .._ply import read_ply
from .._transforms import make_transform, rot_z
from ._material import Material
from ._shapes import SHAPES, make_shape, normalize_mesh, vertex_normals
from ._world import Light, World

__all__ = ["SimTruth", "build_world", "intrinsics_from_config", "sample_truth"]

# Independent random streams of one seed, so that adding a draw to one purpose does not
# change the others.
STREAM_PLACEMENT = 1
STREAM_KINEMATICS = 2
STREAM_SCAN_PRIORS = 3
STREAM_SCAN_NOISE = 4
STREAM_IMAGE_NOISE = 5
STREAM_JITTER = 6


@dataclass(frozen=True)
class SimTruth:
    """The simulated rig's hidden truth.

    Attributes
    ----------
    world_from_rig : (4, 4) float64
        Placement of the rig (platform) in the object's frame.
    kinematics : RigKinematics
        True kinematics (the rig file's nominal ones plus seeded errors).
    world_from_scan : tuple of (4, 4) float64
        True scanner poses, one per scanner view.
    world_from_scan_prior : tuple of (4, 4) float64
        The rough poses the scanner set-up reports (seeded errors).
    """

    world_from_rig: np.ndarray
    kinematics: RigKinematics
    world_from_scan: tuple[np.ndarray, ...]
    world_from_scan_prior: tuple[np.ndarray, ...]


def intrinsics_from_config(rig: RigConfig) -> CameraIntrinsics:
    """The camera's intrinsics as given in the rig file."""
    return rig.intrinsics()


def _random_rotation(rng: np.random.Generator, angle_rad: float) -> np.ndarray:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle_rad) * k + (1 - np.cos(angle_rad)) * (k @ k)


# Rotations (rows: the new x, y, z in the old coordinates) that turn each axis to +z.
_UP = {
    "+z": ((1, 0, 0), (0, 1, 0), (0, 0, 1)),
    "-z": ((1, 0, 0), (0, -1, 0), (0, 0, -1)),
    "+y": ((1, 0, 0), (0, 0, -1), (0, 1, 0)),
    "-y": ((1, 0, 0), (0, 0, 1), (0, -1, 0)),
    "+x": ((0, 0, -1), (0, 1, 0), (1, 0, 0)),
    "-x": ((0, 0, 1), (0, 1, 0), (-1, 0, 0)),
}


def _up_to_z(vertices: np.ndarray, up: str) -> np.ndarray:
    """Turn ``vertices`` (n, 3) so that the axis ``up`` ("+y", ...) points along +z (a
    rotation: the mesh's faces keep their orientation)."""
    return vertices @ np.asarray(_UP[up], np.float64).T


def _object_mesh(rig: RigConfig, sim: SimConfig) -> tuple[np.ndarray, np.ndarray]:
    if sim.object in SHAPES:
        vertices, faces = make_shape(
            sim.object, size_m=sim.object_size_m, num_triangles=sim.object_triangles
        )
        return normalize_mesh(_up_to_z(vertices, sim.object_up), sim.object_size_m), faces
    path = rig.resolve_path(sim.object)
    mesh = read_ply(path)
    if mesh.faces is None or len(mesh.faces) == 0:
        raise RigError(
            f"{rig.source}: key 'sim.object': expected a PLY mesh with faces, found "
            f"{path} with {len(mesh.vertices)} vertices and no faces",
            file=rig.source,
            key="sim.object",
        )
    vertices = _up_to_z(mesh.vertices.astype(np.float64), sim.object_up)
    return normalize_mesh(vertices, sim.object_size_m), mesh.faces


def _scanner_pose(center: np.ndarray, azimuth_deg: float, elevation_deg: float, distance: float):
    az, el = np.radians(azimuth_deg), np.radians(elevation_deg)
    direction = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    position = center + distance * direction
    z = -direction
    up = np.array([0.0, 0.0, 1.0]) if abs(direction[2]) < 0.99 else np.array([1.0, 0.0, 0.0])
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return make_transform(np.stack([x, y, z], axis=1), position)


def sample_truth(rig: RigConfig, object_center: np.ndarray) -> SimTruth:
    """Draw the hidden truth of a simulated rig from its ``[sim]`` seed.

    Parameters
    ----------
    rig : RigConfig
        A rig file with a ``[sim]`` table.
    object_center : (3,) float64
        Centre of the object's bounding box (the scanner aims at it).
    """
    sim = rig.sim
    errors = sim.errors
    rng = np.random.default_rng([sim.seed, STREAM_PLACEMENT])
    yaw = rng.uniform(-1, 1) * np.radians(errors.placement_yaw_deg)
    radius = errors.placement_offset_m * np.sqrt(rng.uniform())
    angle = rng.uniform(0, 2 * np.pi)
    # The object rests on the platform: the rig origin (platform top, on the axis) lies in
    # the object's z = 0 plane, offset sideways and turned about z.
    world_from_rig = make_transform(
        rot_z(yaw), np.array([radius * np.cos(angle), radius * np.sin(angle), 0.0])
    )

    rng = np.random.default_rng([sim.seed, STREAM_KINEMATICS])
    nominal = rig.kinematics
    he_rpy = np.asarray(nominal.hand_eye_rpy_deg) + rng.normal(0, errors.hand_eye_deg, 3)
    he_xyz = np.asarray(nominal.hand_eye_xyz_m) + rng.normal(0, errors.hand_eye_m, 3)
    true_config = dataclasses.replace(
        nominal,
        arm_length_m=nominal.arm_length_m + rng.normal(0, errors.arm_length_m),
        azimuth_offset_deg=nominal.azimuth_offset_deg + rng.normal(0, errors.axis_offset_deg),
        elevation_offset_deg=nominal.elevation_offset_deg + rng.normal(0, errors.axis_offset_deg),
        hand_eye_rpy_deg=tuple(he_rpy),
        hand_eye_xyz_m=tuple(he_xyz),
    )
    kinematics = RigKinematics.from_config(rig.rig.kind, true_config)

    scans, priors = [], []
    if rig.scanner is not None:
        rng = np.random.default_rng([sim.seed, STREAM_SCAN_PRIORS])
        for az, el in rig.scanner.views_deg:
            world_from_scan = _scanner_pose(object_center, az, el, rig.scanner.distance_m)
            error_r = _random_rotation(rng, np.radians(errors.scan_prior_deg))
            direction = rng.normal(size=3)
            error_t = errors.scan_prior_m * direction / np.linalg.norm(direction)
            # The error is in the scanner's own frame: its pose is off by exactly
            # scan_prior_deg about its centre and scan_prior_m in position.
            prior = world_from_scan @ make_transform(error_r, error_t)
            scans.append(world_from_scan)
            priors.append(prior)
    return SimTruth(world_from_rig, kinematics, tuple(scans), tuple(priors))


def build_world(rig: RigConfig) -> tuple[World, SimTruth]:
    """The simulated world of a rig file and its hidden truth.

    Raises
    ------
    RigError
        If the rig has no ``[sim]`` table or its object cannot be loaded.
    """
    sim = rig.sim
    if sim is None:
        raise RigError(f"{rig.source}: key 'sim': expected a [sim] table, found nothing")
    vertices, faces = _object_mesh(rig, sim)
    normals = vertex_normals(vertices, faces)
    center = (vertices.min(axis=0) + vertices.max(axis=0)) / 2
    truth = sample_truth(rig, center)
    albedo = sim.material.albedo
    material = Material(
        albedo=albedo if isinstance(albedo, str) else tuple(albedo),
        specular=sim.material.specular,
        roughness=sim.material.roughness,
        scale_m=sim.object_size_m,
    )
    lights = [
        Light(np.asarray(li.position_m, float), np.asarray(li.color, float)) for li in sim.lights
    ]
    world = World(
        vertices,
        faces,
        normals,
        material=material,
        lights=lights,
        ambient=sim.ambient,
        world_from_rig=truth.world_from_rig,
        platform_radius_m=sim.platform_radius_m if sim.platform else None,
        platform_black=sim.platform_cover == "black",
    )
    return world, truth
