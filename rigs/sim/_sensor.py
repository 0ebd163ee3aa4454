"""The simulated camera's sensor: exposure time, photon shot noise, read noise, a full
well, an ADC and a camera response curve.

Why: with only an sRGB encoding at one exposure, nothing in the pipeline ever met a
highlight brighter than white or a shadow lost in noise. This model makes clipping and
noise depend on the exposure time, so that exposure bracketing, the response
calibration and the HDR merge are exercised against a known truth.

The chain per pixel and channel, for a shot at ``exposure_stops`` (exposure time
``t = exposure_s * 2**stops``):

1. signal ``x = radiance * camera.exposure * 2**stops`` (1 at the locked exposure is the
   8-bit path's white), electrons ``e = x * full_well_e``;
2. shot noise (Poisson, Gaussian-approximated: variance ``e``) and read noise
   (``read_noise_e``), then clipping to ``[0, full_well_e]`` (unless ``saturate`` is
   false);
3. the ADC: ``bit_depth`` bits, white level ``2**bit_depth - 1`` at the full well;
4. ``raw``: the ADC values as linear16; otherwise the response
   ``f(x) = ln(1 + k x) / ln(1 + k)`` and 8-bit quantisation. The curve is smooth,
   monotone and concave like a camera's tone curve (f(0) = 0, f(1) = 1, a finite slope
   ``k / ln(1 + k)`` at black as sRGB's linear toe has, highlights compressed), but not
   sRGB: with the default k = 30, f(0.18) = 0.54 where sRGB gives 0.46. (A pure gamma
   curve's infinite slope at black would leave 8-bit levels that no ADC value reaches.)

A pixel that sees any surface is never 0; the background stays exactly 0.
"""

from __future__ import annotations

import numpy as np

__all__ = ["IDEAL_HEADROOM", "expose", "response_curve", "response_inverse"]

# An ideal (non-saturating) raw sensor keeps its white this far below the 16-bit top.
IDEAL_HEADROOM = 16


def response_curve(x: np.ndarray, k: float) -> np.ndarray:
    """The simulated response f: linear signal over the full well -> [0, 1].

    Parameters
    ----------
    x : array, in [0, 1]
    k : float
        ``f(x) = ln(1 + k x) / ln(1 + k)``.
    """
    return np.log1p(k * np.clip(np.asarray(x, np.float64), 0.0, 1.0)) / np.log1p(k)


def response_inverse(v: np.ndarray, k: float) -> np.ndarray:
    """The inverse response f^-1: a response value in [0, 1] -> linear signal in [0, 1]."""
    v = np.clip(np.asarray(v, np.float64), 0.0, 1.0)
    return np.expm1(v * np.log1p(k)) / k


def expose(render, sensor, *, exposure: float, stops: float, rng: np.random.Generator):
    """A linear render through the sensor at ``stops`` from the locked exposure.

    Parameters
    ----------
    render : RenderResult
        ``radiance`` (h, w, 3) and ``coverage`` (h, w).
    sensor : rigs.SimSensorConfig
    exposure : float
        ``camera.exposure``: radiance to signal at the locked exposure.
    stops : float
    rng : numpy Generator
        The shot's noise.

    Returns
    -------
    image : (h, w, 3) uint8 (response, 8-bit) or uint16 (raw linear16)
    metadata : dict
        ``encoding``, ``exposure_s``, ``exposure_stops`` and, raw, ``white_level``.
    """
    full = float(sensor.full_well_e)
    electrons = render.radiance * (exposure * 2.0**stops * full)
    sigma = np.sqrt(np.maximum(electrons, 0.0) + sensor.read_noise_e**2)
    noisy = electrons + sigma * rng.standard_normal(electrons.shape)
    covered = (render.coverage > 0)[..., None]
    meta = {"exposure_s": float(sensor.exposure_s * 2.0**stops), "exposure_stops": float(stops)}
    if sensor.raw:
        white = 2**sensor.bit_depth - 1
        if not sensor.saturate:
            white = 65535 // IDEAL_HEADROOM
        top = 65535 if not sensor.saturate else white
        levels = np.clip(np.rint(noisy / full * white), 0, top)
        levels = np.where(covered, np.maximum(levels, 1), 0)
        return levels.astype(np.uint16), {"encoding": "linear16", "white_level": white, **meta}
    white = 2**sensor.bit_depth - 1
    adc = np.clip(np.rint(noisy / full * white), 0, white) / white
    value = response_curve(adc, sensor.response_k)
    levels = np.rint(value * 255.0)
    low = np.where(covered, 1.0, 0.0)
    high = np.where(covered, 255.0, 0.0)
    return np.clip(levels, low, high).astype(np.uint8), {"encoding": "srgb8", **meta}
