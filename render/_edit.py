"""Editing a stored surface light field (Wood et al. 2000, Sec. 6): Perlin's bias on the
lumisphere values and rotation of the environment. Each edit returns a new field; the
stage writes it as a new run, never over the original.

Beyond the paper, rotating the environment also relights the median (the "diffuse"
map), which the paper's edit leaves as photographed: :func:`relit_medians` fits an
irradiance function of the normal to the medians (order-2 spherical harmonics, the
model of Ramamoorthi and Hanrahan 2001 for distant lighting) and scales each median by
E(R^T n) / E(n). The ratio keeps a textured albedo; what it cannot move are shadows
cast by the object on itself (measured in ``tests/bench/bench_edit.py``).

For an object of one material, :func:`normal_matched` goes further: the radiance of a
point with normal n under the rotated lights, seen from v, is that of a point with
normal R^T n under the original lights, seen from R^T v; so each point takes the
view-dependent part of the point whose normal is nearest R^T n (looked up, as in the
paper, at R^T w~). This corrects what the paper's lookup cannot, a lobe whose shape
depends on the angle to the normal (a microfacet lobe times n.l), but it moves a
texture's highlights with the normals, so it is for uniform materials only (opt-in).
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from dataclasses import asdict

import numpy as np
from scipy.spatial.transform import Rotation

from capture import (
    Session,
    StageOutput,
    StageResult,
    atomic_write_bytes,
    atomic_write_json,
    code_version,
    read_json,
    run_stage,
)
from estimate import PER_POINT_ARRAYS, SurfaceLightField, encode_unit, read_slf_npz
from rigs import linear_to_srgb, srgb_to_linear

from ._config import EditConfig
from ._scene import RenderError
from ._views import find_slf

__all__ = [
    "bias",
    "biased",
    "deform_points",
    "deformed",
    "edit_light_field",
    "edit_run_name",
    "run_edit",
    "environment_rotation",
    "fit_irradiance",
    "irradiance_basis",
    "normal_matched",
    "relit_medians",
    "rotated",
]

# The arrays that hold lumisphere values (median-removed, linear) per method.
_VALUE_ARRAYS = {"fair": "values", "fq": "codewords", "pfa": "prototypes", "hybrid": "prototypes"}


def bias(values: np.ndarray, b: float) -> np.ndarray:
    """Perlin's bias, sign-preserving: sign(t) |t|^(ln b / ln 0.5), |t| clipped to 1.

    b = 0.5 is the identity; b > 0.5 raises small residuals towards 1 (stronger
    highlights), b < 0.5 lowers them (a more diffuse look). The stored values are the
    median-removed residuals, hence the sign: darkening residuals are biased alike.
    """
    if not 0.0 < b < 1.0:
        raise RenderError(f"bias: expected 0 < B < 1 (0.5: no change), found {b}")
    t = np.asarray(values, np.float64)
    magnitude = np.minimum(np.abs(t), 1.0)
    return np.sign(t) * magnitude ** (np.log(b) / np.log(0.5))


def biased(field: SurfaceLightField, b: float) -> SurfaceLightField:
    """The field with :func:`bias` applied to its codewords, prototypes or faired values
    (the shared arrays of a compressed field: one pass over a few kilobytes)."""
    name = _VALUE_ARRAYS[field.method]
    out = copy.copy(field)
    out.arrays = dict(field.arrays)
    original = field.arrays[name]
    out.arrays[name] = bias(original, b).astype(original.dtype)
    return out


def environment_rotation(angles_deg) -> np.ndarray:
    """(3, 3) rotation by AX, AY, AZ degrees about the world's x, then y, then z axes."""
    angles = np.asarray(angles_deg, np.float64)
    if angles.shape != (3,) or not np.all(np.isfinite(angles)):
        raise RenderError(f"rotate_environment_deg: expected three angles, found {angles_deg}")
    return Rotation.from_euler("xyz", angles, degrees=True).as_matrix()


def rotated(field: SurfaceLightField, rotation: np.ndarray) -> SurfaceLightField:
    """The field with its environment rotated by ``rotation`` (composed with any earlier
    rotation): what was reflected from direction d now comes from R d."""
    out = copy.copy(field)
    out.arrays = dict(field.arrays)
    before = np.asarray(field.arrays.get("environment_rotation", np.eye(3)), np.float64)
    out.arrays["environment_rotation"] = np.asarray(rotation, np.float64) @ before
    return out


