"""Range scans as range grids: loading from a session, grid normals, sample weights.

A range grid keeps the scanner's structure: which cell saw which point. That gives
normals from grid neighbours (no nearest-neighbour guessing), the sensor's line of
sight, and the distance of each sample from the grid's edges, which the Curless-Levoy
merge uses to down-weight unreliable samples.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from capture import Session, read_records, sha256_file
from rigs import read_ply

from ._errors import ReconstructError

#: Half-width (grid cells) of ``smooth_ranges``'s window in the merge: 7 x 7 cells.
DEFAULT_SMOOTH_CELLS = 3

__all__ = [
    "DEFAULT_SMOOTH_CELLS",
    "RangeGrid",
    "edge_distance",
    "grid_normals",
    "load_scans",
    "sample_weights",
    "sight_directions",
    "smooth_ranges",
]


@dataclass(frozen=True)
class RangeGrid:
    """One range scan.

    Attributes
    ----------
    name : str
        Session-relative file (``capture/scans/NNN.ply``).
    points_scan : (n, 3) float64, metres
        Valid samples in the scanner frame.
    grid_index : (rows * cols,) int64
        Row-major cell -> sample index, ``-1`` where the cell saw nothing.
    grid_shape : (rows, cols)
    world_from_scan_prior : (4, 4) float64 or None
        The pose prior of the scan, if any.
    sensor_model : {"perspective", "orthographic"}
        Perspective: lines of sight meet at ``sensor_scan`` (the scanner's centre).
        Orthographic: they are all parallel to ``sensor_scan`` (pointing to the sensor).
    sensor_scan : (3,) float64
    """

    name: str
    points_scan: np.ndarray
    grid_index: np.ndarray
    grid_shape: tuple[int, int]
    world_from_scan_prior: np.ndarray | None
    sensor_model: str = "perspective"
    sensor_scan: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def grid(self) -> np.ndarray:
        """(rows, cols) int64 cell -> sample index."""
        return self.grid_index.reshape(self.grid_shape)


def sight_directions(scan: RangeGrid, points_scan: np.ndarray | None = None) -> np.ndarray:
    """Unit directions from samples towards the sensor, (n, 3), scanner frame."""
    points = scan.points_scan if points_scan is None else points_scan
    if scan.sensor_model == "orthographic":
        d = np.broadcast_to(scan.sensor_scan / np.linalg.norm(scan.sensor_scan), points.shape)
        return np.array(d)
    d = scan.sensor_scan - points
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def grid_normals(scan: RangeGrid) -> np.ndarray:
    """Unit normals from grid neighbours (central differences), facing the sensor.

    Returns
    -------
    (n, 3) float64
        NaN where a sample lacks a neighbour on either side in rows or columns.
    """
    g = scan.grid()
    valid = g >= 0
    p = np.full(g.shape + (3,), np.nan)
    p[valid] = scan.points_scan[g[valid]]
    dx = np.full_like(p, np.nan)
    dy = np.full_like(p, np.nan)
    dx[:, 1:-1] = p[:, 2:] - p[:, :-2]
    dy[1:-1] = p[2:] - p[:-2]
    n = np.cross(dx, dy)
    with np.errstate(invalid="ignore", divide="ignore"):
        n /= np.linalg.norm(n, axis=2, keepdims=True)
    normals = n[valid]
    order = g[valid]
    out = np.full((len(scan.points_scan), 3), np.nan)
    out[order] = normals
    sight = sight_directions(scan)
    flip = np.einsum("ij,ij->i", out, sight) < 0
    out[flip] *= -1
    return out


def sample_weights(scan: RangeGrid, normals: np.ndarray, *, edge_cells: float = 4.0) -> np.ndarray:
    """Curless-Levoy confidence of each sample, (n,) float64 in [0, 1].

    The weight is the cosine between the normal and the line of sight (grazing samples
    are noisy), times a ramp that falls to 0 at the grid's edges and holes over
    ``edge_cells`` cells (samples at depth discontinuities are unreliable).

    Notes
    -----
    Curless and Levoy 1996, Sec. 3; Wood et al. 2000, Sec. 3.
    """
    edge = np.clip((edge_distance(scan) - 1.0) / edge_cells, 0.0, 1.0) if edge_cells > 0 else 1.0
    cos = np.einsum("ij,ij->i", np.nan_to_num(normals), sight_directions(scan))
    return np.clip(cos, 0.0, 1.0) * edge


def edge_distance(scan: RangeGrid) -> np.ndarray:
    """Distance of each sample from the nearest empty cell or grid border, (n,) cells."""
    g = scan.grid()
    valid = np.pad(g >= 0, 1)  # outside the grid counts as empty
    distance = ndimage.distance_transform_edt(valid)[1:-1, 1:-1]
    out = np.zeros(len(scan.points_scan))
    out[g[g >= 0]] = distance[g >= 0]
    return out


def smooth_ranges(
    scan: RangeGrid, radius_cells: int, *, min_support: int = 10
) -> tuple[RangeGrid, float]:
    """Each sample moved along its line of sight onto a quadric fitted to its grid
    neighbourhood: the range noise averaged down before the merge.

    The range r(i, j) over the (2 radius + 1)^2 cells around a sample is fitted by
    least squares with 1, i, j, i^2, ij, j^2, and the sample takes the fit's value at
    its own cell. A quadric follows a smooth surface's curvature, so unlike a mean it
    does not pull the surface inwards on convex parts; detail narrower than the window
    is smoothed. Samples seen at more than 66 degrees from the surface normal keep
    their range (the fit is eased out from 60 degrees). Neighbours across a depth step
    (a range more than 4 sample spacings per cell away) are not used, so silhouettes
    are not blurred into the background.

    Parameters
    ----------
    scan : RangeGrid
    radius_cells : int
        Half-width of the window in grid cells; 0 returns the scan unchanged.
    min_support : int
        Samples with fewer usable neighbours (themselves included) are left as they are.

    Returns
    -------
    RangeGrid
        The same grid with moved ``points_scan`` (n, 3), scanner frame, metres.
    float
        RMS distance the samples moved, metres.
    """
    if radius_cells <= 0:
        return scan, 0.0
    g = scan.grid()
    valid = g >= 0
    points = scan.points_scan
    if scan.sensor_model == "orthographic":
        direction = scan.sensor_scan / np.linalg.norm(scan.sensor_scan)
        ranges = points @ direction
        origins = points - ranges[:, None] * direction
        directions = np.broadcast_to(direction, points.shape)
    else:
        ray = points - scan.sensor_scan
        ranges = np.linalg.norm(ray, axis=1)
        directions = ray / ranges[:, None]
        origins = np.broadcast_to(scan.sensor_scan, points.shape)
    pairs = valid[:, :-1] & valid[:, 1:]
    if not pairs.any():
        return scan, 0.0
    spacing = float(
        np.median(np.linalg.norm(points[g[:, :-1][pairs]] - points[g[:, 1:][pairs]], axis=1))
    )
    r = radius_cells
    grid_ranges = np.full((g.shape[0] + 2 * r, g.shape[1] + 2 * r), np.nan)
    grid_ranges[r:-r, r:-r][valid] = ranges[g[valid]]
    rows, cols = np.nonzero(valid)
    centre = ranges[g[rows, cols]]
    # The normal equations of the basis 1, i, j, i^2, ij, j^2 need only the moments
    # sum(i^a j^b) over the neighbours used (a + b <= 4) and sum(r i^a j^b) (a + b <= 2):
    # 15 + 6 running sums instead of a 6 x 6 matrix per sample and offset.
    exponents = [(0, 0), (1, 0), (0, 1), (2, 0), (1, 1), (0, 2)]
    moments = {(a, b): np.zeros(len(rows)) for a in range(5) for b in range(5 - a)}
    weighted = {e: np.zeros(len(rows)) for e in exponents}
    for i in range(-r, r + 1):
        for j in range(-r, r + 1):
            other = grid_ranges[rows + r + i, cols + r + j]
            with np.errstate(invalid="ignore"):
                use = np.abs(other - centre) <= 4 * spacing * max(abs(i), abs(j), 1)
            used = use.astype(np.float64)
            # Ranges relative to the sample's own: the sums stay small (no cancellation).
            value = np.where(use, other - centre, 0.0)
            for (a, b), total in moments.items():
                total += used * float(i**a * j**b)
            for (a, b), total in weighted.items():
                total += value * float(i**a * j**b)
    support = moments[(0, 0)]
    normal = np.empty((len(rows), 6, 6))
    for p, (a, b) in enumerate(exponents):
        for q, (c, d) in enumerate(exponents):
            normal[:, p, q] = moments[(a + c, b + d)]
    rhs = np.stack([weighted[e] for e in exponents], axis=1)
    # Enough neighbours, and spread over both grid directions (a fit along one row
    # alone cannot find the i^2 or j^2 term).
    fit = np.flatnonzero(support >= min_support)
    fit = fit[np.linalg.cond(normal[fit]) < 1e8]
    new_ranges = ranges.copy()
    if len(fit):
        coefficients = np.linalg.solve(normal[fit], rhs[fit][..., None])[..., 0]
        coefficients[:, 0] += centre[fit]
        # Towards the limb the range is no quadric of the grid position (it grows like
        # a square root), so the fit is eased out between 60 and 66 degrees from the
        # line of sight: the incidence from the fit's own slope, range change per cell
        # against the sample spacing.
        slope = np.hypot(coefficients[:, 1], coefficients[:, 2]) / spacing
        cos = 1.0 / np.sqrt(1.0 + slope**2)
        ease = np.clip((cos - 0.4) / 0.1, 0.0, 1.0)
        cells = g[rows[fit], cols[fit]]
        new_ranges[cells] += ease * (coefficients[:, 0] - ranges[cells])
    moved = new_ranges - ranges
    smoothed = RangeGrid(
        name=scan.name,
        points_scan=origins + new_ranges[:, None] * directions,
        grid_index=scan.grid_index,
        grid_shape=scan.grid_shape,
        world_from_scan_prior=scan.world_from_scan_prior,
        sensor_model=scan.sensor_model,
        sensor_scan=scan.sensor_scan,
    )
    return smoothed, float(np.sqrt(np.mean(moved**2)))


def load_scans(session: Session, *, records_file: str = "capture/scans.jsonl") -> list[RangeGrid]:
    """Every range scan of a session, in record order.

    Each scan file must still have the hash its record gives (captured data is
    write-once: a changed or damaged scan is refused, not registered), and its pose
    prior and sensor must be finite.

    Raises
    ------
    ReconstructError
        Naming the session file or scan at fault, what was expected and what was found.
    """
    path = session.path(records_file)
    if not path.exists():
        raise ReconstructError(
            f"{path}: no range scans in this session (expected {records_file}; run "
            "slf-capture, or import scans with slf-capture SESSION import-scans)"
        )
    records = read_records(session, records_file, ReconstructError)
    scans = []
    for number, record in enumerate(records, 1):
        where = f"{path}: record {number}"
        if not isinstance(record.get("file"), str):
            raise ReconstructError(
                f"{where}: field 'file': expected a path, found {record.get('file')!r}"
            )
        file = session.path(record["file"])
        expected = record.get("sha256")
        if expected is not None:
            try:
                found = sha256_file(file)
            except OSError as exc:
                raise ReconstructError(f"{file}: cannot read: {exc.strerror or exc}") from None
            if found != expected:
                raise ReconstructError(
                    f"{file}: expected the sha256 recorded in {records_file} "
                    f"({expected[:19]}...), found {found[:19]}...: the scan was changed or "
                    "damaged after capture (restore it, or capture again)"
                )
        data = read_ply(file)
        if data.grid_index is None:
            raise ReconstructError(
                f"{file}: expected a range grid (range_grid element), found a plain point cloud"
            )
        prior = record.get("world_from_scan_prior")
        if prior is not None:
            prior = _finite_matrix(prior, f"{where}: field 'world_from_scan_prior'")
        sensor = record.get("sensor") or {"model": "perspective", "position_scan": [0, 0, 0]}
        model = sensor.get("model", "perspective")
        if model not in ("perspective", "orthographic"):
            raise ReconstructError(
                f"{where}: field 'sensor.model': expected 'perspective' or 'orthographic', "
                f"found {model!r}"
            )
        key = "direction_scan" if model == "orthographic" else "position_scan"
        vector = sensor.get(key, [0.0, 0.0, 0.0])
        try:
            vector = np.array(vector, dtype=float)
        except (TypeError, ValueError):
            vector = np.full(3, np.nan)
        if (
            vector.shape != (3,)
            or not np.all(np.isfinite(vector))
            or (model == "orthographic" and not np.linalg.norm(vector) > 0)
        ):
            raise ReconstructError(
                f"{where}: field 'sensor.{key}': expected 3 finite numbers"
                + (" (a non-zero direction)" if model == "orthographic" else "")
                + f", found {sensor.get(key)!r}"
            )
        scans.append(
            RangeGrid(
                name=record["file"],
                points_scan=data.vertices,
                grid_index=data.grid_index,
                grid_shape=data.grid_shape,
                world_from_scan_prior=prior,
                sensor_model=model,
                sensor_scan=vector,
            )
        )
    return scans


def _finite_matrix(value, where: str) -> np.ndarray:
    """A 4 x 4 rigid transform from JSON, or a ReconstructError naming ``where``."""
    try:
        matrix = np.array(value, dtype=float)
    except (TypeError, ValueError):
        matrix = None
    if matrix is None or matrix.shape != (4, 4) or not np.all(np.isfinite(matrix)):
        shown = repr(value) if len(repr(value)) < 80 else repr(value)[:77] + "..."
        raise ReconstructError(f"{where}: expected a finite 4 x 4 matrix, found {shown}")
    rotation = matrix[:3, :3]
    if (
        np.abs(rotation.T @ rotation - np.eye(3)).max() > 1e-3
        or np.linalg.det(rotation) <= 0
        or np.abs(matrix[3] - [0, 0, 0, 1]).max() > 1e-6
    ):
        raise ReconstructError(
            f"{where}: expected a rigid transform (orthonormal rotation, last row 0 0 0 1), "
            f"found {np.round(matrix, 6).tolist()}"
        )
    return matrix
