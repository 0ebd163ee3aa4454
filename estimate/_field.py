"""The estimated surface light field as stored in ``estimate/<run>/slf.npz``.

What is stored is what is evaluated: every report figure and every render reads the
quantised arrays below, never the float fit that produced them.

Storage (schema 2; docs/estimate.md documents every array):

- medians: per grid point, 8-bit sRGB of the per-channel median (the "diffuse" map,
  Wood et al. 2000, Sec. 4.4), 3 bytes a point.
- ``fq``: codewords float16 (K, V, 3); per point a uint16 codeword index.
- ``pfa``: prototypes float16 (q+1, V, 3); per point q+1 barycentric coordinates as
  uint8 (b * 255 rounded, renormalised when read).
- ``hybrid``: subspaces float16 (K, q+1, V, 3); per point a uint16 subspace index and
  q+1 uint8 coordinates.
- ``fair``: per point its faired lumisphere, float16 (n, V, 3): the uncompressed
  reference.
- every method: a bit per point, ``diffuse``: the point stores its median only (its
  median-removed samples were within the noise, or no photo saw it), and evaluates to
  the median.

An optional ``environment_rotation`` (3, 3) float64, written by ``slf-render SESSION
edit --rotate-environment``, rotates the environment (Wood et al. 2000, Sec. 6): the
reflected direction w~ is looked up at R^T w~.

The per-point arrays (indices, coefficients, assignments, faired values) hold one row
per *active* point (not ``diffuse``), in point order: a median-only point costs 3 bytes
and a bit, nothing else. (Schema 1 kept a row for every point.)
"""

from __future__ import annotations

import io
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rigs import linear_to_srgb, srgb_to_linear

from ._evaluate import evaluate_faired
from ._lumisphere import EstimateError, LumisphereBasis

__all__ = ["METHODS", "SurfaceLightField", "read_slf_npz", "reflect"]

METHODS = ("fair", "fq", "pfa", "hybrid")
SCHEMA = 2
# Per-point arrays of each method: one row per active point.
PER_POINT_ARRAYS = {"values", "indices", "coefficients", "assignments"}