def irradiance_basis(normals: np.ndarray) -> np.ndarray:
    """The order-2 real spherical harmonics (unnormalised) at unit normals.

    Parameters
    ----------
    normals : (n, 3) float, unit

    Returns
    -------
    (n, 9) float64: 1, x, y, z, xy, yz, xz, x^2 - y^2, 3 z^2 - 1
    """
    x, y, z = np.asarray(normals, np.float64).T
    return np.stack(
        [np.ones_like(x), x, y, z, x * y, y * z, x * z, x * x - y * y, 3 * z * z - 1], axis=1
    )


# Huber weights at this many robust standard deviations: a highlight left in a median,
# a cast shadow or a texture edge weighs less in the irradiance fit.
_HUBER_K = 1.5


def fit_irradiance(
    normals: np.ndarray, medians_linear: np.ndarray, *, iterations: int = 6
) -> np.ndarray:
    """Least-squares irradiance (times a mean albedo) as a function of the normal.

    Iteratively reweighted (Huber) so that the points a function of the normal cannot
    explain (cast shadows, left-over highlights, texture) pull the fit less.

    Parameters
    ----------
    normals : (n, 3) float, unit, world frame
    medians_linear : (n, 3) float, linear RGB

    Returns
    -------
    (9, 3) float64, coefficients of :func:`irradiance_basis` per channel
    """
    a = irradiance_basis(normals)
    y = np.asarray(medians_linear, np.float64)
    if len(a) < 2 * a.shape[1]:
        raise RenderError(f"relight: expected at least {2 * a.shape[1]} points, found {len(a)}")
    coef = np.linalg.lstsq(a, y, rcond=None)[0]
    for _ in range(iterations):
        residual = y - a @ coef
        scale = 1.4826 * np.median(np.abs(residual), axis=0) + 1e-12
        w = np.minimum(1.0, _HUBER_K * scale / np.maximum(np.abs(residual), 1e-15)).mean(axis=1)
        coef = np.linalg.lstsq(a * w[:, None], y * w[:, None], rcond=None)[0]
    return coef


# Both fits are clamped below at this fraction of E's 99th percentile (the ratio of two
# near-zero fits is noise): a median the lights barely reached brightens at most by
# E(R^T n) / floor, a lit one darkens at most to floor / E(n), and the identity
# rotation changes nothing. (Measured on the test's textured sphere without its
# highlights: 0.0105 RMS against 0.0110 with only the denominator clamped, 0.0118 with
# the floor added to both.)
_IRRADIANCE_FLOOR = 0.05


def _unit_normals(field: SurfaceLightField) -> np.ndarray:
    """(n, 3) float64, the field's grid normals (stored float32) renormalised."""
    normals = np.asarray(field.normals, np.float64)
    return normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)


def relit_medians(field: SurfaceLightField, rotation: np.ndarray) -> tuple[SurfaceLightField, dict]:
    """The field with every median scaled by E(R^T n) / E(n) (see the module docstring).

    Parameters
    ----------
    field : SurfaceLightField
    rotation : (3, 3) float, the environment's rotation R

    Returns
    -------
    (SurfaceLightField, dict)
        The relit field (the other arrays shared) and the fit's summary:
        ``fit_rms_rel`` (the fit's RMS residual over the mean median), ``points``.
    """
    normals = _unit_normals(field)
    medians = srgb_to_linear(field.medians_srgb / 255.0)
    coef = fit_irradiance(normals, medians)
    before = irradiance_basis(normals) @ coef
    after = irradiance_basis(normals @ np.asarray(rotation, np.float64)) @ coef  # E(R^T n)
    floor = _IRRADIANCE_FLOOR * np.maximum(np.percentile(before, 99, axis=0), 1e-12)
    relit = medians * np.maximum(after, floor) / np.maximum(before, floor)
    out = copy.copy(field)
    out.medians_srgb = encode_unit(linear_to_srgb(np.clip(relit, 0.0, 1.0)))  # as stored
    rms = float(np.sqrt(np.mean((medians - before) ** 2)))
    summary = {"fit_rms_rel": round(rms / max(float(np.mean(medians)), 1e-12), 4),
               "points": int(len(medians))}  # fmt: skip
    return out, summary


