"""Commanded trajectories: the seed's circle through rigid inverse kinematics, and identification
excitations (smooth band-limited random motions or multisines) around the circle's centre pose.

Each returns the command sampled at the controller's rate; the drive interpolates linearly between samples.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import signal

from pipeline.params import CircleParams, ExcitationParams, RigParams
from pipeline.sim import kinematics


@dataclass(frozen=True)
class Trajectory:
    """A commanded episode: time (n,), joint commands (n, 3) in rad, and the tip target (n, 3) in m if any."""

    name: str
    kind: str
    time_s: np.ndarray
    command_rad: np.ndarray
    tip_target_m: np.ndarray | None

    @property
    def duration_s(self) -> float:
        return float(self.time_s[-1])


def _smooth_step(x: np.ndarray) -> np.ndarray:
    """0 → 1 with zero slope at both ends (a raised cosine)."""
    x = np.clip(x, 0.0, 1.0)
    return 0.5 - 0.5 * np.cos(np.pi * x)


def circle_phase(time_s: np.ndarray, circle: CircleParams) -> np.ndarray:
    """Angle along the circle: hold, ramp the angular speed up, run, ramp down, hold. Total 2π·revolutions."""
    omega = 2 * np.pi / circle.period_s
    total = 2 * np.pi * circle.revolutions
    ramp = circle.ramp_s
    run = max(total / omega - ramp, 0.0)  # each cosine ramp covers omega*ramp/2 of angle
    t = time_s - circle.settle_s
    phase = np.zeros_like(time_s)
    if ramp > 0:
        up = (t > 0) & (t <= ramp)
        phase[up] = omega * (t[up] / 2 - ramp / (2 * np.pi) * np.sin(np.pi * t[up] / ramp))
    cruise = (t > ramp) & (t <= ramp + run)
    phase[cruise] = omega * ramp / 2 + omega * (t[cruise] - ramp)
    if ramp > 0:
        t_down = t - ramp - run
        down = (t_down > 0) & (t_down <= ramp)
        td = t_down[down]
        phase[down] = (
            omega * ramp / 2
            + omega * run
            + omega * (td - (td / 2 - ramp / (2 * np.pi) * np.sin(np.pi * td / ramp)))
        )
    phase[t > 2 * ramp + run] = total
    return phase


def circle_duration_s(circle: CircleParams) -> float:
    omega = 2 * np.pi / circle.period_s
    run = max(2 * np.pi * circle.revolutions / omega - circle.ramp_s, 0.0)
    return 2 * circle.settle_s + 2 * circle.ramp_s + run


def circle(
    rig: RigParams, circle_params: CircleParams, rate_hz: float, name: str = "circle_00"
) -> Trajectory:
    duration = circle_duration_s(circle_params)
    time_s = np.arange(round(duration * rate_hz) + 1) / rate_hz
    phase = circle_phase(time_s, circle_params)
    yc, zc = circle_params.centre_yz_m
    target = np.stack(
        [
            np.full_like(phase, circle_params.plane_x_m),
            yc + circle_params.radius_m * np.cos(phase),
            zc + circle_params.radius_m * np.sin(phase),
        ],
        axis=-1,
    )
    lengths = (rig.links[0].length_m, rig.links[1].length_m)
    command = kinematics.inverse(target, lengths, rig.shoulder_height_m)
    return Trajectory(name, "circle", time_s, command, target)


def centre_pose(rig: RigParams, circle_params: CircleParams) -> np.ndarray:
    yc, zc = circle_params.centre_yz_m
    lengths = (rig.links[0].length_m, rig.links[1].length_m)
    return kinematics.inverse(np.array([circle_params.plane_x_m, yc, zc]), lengths, rig.shoulder_height_m)


def excitation(
    rig: RigParams,
    circle_params: CircleParams,
    params: ExcitationParams,
    rate_hz: float,
    rng: np.random.Generator,
    name: str,
) -> Trajectory:
    """Joint motions around the centre pose, band-limited to `bandwidth_hz`, faded in and out over settle_s.

    smooth_random: white noise through a 4th-order Butterworth low-pass (zero phase), scaled so each joint's
    peak excursion is its amplitude. multisine: equal-amplitude sines on a frequency grid up to the
    bandwidth with random phases, scaled the same way.
    """
    n = round(params.duration_s * rate_hz) + 1
    time_s = np.arange(n) / rate_hz
    if params.kind == "smooth_random":
        sos = signal.butter(4, params.bandwidth_hz, fs=rate_hz, output="sos")
        motion = signal.sosfiltfilt(sos, rng.standard_normal((n, 3)), axis=0)
    else:
        freqs = np.arange(1, 1 + int(params.bandwidth_hz * params.duration_s)) / params.duration_s
        phases = rng.uniform(0, 2 * np.pi, size=(len(freqs), 3))
        motion = np.sin(2 * np.pi * freqs[None, :, None] * time_s[:, None, None] + phases[None]).sum(axis=1)
    fade = _smooth_step(time_s / max(params.settle_s, 1e-9)) * _smooth_step(
        (time_s[-1] - time_s) / max(params.settle_s, 1e-9)
    )
    motion *= fade[:, None]
    motion *= np.asarray(params.amplitude_rad) / np.max(np.abs(motion), axis=0)
    command = centre_pose(rig, circle_params)[None, :] + motion
    return Trajectory(name, params.kind, time_s, command, None)
