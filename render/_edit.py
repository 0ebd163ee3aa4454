"""Editing a stored surface light field (Wood et al. 2000, Sec. 6): Perlin's bias on the
lumisphere values and rotation of the environment. Each edit returns a new field; the
stage writes it as a new run, never over the original.
"""

from __future__ import annotations

import copy
import json

import numpy as np
from scipy.spatial.transform import Rotation

from capture import Session
from capture._atomic import atomic_write_bytes, atomic_write_json
from estimate import SurfaceLightField, read_slf_npz

from ._scene import RenderError
from ._views import find_slf

__all__ = ["bias", "biased", "edit_session", "environment_rotation", "rotated"]

# The arrays that hold lumisphere values (median-removed, linear) per method.
_VALUE_ARRAYS = {"fair": "values", "fq": "codewords", "pfa": "prototypes", "hybrid": "prototypes"}


def bias(values: np.ndarray, b: float) -> np.ndarray:
    """Perlin's bias, sign-preserving: sign(t) |t|^(ln b / ln 0.5), |t| clipped to 1.

    b = 0.5 is the identity; b > 0.5 raises small residuals towards 1 (stronger
    highlights), b < 0.5 lowers them (a more diffuse look). The stored values are the
    median-removed residuals, hence the sign: darkening residuals are biased alike.
    """
    if not 0.0 < b < 1.0:
        raise RenderError(f"--bias: expected 0 < B < 1 (0.5: no change), found {b}")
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
        raise RenderError(f"--rotate-environment: expected AX,AY,AZ degrees, found {angles_deg}")
    return Rotation.from_euler("xyz", angles, degrees=True).as_matrix()


def rotated(field: SurfaceLightField, rotation: np.ndarray) -> SurfaceLightField:
    """The field with its environment rotated by ``rotation`` (composed with any earlier
    rotation): what was reflected from direction d now comes from R d."""
    out = copy.copy(field)
    out.arrays = dict(field.arrays)
    before = np.asarray(field.arrays.get("environment_rotation", np.eye(3)), np.float64)
    out.arrays["environment_rotation"] = np.asarray(rotation, np.float64) @ before
    return out


def edit_session(
    session: Session,
    *,
    run: str | None = None,
    bias_b: float | None = None,
    rotate_deg=None,
) -> str:
    """Apply the edits to ``estimate/RUN/slf.npz`` and write ``estimate/RUN-edit-.../``.

    Returns
    -------
    str, the new run's folder name (render it with ``slf-render SESSION --slf NAME``)
    """
    if bias_b is None and rotate_deg is None:
        raise RenderError("edit: nothing to do; give --bias B or --rotate-environment AX,AY,AZ")
    name, path = find_slf(session, run)
    field, geometry = read_slf_npz(path)
    parts = []
    if bias_b is not None:
        field = biased(field, float(bias_b))
        parts.append(f"bias{bias_b:g}")
    if rotate_deg is not None:
        field = rotated(field, environment_rotation(rotate_deg))
        parts.append("rot" + "_".join(f"{a:g}" for a in rotate_deg))
    new = f"{name}-edit-{'-'.join(parts)}"
    out_dir = session.path(f"estimate/{new}")
    if out_dir.exists():
        raise RenderError(f"{out_dir}: exists; an edit never overwrites a run (remove it first)")
    report_path = path.parent / "report.json"
    settings = (
        json.loads(report_path.read_text()).get("settings", {}) if report_path.is_file() else {}
    )
    atomic_write_bytes(out_dir / "slf.npz", field.encode_npz(geometry))
    atomic_write_json(
        out_dir / "edit.json",
        {"schema": 1, "source": name, "bias": bias_b,
         "rotate_environment_deg": None if rotate_deg is None else list(rotate_deg),
         "settings": settings},
    )  # fmt: skip
    return new
