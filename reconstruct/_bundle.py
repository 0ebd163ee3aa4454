"""Photos-only bundle adjustment: every pose and every track point at once, against
the photos' pose priors (``cameras --photos-only``).

The unknowns are each photo's ``world_from_cam`` (its rotation, updated on the right, in
the camera's frame, and its centre) and each track's 3D point. The cost is the
reprojection error of every observation plus, per photo, a Gaussian prior on its
rotation and centre: the priors fix the gauge, the similarity that photos alone cannot
(with 1 degree and 10 mm priors against sub-pixel observations they hardly touch the
relative poses). It is minimised by Levenberg-Marquardt on the normal equations with the
points eliminated (Schur complement: one dense 6n x 6n system for n photos), with
analytic Jacobians.

Outliers are handled in graduated rounds: Huber (by iteratively re-weighted least
squares) with a wide scale first, observations beyond the round's threshold dropped,
scale and threshold halved each round down to ``outlier_px``, then least squares on the
inliers until no observation is dropped. Dropping at ``outlier_px`` straight away
discards the good observations of photos still far from home, and such a photo can
settle on a wrong pose with the observations that pose explains. A step that carries a
point behind a camera is not refused: that observation costs a fixed amount and is
dropped after the round.

An earlier photos-only solver alternated resection and intersection (points from the
poses, then poses against the points): alternation creeps along the problem's shallow
valleys, and on the templeRing it stopped by its priors.

Where the photos' outlines are given (``tangency``, :mod:`reconstruct._tangency`), their
epipolar tangencies join the cost: residuals between pairs of poses only (no points), in
units of their own sigma, through the same Huber scale and outlier rounds as the
reprojection errors; their normal equations add to the Schur complement's diagonal
blocks and, between the two photos of each pair, off them. A photo they pin may then be
solved with fewer feature inliers than ``min_inliers`` (a textureless view).

Observations are compared in the ideal (undistorted) pinhole image: each keypoint is
undistorted once, so that the Jacobians are the pinhole's; without lens distortion the
residuals are the pixel errors themselves.

A photo fails (``status``) when it keeps too few inlier observations; when its RMS is
too large, or large against the other photos'; when it lost too many observations as
outliers (both: a wrong pose keeps only the observations it explains); or when the
photos do not pin its rotation: its standard deviation from its own observations, with
the points eliminated and the other photos held (the Schur complement's diagonal block,
priors left out), above ``max_rotation_sigma_deg`` (a photo seen through few or bunched
features may sit wherever its prior put it).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from rigs import CameraIntrinsics

from ._features import Tracks

__all__ = ["BundleOptions", "BundleResult", "bundle_adjust"]

Progress = Callable[[int, int, str], None]


@dataclass(frozen=True)
class BundleOptions:
    """Photos-only bundle-adjustment settings.

    Attributes
    ----------
    prior_rotation_deg, prior_translation_m : float
        Standard deviations of the pose priors (per axis).
    loss_scale_px : float
        Huber scale of the reprojection residuals in the last robust round (earlier
        rounds scale it with their outlier threshold).
    outlier_px, start_outlier_px : float
        Observations whose reprojection error exceeds a round's threshold are dropped:
        ``start_outlier_px`` after the first round, halved each round down to
        ``outlier_px``.
    min_angle_deg : float
        Tracks whose rays span less than this (at the start) are left out: their depth
        is not determined.
    rounds : int
        Rounds of solve-then-drop-outliers at most.
    max_iterations : int
        Levenberg-Marquardt iterations per round at most.
    tolerance : float
        A round ends when an iteration lowers the cost by less than this fraction.
    min_inliers : int
        A photo with fewer inlier observations fails.
    max_rms_px : float
        A photo whose reprojection RMS exceeds this fails.
    max_rms_ratio : float
        A photo whose reprojection RMS exceeds this multiple of the photos' median fails
        (its observations disagree with the rest: a wrong pose that kept the
        observations it could explain).
    max_outlier_fraction : float
        A photo that lost more than this fraction of its observations as outliers fails
        (likewise).
    max_rotation_sigma_deg : float
        A photo whose rotation the observations pin less well than this (one standard
        deviation, the other photos held) fails.
    min_tangents : int
        With outlines: a photo with fewer inlier observations than ``min_inliers`` is
        still solved when it keeps at least this many tangency residuals (and they pin
        its rotation).
    """

    prior_rotation_deg: float = 1.0
    prior_translation_m: float = 0.01
    loss_scale_px: float = 1.0
    outlier_px: float = 2.0
    start_outlier_px: float = 16.0
    min_angle_deg: float = 1.0
    rounds: int = 8
    max_iterations: int = 50
    tolerance: float = 1e-10
    min_inliers: int = 20
    max_rms_px: float = 2.0
    max_rms_ratio: float = 2.0
    max_outlier_fraction: float = 0.2
    max_rotation_sigma_deg: float = 0.2
    min_tangents: int = 8


@dataclass
class BundleResult:
    """Refined poses, points and per-photo statistics.

    Attributes
    ----------
    world_from_cams : (n, 4, 4)
    points : (t, 3) world frame; NaN for tracks left out
    rms_px : (n,) reprojection RMS over each photo's inliers (NaN: none)
    inliers : (n,) int
    rotation_sigma_deg : (n,) the rotation's standard deviation (largest axis), the other
        photos held; inf where the photo has no observations
    status : list of str, ``"ok"`` or ``"failed: ..."``
    history : list of dict, per round
    """

    world_from_cams: np.ndarray
    points: np.ndarray
    rms_px: np.ndarray
    inliers: np.ndarray
    rotation_sigma_deg: np.ndarray
    status: list
    history: list = field(default_factory=list)


# -- small helpers -------------------------------------------------------------------------


def _skew(v: np.ndarray) -> np.ndarray:
    """(..., 3, 3) cross-product matrices of (..., 3) vectors."""
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out


def _exp(w: np.ndarray) -> np.ndarray:
    return Rotation.from_rotvec(w.reshape(-1, 3)).as_matrix().reshape(w.shape[:-1] + (3, 3))


def _log(R: np.ndarray) -> np.ndarray:
    return Rotation.from_matrix(R.reshape(-1, 3, 3)).as_rotvec().reshape(R.shape[:-2] + (3,))


def _right_jacobian_inv(phi: np.ndarray) -> np.ndarray:
    """(..., 3, 3) inverse right Jacobians of SO(3): d log(R exp(dw)) / d dw at R = exp(phi)."""
    theta = np.linalg.norm(phi, axis=-1)[..., None, None]
    K = _skew(phi)
    small = theta < 1e-6
    t = np.where(small, 1.0, theta)
    coeff = np.where(small, 1.0 / 12.0, 1.0 / t**2 - (1 + np.cos(t)) / (2 * t * np.sin(t)))
    return np.eye(3) + 0.5 * K + coeff * (K @ K)


def _poses(R: np.ndarray, C: np.ndarray) -> np.ndarray:
    """world_from_cam (n, 4, 4) from rotations (n, 3, 3) and centres (n, 3)."""
    out = np.tile(np.eye(4), (len(R), 1, 1))
    out[:, :3, :3], out[:, :3, 3] = R, C
    return out


def _inv3(V: np.ndarray) -> np.ndarray:
    """Inverses of (t, 3, 3) symmetric positive (semi-)definite blocks, with a tiny
    ridge so that a point seen along one line only does not break the solve."""
    ridge = 1e-12 * np.einsum("tii->t", V)[:, None, None] * np.eye(3)
    return np.linalg.inv(V + ridge + 1e-300 * np.eye(3))


def _sum_by(index: np.ndarray, values: np.ndarray, size: int) -> np.ndarray:
    """``out[i] = sum of values[index == i]``, (size, ...) (np.add.at, but fast)."""
    flat = values.reshape(len(values), int(np.prod(values.shape[1:])))
    out = np.empty((size, flat.shape[1]))
    for j in range(flat.shape[1]):
        out[:, j] = np.bincount(index, weights=flat[:, j], minlength=size)
    return out.reshape((size,) + values.shape[1:])


def _huber_weights(norm: np.ndarray, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """IRLS weights and the Huber cost of residual norms (per observation)."""
    if not np.isfinite(scale):
        return np.ones_like(norm), 0.5 * norm**2
    inside = norm <= scale
    weight = np.where(inside, 1.0, scale / np.maximum(norm, 1e-300))
    cost = np.where(inside, 0.5 * norm**2, scale * norm - 0.5 * scale**2)
    return weight, cost


@dataclass
class _Problem:
    """Observations of the tracks kept, in ideal pinhole pixels."""

    photo: np.ndarray  # (k,)
    track: np.ndarray  # (k,) into the compact point list
    ideal: np.ndarray  # (k, 2) undistorted pixels
    num_points: int


def _make_problem(photo, track, ideal) -> _Problem:
    used, compact = np.unique(track, return_inverse=True)
    return _Problem(photo, compact, ideal, len(used)), used


class _Solver:
    """Levenberg-Marquardt with the points eliminated, for one set of observations."""

    def __init__(self, problem, K, num_photos, prior_R, prior_C, options, scale, tolerance, cap,
                 tangency=None):  # fmt: skip
        self.p = problem
        self.tangency = tangency
        self._pair_blocks = None
        self.fx, self.fy, self.cx, self.cy = K
        self.n = num_photos
        self.prior_R = prior_R
        self.prior_C = prior_C
        self.sr = np.radians(options.prior_rotation_deg)
        self.st = options.prior_translation_m
        self.scale = scale
        self.tolerance = tolerance
        self.cap = cap
        self.options = options
        self._csr = None

    # residuals and Jacobians ---------------------------------------------------------
    def residuals(self, R, C, X):
        p = self.p
        xc = np.einsum("kji,kj->ki", R[p.photo], X[p.track] - C[p.photo])  # R^T (X - C)
        z = xc[:, 2]
        uv = np.stack([self.fx * xc[:, 0] / z + self.cx, self.fy * xc[:, 1] / z + self.cy], axis=1)
        return uv - p.ideal, xc

    def _robust(self, r, xc):
        """IRLS weights and costs per observation. An observation whose point has gone
        behind its camera (a poorly triangulated track that a step flung through it)
        costs as much as an error of ``cap`` and weighs nothing, rather than making the
        whole step fail; it is dropped after the round."""
        lost = ~(xc[:, 2] > 0) | ~np.isfinite(r).all(axis=1)
        norm = np.where(lost, self.cap, np.linalg.norm(np.nan_to_num(r), axis=1))
        weight, cost = _huber_weights(norm, self.scale)
        weight[lost] = 0.0
        return weight, cost, lost

    def cost(self, R, C, X) -> float:
        r, xc = self.residuals(R, C, X)
        _, c, _ = self._robust(r, xc)
        phi = _log(np.einsum("nji,njk->nik", self.prior_R, R)) / self.sr
        dc = (C - self.prior_C) / self.st
        return float(c.sum() + self._tangency_cost(R, C) + 0.5 * np.sum(phi**2)
                     + 0.5 * np.sum(dc**2))  # fmt: skip

    def _tangency_cost(self, R, C) -> float:
        if self.tangency is None:
            return 0.0
        r, valid, _ = self.tangency.residuals(_poses(R, C))
        _, cost = _huber_weights(np.where(valid, np.abs(r), self.cap), self.scale)
        return float(cost.sum())

    def _add_tangency(self, R, C, U, g_c):
        """The tangency residuals' normal equations: their diagonal blocks into ``U`` and
        gradient into ``g_c`` (in place); the blocks between photos kept for
        :meth:`reduced` (dense, 6n x 6n)."""
        n = self.n
        self._pair_blocks = np.zeros((6 * n, 6 * n))
        if self.tangency is None or len(self.tangency.keys) == 0:
            return
        r, J, valid, t = self.tangency.linearise(_poses(R, C))
        weight, _ = _huber_weights(np.abs(r), self.scale)
        weight = np.where(valid, weight, 0.0)
        Ji, Jj = J[:, :6], J[:, 6:]
        wi, wj = Ji * weight[:, None], Jj * weight[:, None]
        U += _sum_by(t.i, wi[:, :, None] * Ji[:, None, :], n)
        U += _sum_by(t.j, wj[:, :, None] * Jj[:, None, :], n)
        g_c += _sum_by(t.i, wi * r[:, None], n) + _sum_by(t.j, wj * r[:, None], n)
        cross = np.zeros((n, n, 6, 6))
        np.add.at(cross, (t.i, t.j), wi[:, :, None] * Jj[:, None, :])
        cross = cross + np.swapaxes(np.swapaxes(cross, 0, 1), 2, 3)
        self._pair_blocks = cross.transpose(0, 2, 1, 3).reshape(6 * n, 6 * n)

    def linearise(self, R, C, X):
        """Normal-equation blocks: U (n, 6, 6), V (t, 3, 3), W (k, 6, 3), g_c, g_p."""
        p = self.p
        r, xc = self.residuals(R, C, X)
        weight, _, lost = self._robust(r, xc)
        r = np.where(lost[:, None], 0.0, r)
        xc = np.where(lost[:, None], [0.0, 0.0, 1.0], xc)
        x, y, z = xc[:, 0], xc[:, 1], xc[:, 2]
        Jp = np.zeros((len(z), 2, 3))
        Jp[:, 0, 0] = self.fx / z
        Jp[:, 0, 2] = -self.fx * x / z**2
        Jp[:, 1, 1] = self.fy / z
        Jp[:, 1, 2] = -self.fy * y / z**2
        Rt = np.swapaxes(R[p.photo], 1, 2)
        J_X = Jp @ Rt  # (k, 2, 3)
        A = np.concatenate([Jp @ _skew(xc), -J_X], axis=2)  # (k, 2, 6): d/d(dw, dC)
        wA = A * weight[:, None, None]
        wJ_X = J_X * weight[:, None, None]
        At = np.swapaxes(wA, 1, 2)
        U = _sum_by(p.photo, At @ A, self.n)
        g_c = _sum_by(p.photo, (At @ r[:, :, None])[:, :, 0], self.n)
        J_Xt = np.swapaxes(wJ_X, 1, 2)
        V = _sum_by(p.track, J_Xt @ J_X, p.num_points)
        g_p = _sum_by(p.track, (J_Xt @ r[:, :, None])[:, :, 0], p.num_points)
        W = At @ J_X  # (k, 6, 3)
        # Priors.
        phi = _log(np.einsum("nji,njk->nik", self.prior_R, R))
        Jr = _right_jacobian_inv(phi) / self.sr
        U[:, :3, :3] += np.einsum("nri,nrj->nij", Jr, Jr)
        g_c[:, :3] += np.einsum("nri,nr->ni", Jr, phi / self.sr)
        U[:, 3:, 3:] += np.eye(3) / self.st**2
        g_c[:, 3:] += (C - self.prior_C) / self.st**2
        self._add_tangency(R, C, U, g_c)
        return U, V, W, g_c, g_p

    def _structure(self):
        """CSR index arrays of B (6n x 3t, the W blocks) and of B^T, and where each
        entry of W's flattened values goes in them (fixed for the observations)."""
        p = self.p
        rows = (6 * p.photo[:, None, None] + np.arange(6)[None, :, None]).repeat(3, axis=2)
        cols = (3 * p.track[:, None, None] + np.arange(3)[None, None, :]).repeat(6, axis=1)
        rows, cols = rows.ravel(), cols.ravel()
        out = []
        for a, b, size in ((rows, cols, 6 * self.n), (cols, rows, 3 * p.num_points)):
            order = np.lexsort((b, a))
            indptr = np.concatenate([[0], np.cumsum(np.bincount(a, minlength=size))])
            out.append((order, b[order], indptr))
        return out

    def reduced(self, U, V, W):
        """Schur complement S (6n, 6n) dense, V's inverses and W V^-1 (k, 6, 3)."""
        from scipy.sparse import csr_matrix

        p = self.p
        if self._csr is None:
            self._csr = self._structure()
        (order, indices, indptr), (order_t, indices_t, indptr_t) = self._csr
        Vinv = _inv3(V)
        WV = W @ Vinv[p.track]  # (k, 6, 3)
        shape = (6 * self.n, 3 * p.num_points)
        BV = csr_matrix((WV.ravel()[order], indices, indptr), shape=shape)
        Bt = csr_matrix((W.ravel()[order_t], indices_t, indptr_t), shape=shape[::-1])
        S = -(BV @ Bt).toarray()
        if self._pair_blocks is not None:
            S += self._pair_blocks
        for i in range(self.n):
            S[6 * i : 6 * i + 6, 6 * i : 6 * i + 6] += U[i]
        return S, Vinv, WV

    def step(self, U, V, W, g_c, g_p, lam):
        p = self.p
        Ud = U + lam * np.einsum("nii->ni", U)[:, :, None] * np.eye(6)
        Vd = V + lam * np.einsum("tii->ti", V)[:, :, None] * np.eye(3)
        S, Vinv, WV = self.reduced(Ud, Vd, W)
        b = _sum_by(p.photo, (WV @ g_p[p.track][:, :, None])[:, :, 0], self.n) - g_c
        try:
            dc = np.linalg.solve(S, b.ravel()).reshape(self.n, 6)
        except np.linalg.LinAlgError:
            return None, None
        Wt_dc = (np.swapaxes(W, 1, 2) @ dc[p.photo][:, :, None])[:, :, 0]
        rhs = -g_p - _sum_by(p.track, Wt_dc, p.num_points)
        dp = (Vinv @ rhs[:, :, None])[:, :, 0]
        return dc, dp

    def solve(self, R, C, X):
        lam = 1e-4
        cost = self.cost(R, C, X)
        iterations = 0
        while iterations < self.options.max_iterations:
            iterations += 1
            U, V, W, g_c, g_p = self.linearise(R, C, X)
            improved = False
            while lam < 1e12:
                dc, dp = self.step(U, V, W, g_c, g_p, lam)
                if dc is None:
                    lam *= 10
                    continue
                R_new = R @ _exp(dc[:, :3])
                C_new = C + dc[:, 3:]
                X_new = X + dp
                new = self.cost(R_new, C_new, X_new)
                if new < cost:
                    improved = True
                    break
                lam *= 10
            if not improved:
                break
            done = (cost - new) <= self.tolerance * cost
            R, C, X, cost = R_new, C_new, X_new, new
            lam = max(lam / 10, 1e-12)
            if done:
                break
        return R, C, X, cost, iterations

    def rotation_sigma_deg(self, R, C, X) -> np.ndarray:
        """Per photo: largest rotation standard deviation from its observations alone
        (points eliminated, other photos held; no prior)."""
        p = self.p
        U, V, W, _, _ = self.linearise(R, C, X)
        # Take the priors back out of U.
        phi = _log(np.einsum("nji,njk->nik", self.prior_R, R))
        Jr = _right_jacobian_inv(phi) / self.sr
        U[:, :3, :3] -= np.einsum("nri,nrj->nij", Jr, Jr)
        U[:, 3:, 3:] -= np.eye(3) / self.st**2
        Vinv = _inv3(V)
        # A track has one observation per photo: the diagonal block of the Schur
        # complement is U_i - sum over photo i's observations of W V^-1 W^T.
        blocks = W @ Vinv[p.track] @ np.swapaxes(W, 1, 2)
        D = U - _sum_by(p.photo, blocks, self.n)
        sigma = np.full(self.n, np.inf)
        for i in range(self.n):
            try:
                cov = np.linalg.inv(D[i])
            except np.linalg.LinAlgError:
                continue
            d = np.diag(cov)[:3]
            if np.all(d > 0):
                sigma[i] = float(np.degrees(np.sqrt(d.max())))
        return sigma


