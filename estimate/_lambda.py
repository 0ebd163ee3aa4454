"""Choosing the thin-plate weight lambda by photos held out of the fit: every candidate
is fitted without every ``every``-th photo and scored by its RMS at their samples. Not in
Wood et al. 2000, which fixed lambda by hand (Sec. 4.2 defines E_lambda).
"""

from __future__ import annotations

import numpy as np

from ._data import _check_lam, _check_lumis
from ._lumisphere import EstimateError

__all__ = [
    "select_lambda",
]


# --------------------------------------------------------------------------------------
# Choosing lambda by held-out photos


def select_lambda(lumis, predict, lambdas, *, every: int = 5) -> tuple[float, list[dict]]:
    """The thin-plate weight that best predicts photos left out of the fit.

    Every ``every``-th photo (by sorted photo id) of ``lumis`` is set aside; for each
    candidate lambda the model is fitted to the other samples and evaluated at the
    set-aside samples' directions. The photos the report holds out are not involved:
    ``lumis`` holds the estimate's own photos only.

    Parameters
    ----------
    lumis : DataLumispheres
        Median-removed, reflected data lumispheres (typically the training set).
    predict : callable (fit_lumis, lam, point_idx, directions) -> (k, 3)
        Fits the method to ``fit_lumis`` with ``lam`` and evaluates point ``point_idx``
        at ``directions`` (in the frame of ``lumis``).
    lambdas : sequence of float > 0
    every : int >= 2

    Returns
    -------
    best : float, the lambda of least RMS over the set-aside samples
    curve : list of {"lambda", "validation_rms"} (linear RGB, one per candidate)

    Notes
    -----
    Not in the paper, which fixed lambda by hand. Measured (docs/estimate.md): the best
    lambda depends on the method and on how densely the photos sample each lumisphere.
    """
    lumis = _check_lumis(lumis)
    if int(every) < 2:
        raise EstimateError(f"every: expected >= 2, found {every}")
    lambdas = [_check_lam(lam) for lam in lambdas]
    if not lambdas:
        raise EstimateError("lambdas: expected at least one candidate, found none")
    photos = np.unique(lumis.photo_ids)
    if len(photos) < 2:
        raise EstimateError(
            f"lumis: expected samples from at least 2 photos to choose lambda, found {len(photos)}"
        )
    aside = np.isin(lumis.photo_ids, photos[:: int(every)])
    fit_part = lumis.select_samples(~aside)
    points = lumis.sample_points()[aside]
    # Set-aside samples of points that keep no fitting sample predict nothing: skipped.
    seen = fit_part.counts[points] > 0
    points, directions = points[seen], lumis.directions[aside][seen]
    truth = lumis.colors[aside][seen].astype(np.float64)
    if len(points) == 0:
        raise EstimateError("lumis: no set-aside sample has a fitted point; cannot choose lambda")
    curve = []
    for lam in lambdas:
        predicted = np.asarray(predict(fit_part, lam, points, directions), np.float64)
        rms = float(np.sqrt(np.mean((predicted - truth) ** 2)))
        curve.append({"lambda": lam, "validation_rms": round(rms, 6)})
    best = min(curve, key=lambda c: c["validation_rms"])["lambda"]
    return best, curve