def reflect(directions: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """w~ = 2 (n . w) n - w, row by row (Wood et al. 2000, Sec. 4.4).

    Parameters
    ----------
    directions, normals : (k, 3) float, unit
    """
    dot = np.einsum("ij,ij->i", directions, normals)[:, None]
    return 2.0 * dot * normals - directions


def encode_unit(values: np.ndarray) -> np.ndarray:
    return np.round(np.clip(values, 0.0, 1.0) * 255.0).astype(np.uint8)


_FLOAT16_MAX = 65504.0


def _check_storable(method: str, fit: dict, settings: dict) -> None:
    """Every float array of a fit finite, and those stored as float16 within its range.

    A fit that extrapolates far from its samples (a tiny lambda and clustered samples:
    ``tests/stress/test_lumispheres.py``) would otherwise be stored as infinities.
    """
    half = {"values", "codewords", "prototypes"}
    for name in ("values", "codewords", "prototypes", "coefficients"):
        if name not in fit:
            continue
        given = np.asarray(fit[name])
        # In blocks of rows: a faired field of a million points is 12 GB of float32,
        # and one float64 copy of it would not fit in memory.
        given = given.reshape(1, 1) if given.ndim == 0 else given
        rows = given.reshape(given.shape[0], int(np.prod(given.shape[1:], dtype=np.int64)))
        bad = beyond = 0
        largest = 0.0
        for start in range(0, len(rows), 65536):
            block = rows[start : start + 65536].astype(np.float64)
            finite = np.isfinite(block)
            bad += int(np.count_nonzero(~finite))
            magnitude = np.abs(np.where(finite, block, 0.0))
            beyond += int(np.count_nonzero(magnitude > _FLOAT16_MAX))
            largest = max(largest, float(magnitude.max(initial=0.0)))
        if bad:
            raise EstimateError(
                f"{method} {name}: expected finite values, found {bad} NaN or infinite"
            )
        if name in half and beyond:
            raise EstimateError(
                f"{method} {name}: expected values that float16 can store (|v| <= 65504), "
                f"found {beyond} beyond (largest {largest:.3g}): the fit extrapolates far "
                f"from its samples at lambda {settings.get('lambda', '?')}; rerun with a "
                "larger --lambda"
            )


@dataclass
class SurfaceLightField:
    """A surface light field on grid points, in its stored (quantised) form.

    Attributes
    ----------
    method : {"fair", "fq", "pfa", "hybrid"}
    subdivision : int
        s of the lumisphere basis.
    normals : (n, 3) float32
        Grid point normals (the reflection frame).
    medians_srgb : (n, 3) uint8
    diffuse : (n,) bool
        Points that store their median only.
    arrays : dict of str to ndarray
        The method's arrays (see the module docstring).
    settings : dict
        What produced it (JSON-able).
    """

    method: str
    subdivision: int
    normals: np.ndarray
    medians_srgb: np.ndarray
    diffuse: np.ndarray
    arrays: dict
    settings: dict = field(default_factory=dict)

    def __post_init__(self):
        if self.method not in METHODS:
            raise EstimateError(f"method: expected one of {METHODS}, found {self.method!r}")
        self.diffuse = np.asarray(self.diffuse, bool)
        num_active = int(np.count_nonzero(~self.diffuse))
        for name, array in self.arrays.items():
            if name in PER_POINT_ARRAYS and len(array) != num_active:
                raise EstimateError(
                    f"{self.method} {name}: expected one row per active point "
                    f"({num_active} of {len(self.diffuse)}), found {len(array)}"
                )
        # Row of each point in the per-point arrays (-1: median only).
        self._row = np.where(self.diffuse, -1, np.cumsum(~self.diffuse) - 1)

    @property
    def num_points(self) -> int:
        return len(self.medians_srgb)

    @classmethod
    def from_fit(
        cls,
        method: str,
        basis: LumisphereBasis,
        normals: np.ndarray,
        medians_linear: np.ndarray,
        diffuse: np.ndarray,
        fit: dict,
        settings: dict,
    ) -> SurfaceLightField:
        """Quantise a float fit for storage.

        Parameters
        ----------
        diffuse : (n,) bool
            Points that store their median only.
        fit : dict
            ``fair``: ``values`` (a, V, 3); ``fq``: ``codewords``, ``indices`` (a,);
            ``pfa``: ``prototypes``, ``coefficients`` (a, q+1); ``hybrid``:
            ``prototypes`` (K, q+1, V, 3), ``assignments`` (a,), ``coefficients``; the
            per-point arrays have one row per active point (a = count of ~diffuse), in
            point order.
        """
        _check_storable(method, fit, settings)
        if not np.all(np.isfinite(np.asarray(medians_linear, np.float64))):
            raise EstimateError("medians: expected finite linear colours, found NaN or inf")
        arrays: dict = {}
        if method == "fair":
            arrays["values"] = np.asarray(fit["values"], np.float16)
        elif method == "fq":
            arrays["codewords"] = np.asarray(fit["codewords"], np.float16)
            arrays["indices"] = np.asarray(fit["indices"], np.uint16)
        elif method == "pfa":
            arrays["prototypes"] = np.asarray(fit["prototypes"], np.float16)
            arrays["coefficients"] = encode_unit(fit["coefficients"])
        else:
            arrays["prototypes"] = np.asarray(fit["prototypes"], np.float16)
            arrays["assignments"] = np.asarray(fit["assignments"], np.uint16)
            arrays["coefficients"] = encode_unit(fit["coefficients"])
        medians = encode_unit(linear_to_srgb(np.asarray(medians_linear, np.float64)))
        return cls(
            method,
            basis.subdivision,
            np.asarray(normals, np.float32),
            medians,
            np.asarray(diffuse, bool),
            arrays,
            dict(settings),
        )

    # -- size --------------------------------------------------------------------------

    def color_bytes(self) -> int:
        """Bytes of colour data as stored: medians, the method's arrays, the diffuse bits."""
        return int(
            self.medians_srgb.nbytes
            + sum(a.nbytes for a in self.arrays.values())
            + (self.num_points + 7) // 8
        )

    # -- evaluation --------------------------------------------------------------------

    def _coefficients(self) -> np.ndarray:
        b = self.arrays["coefficients"].astype(np.float32)  # (a, q+1)
        total = b.sum(axis=1, keepdims=True)
        # All-zero rows cannot come from rounding a barycentric vector (its largest
        # entry is >= 1/(q+1)); guard anyway.
        return np.where(total > 0, b / np.maximum(total, 1e-12), 1.0 / b.shape[1])

    def evaluate(
        self, basis: LumisphereBasis, point_idx: np.ndarray, view_dirs: np.ndarray
    ) -> np.ndarray:
        """Linear RGB radiance leaving grid points towards viewers.

        Parameters
        ----------
        basis : LumisphereBasis
            Built with ``self.subdivision``.
        point_idx : (k,) int
        view_dirs : (k, 3) float, unit, world frame, from the surface towards the viewer

        Returns
        -------
        (k, 3) float32, linear RGB, clipped at 0
        """
        if basis.subdivision != self.subdivision:
            raise EstimateError(
                f"basis: expected subdivision {self.subdivision}, found {basis.subdivision}"
            )
        point_idx = np.asarray(point_idx, np.int64)
        medians = srgb_to_linear(self.medians_srgb[point_idx] / 255.0).astype(np.float32)
        out = medians.copy()
        active = ~self.diffuse[point_idx]
        if not np.any(active):
            return out
        idx = point_idx[active]
        row = self._row[idx]  # the active points' rows in the per-point arrays
        w = reflect(np.asarray(view_dirs, np.float64)[active], self.normals[idx].astype(np.float64))
        w /= np.maximum(np.linalg.norm(w, axis=1, keepdims=True), 1e-12)
        if "environment_rotation" in self.arrays:
            w = w @ np.asarray(self.arrays["environment_rotation"], np.float64)  # rows R^T w
        if self.method == "fair":
            # No (k, V, 3) copy of the looked-up lumispheres: index the stored array.
            residual = evaluate_faired(self.arrays["values"], basis, row, w)
            # The faired values keep the median subtracted (see the stage).
        else:
            ids, weights = basis.locate(w)
            if self.method == "fq":
                codewords = self.arrays["codewords"]
                k = self.arrays["indices"][row].astype(np.int64)
                corners = codewords[k[:, None], ids].astype(np.float32)  # (k, 3, 3)
                residual = np.einsum("kt,ktc->kc", weights, corners)
            else:
                b = self._coefficients()[row]  # (k, q+1)
                if self.method == "pfa":
                    protos = self.arrays["prototypes"].astype(np.float32)  # (q+1, V, 3)
                    at = protos[:, ids]  # (q+1, k, 3 corners, 3)
                    residual = np.einsum("kt,jktc,kj->kc", weights, at, b)
                else:
                    protos = self.arrays["prototypes"].astype(np.float32)  # (K, q+1, V, 3)
                    s = self.arrays["assignments"][row].astype(np.int64)
                    j = np.arange(b.shape[1])[None, :, None]
                    corners = protos[s[:, None, None], j, ids[:, None, :]]  # (k, q+1, 3, 3)
                    residual = np.einsum("kt,kjtc,kj->kc", weights, corners, b)
        out[active] = medians[active] + residual
        return np.maximum(out, 0.0)

    # -- files -------------------------------------------------------------------------

    def encode_npz(self, geometry: dict) -> bytes:
        """``slf.npz`` bytes (schema 2): this field plus the geometry arrays given."""
        buffer = io.BytesIO()
        payload = {
            "schema": np.array(SCHEMA),
            "method": np.array(self.method),
            "subdivision": np.array(self.subdivision),
            "normals": self.normals,
            "medians_srgb": self.medians_srgb,
            "diffuse": np.packbits(self.diffuse),
            "num_points": np.array(self.num_points),
        }
        payload.update({f"color_{k}": v for k, v in self.arrays.items()})
        payload.update({f"geometry_{k}": v for k, v in geometry.items()})
        np.savez_compressed(buffer, **payload)
        return buffer.getvalue()


def read_slf_npz(path: str | Path) -> tuple[SurfaceLightField, dict]:
    """Read ``slf.npz``: the field and its geometry arrays (names without the prefix).

    Raises
    ------
    EstimateError
        Naming the file and the missing or wrong entry.
    """
    path = Path(path)
    try:
        return _read_slf_npz(path)
    except EstimateError:  # a named problem with an entry (EstimateError is a ValueError)
        raise
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error) as exc:
        raise EstimateError(
            f"{path}: cannot read as npz, damaged or cut short ({exc}); write it again with "
            "slf-estimate SESSION --force"
        ) from None


def _read_slf_npz(path: Path):
    data = np.load(path, allow_pickle=False)
    with data:
        for key in ("schema", "method", "subdivision", "normals", "medians_srgb", "diffuse"):
            if key not in data:
                raise EstimateError(f"{path}: expected an array {key!r}, found none")
        if int(data["schema"]) != SCHEMA:
            raise EstimateError(
                f"{path}: schema: expected {SCHEMA}, found {int(data['schema'])} (written by "
                "another version: rerun slf-estimate with --force)"
            )
        n = int(data["num_points"])
        arrays = {k[6:]: data[k] for k in data.files if k.startswith("color_")}
        geometry = {k[9:]: data[k] for k in data.files if k.startswith("geometry_")}
        field_ = SurfaceLightField(
            str(data["method"]),
            int(data["subdivision"]),
            data["normals"],
            data["medians_srgb"],
            np.unpackbits(data["diffuse"])[:n].astype(bool),
            arrays,
        )
    return field_, geometry