def bundle_adjust(
    tracks: Tracks,
    intrinsics: CameraIntrinsics,
    world_from_cams0: np.ndarray,
    priors: np.ndarray,
    *,
    options: BundleOptions = BundleOptions(),
    progress: Progress | None = None,
    tangency=None,
) -> BundleResult:
    """Refine every pose and track point against the photos and the pose priors.

    Parameters
    ----------
    tracks : Tracks
    intrinsics : CameraIntrinsics
        Shared by every photo, held fixed.
    world_from_cams0 : (n, 4, 4)
        Start poses (usually the priors).
    priors : (n, 4, 4)
        Prior ``world_from_cam`` of each photo.
    tangency : TangencyTerm, optional
        The outlines' epipolar tangencies (:mod:`reconstruct._tangency`), residuals beside
        the reprojection errors, with the same robust rounds.
    """
    from ._tracks import _inv, triangulate

    n = len(world_from_cams0)
    R = np.array(world_from_cams0[:, :3, :3], float)
    C = np.array(world_from_cams0[:, :3, 3], float)
    rays = intrinsics.pixel_rays(tracks.pixel)
    ideal = np.stack(
        [
            intrinsics.fx * rays[:, 0] / rays[:, 2] + intrinsics.cx,
            intrinsics.fy * rays[:, 1] / rays[:, 2] + intrinsics.cy,
        ],
        axis=1,
    )
    if tracks.num_tracks:
        points, angle = triangulate(tracks, _inv(world_from_cams0), intrinsics)
    else:  # outlines only
        points, angle = np.zeros((0, 3)), np.zeros(0)
    keep_track = np.isfinite(points).all(axis=1) & (angle >= options.min_angle_deg)
    active = keep_track[tracks.track]
    candidates = np.bincount(tracks.photo[active], minlength=n)
    K = (intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy)
    prior_R, prior_C = priors[:, :3, :3], priors[:, :3, 3]
    X_all = points.copy()
    history = []
    solver = None
    for round_ in range(options.rounds):
        # Tracks need two observations.
        counts = np.bincount(tracks.track[active], minlength=tracks.num_tracks)
        active &= counts[tracks.track] >= 2
        obs = np.flatnonzero(active)
        problem, used = _make_problem(tracks.photo[obs], tracks.track[obs], ideal[obs])
        # Graduated: Huber with a wide scale first, observations far off dropped, the
        # scale and the threshold halved each round down to outlier_px (dropping at
        # outlier_px from the start throws away the good observations of photos that
        # are still far from home, and a photo can then settle on a wrong pose). Huber
        # rounds run to a loose tolerance (re-weighting converges only linearly); once
        # the threshold is outlier_px, the inliers are fitted by least squares.
        threshold = max(options.outlier_px, options.start_outlier_px / 2**round_)
        final = threshold <= options.outlier_px
        scale = np.inf if final else options.loss_scale_px * threshold / options.outlier_px
        tolerance = options.tolerance if final else 1e-4
        if tangency is not None:
            tangency.refresh(_poses(R, C))
        solver = _Solver(problem, K, n, prior_R, prior_C, options, scale, tolerance,
                         2 * threshold, tangency)  # fmt: skip
        R, C, X, cost, iterations = solver.solve(R, C, X_all[used])
        X_all[used] = X
        r, xc = solver.residuals(R, C, X)
        err = np.where(xc[:, 2] > 0, np.linalg.norm(r, axis=1), np.inf)
        bad = ~(err <= threshold)
        history.append(
            {
                "round": round_ + 1,
                "observations": int(len(obs) - bad.sum()),
                "points": int(problem.num_points),
                "iterations": int(iterations),
                "rms_px": float(np.sqrt(np.mean(err[~bad] ** 2))) if np.any(~bad) else np.nan,
                "median_px": float(np.median(err[~bad])) if np.any(~bad) else np.nan,
                "dropped": int(bad.sum()),
            }
        )
        if tangency is not None:
            history[-1]["tangents"] = len(tangency.keys)
            history[-1]["tangents_dropped"] = tangency.drop(_poses(R, C), threshold)
            r_t, _, _ = tangency.residuals(_poses(R, C))
            history[-1]["tangents_rms_px"] = (
                float(tangency.options.sigma_px * np.sqrt(np.mean(r_t**2))) if len(r_t) else np.nan
            )
        if progress is not None:
            progress(
                round_ + 1,
                options.rounds,
                f"bundle round {round_ + 1}: rms {history[-1]['rms_px']:.3f} px, "
                f"{int(bad.sum())} dropped",
            )
        active[obs[bad]] = False
        tangents_dropped = tangency is not None and history[-1]["tangents_dropped"] > 0
        if final and not np.any(bad) and not tangents_dropped:
            break
    # Final statistics over the observations kept (the last round's inliers).
    counts = np.bincount(tracks.track[active], minlength=tracks.num_tracks)
    active &= counts[tracks.track] >= 2
    obs = np.flatnonzero(active)
    problem, used = _make_problem(tracks.photo[obs], tracks.track[obs], ideal[obs])
    solver = _Solver(
        problem,
        K,
        n,
        prior_R,
        prior_C,
        options,
        np.inf,
        options.tolerance,
        options.outlier_px,
        tangency,
    )
    world_from_cams = np.tile(np.eye(4), (n, 1, 1))
    world_from_cams[:, :3, :3] = R
    world_from_cams[:, :3, 3] = C
    points_out = np.full((tracks.num_tracks, 3), np.nan)
    points_out[used] = X_all[used]
    cfw = _inv(world_from_cams)
    cam = np.einsum("kij,kj->ki", cfw[tracks.photo[obs], :3, :3], points_out[tracks.track[obs]])
    cam += cfw[tracks.photo[obs], :3, 3]
    e = np.linalg.norm(intrinsics.project(cam) - tracks.pixel[obs], axis=1)
    photo = tracks.photo[obs]
    inliers = np.bincount(photo, minlength=n)
    sums = np.bincount(photo, weights=e**2, minlength=n)
    rms = np.full(n, np.nan)
    rms[inliers > 0] = np.sqrt(sums[inliers > 0] / inliers[inliers > 0])
    pinned = len(obs) or tangency is not None
    sigma = solver.rotation_sigma_deg(R, C, X_all[used]) if pinned else np.full(n, np.inf)
    typical = float(np.nanmedian(rms)) if np.any(np.isfinite(rms)) else np.nan
    dropped = 1.0 - inliers / np.maximum(candidates, 1)
    tangents = tangency.counts(n) if tangency is not None else np.zeros(n, np.int64)
    pinned_by_outline = tangents >= options.min_tangents
    by_outline = (inliers < options.min_inliers) & pinned_by_outline
    # A wrong pose that kept only the observations it explains is what the outlier
    # fraction detects; where the outlines pin the photo they detect it instead (and
    # matches searched along epipolar lines are mostly candidates, not verified).
    dropped[pinned_by_outline] = 0.0
    status = []
    for i in range(n):
        if inliers[i] < options.min_inliers and not by_outline[i]:
            status.append(f"failed: {inliers[i]} inlier observations (need {options.min_inliers})")
        elif rms[i] > options.max_rms_px:
            status.append(f"failed: reprojection RMS {rms[i]:.2f} px (limit {options.max_rms_px})")
        elif rms[i] > options.max_rms_ratio * typical:
            status.append(
                f"failed: reprojection RMS {rms[i]:.2f} px, over {options.max_rms_ratio:g} times "
                f"the photos' median ({typical:.2f} px)"
            )
        elif dropped[i] > options.max_outlier_fraction:
            status.append(
                f"failed: {100 * dropped[i]:.0f} % of its observations are outliers (limit "
                f"{100 * options.max_outlier_fraction:.0f} %)"
            )
        elif not sigma[i] <= options.max_rotation_sigma_deg:
            status.append(
                f"failed: rotation not pinned by the photos ({sigma[i]:.3f} degrees standard "
                f"deviation, limit {options.max_rotation_sigma_deg})"
            )
        else:
            status.append("ok")
    return BundleResult(world_from_cams, points_out, rms, inliers, sigma, status, history)
