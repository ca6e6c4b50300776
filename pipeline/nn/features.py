"""Derived regressors: the features a system-identification engineer builds from raw channels before any
fit, computed once per episode from the recorded inputs and then tapped like a raw channel.

- velocity and acceleration, by a declared Butterworth low-pass and a difference. Causal: the filter run
  forward from rest at the first sample, then a backward difference (what a controller in the loop could
  compute at t; it lags by the filter's group delay). Zero-phase: filtfilt and a central difference (no lag,
  but it reads the future: offline identification only). Differentiating a measured signal amplifies its
  noise by (2π f)^k at frequency f, so the filter is required, never implicit (Ljung, System
  Identification, 2nd ed., §14.2; Swevers et al., "Dynamic model identification for industrial robots",
  IEEE Control Systems 27(5), 2007, filter positions before differencing for inverse-dynamics models);
- sign and absolute value: Coulomb friction F_c·sign(q̇) is linear in its parameter once sign(q̇) is a
  regressor, so least squares identifies it (the physically parameterised inverse-dynamics model);
- products of two channels: bilinear terms (a velocity times a position, a load times a speed);
- the rig's rigid forward or inverse kinematics (`pipeline.sim.kinematics`, the model align and export
  use): a model of the tip position then starts from FK(command), which a linear map of raw joint
  angles cannot represent.

A feature's frames are valid where every frame it reads is: a causal filtered derivative reads its whole
past, so after an invalid frame (and at the episode's start) its next `settle_frames` are marked invalid
(order · fps / cutoff frames: a Butterworth of that order settles within about order / cutoff seconds);
a zero-phase one also before it. These frames, forward and back, count in the model's memory
(`pipeline.nn.spec.Spec.memory`), so contiguous blocks of a split never share a frame through a feature.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import signal

from pipeline.errors import FlexidError
from pipeline.sim import kinematics


@dataclass(frozen=True)
class Reach:
    """Frames a feature reads before (back) and after (forward) the frame it is computed at."""

    back: int = 0
    forward: int = 0

    def __add__(self, other: Reach) -> Reach:
        return Reach(self.back + other.back, self.forward + other.forward)

    def union(self, other: Reach) -> Reach:
        return Reach(max(self.back, other.back), max(self.forward, other.forward))


def settle_frames(order: int, cutoff_hz: float, fps: float) -> int:
    """Frames a Butterworth low-pass of `order` at `cutoff_hz` takes to forget its initial state."""
    return math.ceil(order * fps / cutoff_hz)


def check_cutoff(cutoff_hz: float, fps: float, where: str) -> None:
    if not 0 < cutoff_hz < fps / 2:
        raise FlexidError(
            f"{where}: cutoff_hz {cutoff_hz} must lie below the Nyquist frequency {fps / 2:g} Hz "
            f"of the dataset's {fps:g} frames/s"
        )


def derivative_reach(degree: int, fps: float, cutoff_hz: float, order: int, phase: str) -> Reach:
    """Frames a filtered derivative reads around its estimate: the filter's settling, and the difference's
    stencil (backward: `degree` frames before; central: one frame each side)."""
    settle = settle_frames(order, cutoff_hz, fps)
    if phase == "causal":
        return Reach(back=settle + degree)
    return Reach(back=settle + 1, forward=settle + 1)


def derivative(
    x: np.ndarray, degree: int, fps: float, cutoff_hz: float, order: int, phase: str
) -> tuple[np.ndarray, Reach]:
    """The `degree`-th time derivative (1: velocity, 2: acceleration) of each column of x (T, n), per
    second, of the Butterworth-filtered signal; and the frames it reads around each estimate."""
    x = np.asarray(x, dtype=np.float64)
    b, a = signal.butter(order, cutoff_hz, fs=fps)
    reach = derivative_reach(degree, fps, cutoff_hz, order, phase)
    if phase == "causal":
        # from rest at the first sample: no start-up transient from an implicit zero history
        zi = signal.lfilter_zi(b, a)[:, None] * x[:1]
        smooth, _ = signal.lfilter(b, a, x, axis=0, zi=zi)
        out = np.zeros_like(smooth)
        if degree == 1:
            out[1:] = (smooth[1:] - smooth[:-1]) * fps
        else:
            out[2:] = (smooth[2:] - 2 * smooth[1:-1] + smooth[:-2]) * fps**2
        return out, reach
    if len(x) <= 3 * max(len(a), len(b)):
        raise FlexidError(
            f"a zero-phase filter needs more than {3 * max(len(a), len(b))} frames, got {len(x)}"
        )
    smooth = signal.filtfilt(b, a, x, axis=0)
    out = np.zeros_like(smooth)
    if degree == 1:
        out[1:-1] = (smooth[2:] - smooth[:-2]) * (fps / 2)
    else:
        out[1:-1] = (smooth[2:] - 2 * smooth[1:-1] + smooth[:-2]) * fps**2
    out[0], out[-1] = out[1], out[-2]
    return out, reach


def product(a: np.ndarray, b: np.ndarray, where: str) -> np.ndarray:
    """Channel by channel, or one channel times each of the other's."""
    if a.shape[1] != b.shape[1] and 1 not in (a.shape[1], b.shape[1]):
        raise FlexidError(
            f"{where}: product of {a.shape[1]} and {b.shape[1]} channels: give equal counts or one channel"
        )
    return a * b


def rigid_kinematics(
    x: np.ndarray, op: str, link_lengths_m: list[float], shoulder_height_m: float, where: str
):
    """Rigid FK (joint angles → tip, m) or IK (tip → joint angles, rad, elbow up as the commands use)."""
    if x.shape[1] != 3:
        raise FlexidError(
            f"{where}: {op} reads 3 channels (joint angles or a tip position), got {x.shape[1]}"
        )
    lengths = (float(link_lengths_m[0]), float(link_lengths_m[1]))
    if op == "forward_kinematics":
        return kinematics.forward(x, lengths, shoulder_height_m)
    try:
        return kinematics.inverse(x, lengths, shoulder_height_m)
    except FlexidError as error:
        raise FlexidError(f"{where}: {error}") from None


def valid_after(valid: np.ndarray, reach: Reach) -> np.ndarray:
    """Frames whose whole `reach` (back and forward) lies inside the episode and holds only valid frames."""
    n = len(valid)
    bad = np.concatenate([[0], np.cumsum(~np.asarray(valid, bool))])  # bad[i]: invalid frames before i
    t = np.arange(n)
    lo, hi = t - reach.back, t + reach.forward
    inside = (lo >= 0) & (hi < n)
    out = np.zeros(n, bool)
    out[inside] = bad[hi[inside] + 1] - bad[lo[inside]] == 0
    return out
