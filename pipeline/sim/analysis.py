"""Quick diagnostics of a simulated episode, used in the simulate stage's metrics and its tests.

`response_lag_s` is a plain least-squares time shift on a grid: a check that the rig behaves (the tip lags
the target by about 1/Kv), not the delay estimator. That one, with confidence intervals and the handling of
periodic ambiguity, belongs to the align stage.
"""

from __future__ import annotations

import numpy as np


def response_lag_s(
    time_s: np.ndarray,
    reference: np.ndarray,
    response: np.ndarray,
    max_lag_s: float = 1.0,
    resolution_s: float = 5e-4,
    trim_s: float = 1.0,
) -> float:
    """The shift s ≥ 0 that best explains response(t) ≈ reference(t − s) + constant, over all columns."""
    reference = np.asarray(reference, dtype=float).reshape(len(time_s), -1)
    response = np.asarray(response, dtype=float).reshape(len(time_s), -1)
    keep = (time_s >= time_s[0] + max_lag_s + trim_s) & (time_s <= time_s[-1] - trim_s)
    if keep.sum() < 10:
        raise ValueError("episode too short for a lag estimate over this range")
    target = response[keep] - response[keep].mean(axis=0)
    shifts = np.arange(0.0, max_lag_s + resolution_s / 2, resolution_s)
    costs = np.empty(len(shifts))
    for i, shift in enumerate(shifts):
        moved = np.stack(
            [np.interp(time_s[keep] - shift, time_s, reference[:, k]) for k in range(reference.shape[1])],
            axis=1,
        )
        costs[i] = np.mean((target - (moved - moved.mean(axis=0))) ** 2)
    return float(shifts[int(np.argmin(costs))])


def tracking_rms_m(target: np.ndarray, actual: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((np.asarray(actual) - np.asarray(target)) ** 2, axis=-1))))
