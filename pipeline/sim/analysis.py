"""Quick diagnostics of a simulated episode, used in the simulate stage's metrics and its tests.

`response_lag_s` is a plain least-squares time shift on a grid: a check that the rig behaves (the tip lags
the target by about 1/Kv), not the delay estimator. That one, with confidence intervals and the handling of
periodic ambiguity, belongs to the align stage.
"""

from __future__ import annotations

import math

import numpy as np

from pipeline.params import RigParams
from pipeline.sim.flexarm import servo_gains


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


# link 1 vertical, link 2 horizontal: the pose of the README's static sag and of the hand calculation
REFERENCE_POSE_RAD = (0.0, math.pi / 2, -math.pi / 2)


def hand_static_sag_m(rig: RigParams) -> float:
    """Tip sag with link 1 vertical and link 2 horizontal, by hand.

    Link 2 is a cantilever with a tip weight and its own weight; the moment it puts on the elbow also
    rotates joint 3 (servo spring and drive spring in series), joint 2 (same moment, link 1 is vertical)
    and bends link 1 under an end moment (rotation M·L1/EI1). Each rotation drops the tip by angle × L2.
    """
    g = rig.gravity_m_s2
    link1, link2 = rig.links
    i1 = math.pi * link1.radius_m**4 / 4
    i2 = math.pi * link2.radius_m**4 / 4
    w2 = link2.density_kg_m3 * math.pi * link2.radius_m**2 * g
    l2 = link2.length_m
    beam = rig.tip_mass_kg * g * l2**3 / (3 * link2.youngs_modulus_pa * i2) + w2 * l2**4 / (
        8 * link2.youngs_modulus_pa * i2
    )
    moment = rig.tip_mass_kg * g * l2 + w2 * l2**2 / 2
    servo_k, _ = servo_gains(rig)
    drive_k = np.asarray(rig.joints.drive_stiffness_nm_per_rad)
    compliance = sum(1 / servo_k[j] + 1 / drive_k[j] for j in (1, 2)) + link1.length_m / (
        link1.youngs_modulus_pa * i1
    )
    return beam + moment * compliance * l2