def normal_matched(
    field: SurfaceLightField, rotation: np.ndarray
) -> tuple[SurfaceLightField, dict]:
    """Each point's view-dependent data taken from the point whose normal is nearest
    R^T n (see the module docstring; medians and normals stay the point's own).

    Parameters
    ----------
    field : SurfaceLightField
    rotation : (3, 3) float, the environment's rotation R

    Returns
    -------
    (SurfaceLightField, dict)
        The field (its per-point rows and ``diffuse`` bits re-indexed) and the match
        summary: ``median_deg``, ``p95_deg``, ``max_deg``, the angle between R^T n and
        the normal found.
    """
    from scipy.spatial import cKDTree

    normals = _unit_normals(field)
    chord, source = cKDTree(normals).query(normals @ np.asarray(rotation, np.float64))
    angle_deg = np.degrees(2 * np.arcsin(np.clip(chord / 2, 0, 1)))
    diffuse = field.diffuse[source]
    rows = field._row[source[~diffuse]]  # the source rows of the new active points
    out = SurfaceLightField(
        field.method, field.subdivision, field.normals, field.medians_srgb, diffuse,
        {k: (v[rows] if k in PER_POINT_ARRAYS else v) for k, v in field.arrays.items()},
        dict(field.settings),
    )  # fmt: skip
    summary = {"median_deg": round(float(np.median(angle_deg)), 3),
               "p95_deg": round(float(np.percentile(angle_deg, 95)), 3),
               "max_deg": round(float(angle_deg.max()), 3)}  # fmt: skip
    return out, summary


def deform_points(points: np.ndarray, kind: str, degrees: float, box) -> np.ndarray:
    """A volumetric deformation of world points, (n, 3) -> (n, 3).

    ``box`` is (lo, hi), the object's bounding box; z is up. The angle grows linearly
    from 0 at the box's bottom to ``degrees`` at its top. ``twist`` turns each height
    about the vertical axis through the box's centre; ``bend`` turns it about the
    horizontal y axis through the bottom centre, so the object leans over in x.
    """
    lo, hi = (np.asarray(b, np.float64) for b in box)
    height = max(float(hi[2] - lo[2]), 1e-12)
    p = np.asarray(points, np.float64)
    angle = np.radians(degrees) * (p[:, 2] - lo[2]) / height
    c, s = np.cos(angle), np.sin(angle)
    centre = 0.5 * (lo + hi)
    out = p.copy()
    if kind == "twist":
        x, y = p[:, 0] - centre[0], p[:, 1] - centre[1]
        out[:, 0] = centre[0] + c * x - s * y
        out[:, 1] = centre[1] + s * x + c * y
    elif kind == "bend":
        # Rotate (x, z) about (centre x, bottom z) by the height's angle.
        x, z = p[:, 0] - centre[0], p[:, 2] - lo[2]
        out[:, 0] = centre[0] + c * x + s * z
        out[:, 2] = lo[2] - s * x + c * z
    else:
        raise RenderError(f"deform: expected bend or twist, found {kind!r}")
    return out


def _deformed_normals(points, normals, kind, degrees, box, step_m=1e-5) -> np.ndarray:
    """Normals carried by the deformation: J^-T n (J by central differences), unit."""
    jac = np.empty((len(points), 3, 3))
    for axis in range(3):
        d = np.zeros(3)
        d[axis] = step_m
        jac[:, :, axis] = (
            deform_points(points + d, kind, degrees, box)
            - deform_points(points - d, kind, degrees, box)
        ) / (2 * step_m)
    carried = np.linalg.solve(
        np.transpose(jac, (0, 2, 1)), np.asarray(normals, np.float64)[:, :, None]
    )[:, :, 0]
    return carried / np.linalg.norm(carried, axis=1, keepdims=True)


def grid_positions(geometry: dict, faces: list) -> np.ndarray:
    """(n, 3) world positions of the field's grid points, from the geometry arrays."""
    from estimate import face_lattice, locate_finest

    from ._scene import _Levels

    vertices = _all_vertices(geometry)
    resolution = np.asarray(geometry["face_resolution"], np.int64)
    base = np.concatenate([np.full((n + 1) * (n + 2) // 2, f) for f, n in enumerate(resolution)])
    bary = np.concatenate([face_lattice(int(n)) for n in resolution])
    face, local = locate_finest(_Levels(faces), base, bary)
    return np.einsum("kt,ktc->kc", local, vertices[faces[-1][face]])


def _all_vertices(geometry: dict) -> np.ndarray:
    levels = int(geometry["levels"])
    parts = [np.asarray(geometry["base_vertices"], np.float64)]
    parts += [np.asarray(geometry[f"vertices_{k}"], np.float64) for k in range(1, levels + 1)]
    return np.vstack(parts)


def deformed(field: SurfaceLightField, geometry: dict, kind: str, degrees: float):
    """The field on deformed geometry: every level's vertices moved, the grid normals
    carried along (so the renderer's reflected lookups use the new surface).

    Returns
    -------
    (SurfaceLightField, dict): the field and its new geometry arrays
    """
    from ._scene import subdivision_faces

    levels = int(geometry["levels"])
    parents = [np.asarray(geometry[f"parents_{k}"], np.int64) for k in range(1, levels + 1)]
    faces = subdivision_faces(geometry["base_faces"], parents)
    vertices = _all_vertices(geometry)
    box = (vertices.min(axis=0), vertices.max(axis=0))
    points = grid_positions(geometry, faces)
    out = copy.copy(field)
    out.normals = _deformed_normals(points, field.normals, kind, degrees, box).astype(np.float32)
    moved = deform_points(vertices, kind, degrees, box).astype(np.float32)
    new_geometry = dict(geometry)
    start = len(geometry["base_vertices"])
    new_geometry["base_vertices"] = moved[:start]
    for k in range(1, levels + 1):
        count = len(geometry[f"vertices_{k}"])
        new_geometry[f"vertices_{k}"] = moved[start : start + count]
        start += count
    return out, new_geometry


def edit_light_field(
    field: SurfaceLightField, geometry: dict, config: EditConfig
) -> tuple[SurfaceLightField, dict, dict]:
    """The edits of ``config`` applied to a light field and its geometry arrays.

    Returns
    -------
    (SurfaceLightField, dict, dict)
        The edited field, its geometry arrays, and the fits' figures:
        ``median_relit`` and ``normals_matched`` (None when not done).
    """
    relight, matched = None, None
    if config.bias is not None:
        field = biased(field, float(config.bias))
    rotate = config.rotate_environment_deg
    if rotate is not None:
        turn = environment_rotation(rotate)
        field = rotated(field, turn)
        if config.match_normals:
            field, matched = normal_matched(field, turn)
        if config.relight_median:
            field, relight = relit_medians(field, turn)
    if config.deformation is not None:
        field, geometry = deformed(field, geometry, *config.deformation)
    return field, geometry, {"median_relit": relight, "normals_matched": matched}


def edit_run_name(source: str, config: EditConfig) -> str:
    """The edited run's folder name, ``SOURCE-edit-bias0.7-rot0_0_90``."""
    parts = []
    if config.bias is not None:
        parts.append(f"bias{config.bias:g}")
    if config.rotate_environment_deg is not None:
        parts.append("rot" + "_".join(f"{a:g}" for a in config.rotate_environment_deg))
        if config.match_normals:
            parts.append("matched")
        if not config.relight_median:
            parts.append("keepmedian")
    if config.deformation is not None:
        parts.append(f"{config.deformation[0]}{config.deformation[1]:g}")
    return f"{source}-edit-{'-'.join(parts)}"


def run_edit(
    session: Session,
    config: EditConfig,
    *,
    force: bool = False,
    progress: Callable[[int, int, str], None] | None = None,
) -> StageResult:
    """The edit stage: ``estimate/RUN/slf.npz`` edited into ``estimate/RUN-edit-.../``
    (``slf.npz`` and ``edit.json``), recorded in the manifest as ``edit:<new run>``.

    Skipped when the source, the edit and the code are those of the last run; the
    source run is never changed. A folder of that name the manifest did not write is
    not overwritten (``force`` replaces it).
    """
    name, path = find_slf(session, config.slf)
    new = edit_run_name(name, config)
    out_dir = session.path(f"estimate/{new}")
    stage = f"edit:{new}"
    if out_dir.exists() and session.stage_record(stage) is None and not force:
        raise RenderError(
            f"{out_dir}: exists and was not written by this edit; remove it or use --force"
        )
    report_path = path.parent / "report.json"
    inputs = [path] + ([report_path] if report_path.is_file() else [])
    settings = {**asdict(config), "slf": name}

    def body() -> StageOutput:
        if progress is not None:
            progress(0, 1, f"edit {name}")
        field, geometry = read_slf_npz(path)
        field, geometry, done = edit_light_field(field, geometry, config)
        source_settings = (
            read_json(report_path, RenderError).get("settings", {}) if report_path.is_file() else {}
        )
        rotate = config.rotate_environment_deg
        atomic_write_bytes(out_dir / "slf.npz", field.encode_npz(geometry))
        atomic_write_json(
            out_dir / "edit.json",
            {"schema": 1, "source": name, "bias": config.bias,
             "rotate_environment_deg": None if rotate is None else list(rotate),
             "median_relit": done["median_relit"],
             "normals_matched": done["normals_matched"],
             "deform": config.deform,
             "settings": source_settings},
        )  # fmt: skip
        if progress is not None:
            progress(1, 1, f"edit {name}: {new}")
        return StageOutput(
            [f"estimate/{new}/slf.npz", f"estimate/{new}/edit.json"],
            {"run": new, "source": name},
        )

    code = code_version("rigs", "capture", "reconstruct", "estimate", "render")
    return run_stage(session, stage, settings, inputs, body, force=force, code_version=code)
