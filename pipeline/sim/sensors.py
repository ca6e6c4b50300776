"""The rig's sensors, applied to what the simulated arm did: each at its own rate and clock, with the
defects a real one has (encoder quantisation, strain-gauge noise through a bridge, tracker noise, a
tracker clock offset and occlusion dropouts)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.params import RigParams, SensorParams
from pipeline.sim.flexarm import SimResult
from pipeline.sources import units


@dataclass(frozen=True)
class Stream:
    """One sensor stream on the rig's clock: times (n,) in s from the episode start, values (n, k)."""

    time_s: np.ndarray
    values: np.ndarray
    names: tuple[str, ...]


@dataclass(frozen=True)
class TrackerStream:
    """Motion capture of the tip marker. `tracker_time_s` is the tracker's own clock; rows where the
    marker was occluded have `valid` False and NaN values."""

    rig_time_s: np.ndarray
    tracker_time_s: np.ndarray
    frame: np.ndarray
    position_m: np.ndarray
    quaternion_xyzw: np.ndarray
    marker_error_m: np.ndarray
    valid: np.ndarray


@dataclass(frozen=True)
class RigStreams:
    command: Stream  # rad, as the controller issued it
    encoders: Stream  # rad (quantised), motor side in link units
    effort: Stream  # N·m, servo torque at the link side, sampled with the encoders
    strain_bridge: Stream  # V, one quarter bridge per gauge
    tracker: TrackerStream


def encoder_resolution_rad(sensors: SensorParams, gear_ratio: float) -> float:
    """One encoder count at the link side: a motor revolution is 2π/N at the output."""
    return float(units.counts_to_rad(1.0, sensors.encoder_pulses_per_rev, gear_ratio))


def gauge_names(rig: RigParams) -> tuple[str, ...]:
    return tuple(
        f"{link.name}_{kind}"
        for link in rig.links
        for kind in ("torsion", "bending_out_of_plane", "bending_in_plane")
    )


def surface_strain(curvature_per_m: np.ndarray, rig: RigParams) -> np.ndarray:
    """Surface strain read by the gauges: bending ε = κ·r; torsion, on a gauge at 45°, ε = γ/2 = κ_t·r/2."""
    radius = np.array([link.radius_m for link in rig.links])[None, :, None]
    factor = np.array([0.5, 1.0, 1.0])[None, None, :]
    return (curvature_per_m * radius * factor).reshape(len(curvature_per_m), -1)


def strain_to_bridge_volts(strain: np.ndarray, sensors: SensorParams) -> np.ndarray:
    """Quarter bridge, small strain: V_out = V_ex · GF · ε / 4 (the inverse of units.bridge_to_strain)."""
    return sensors.bridge_excitation_v * sensors.gauge_factor * strain / 4.0


def sample_columns(time_s: np.ndarray, values: np.ndarray, at_s: np.ndarray) -> np.ndarray:
    flat = values.reshape(len(time_s), -1)
    return np.stack([np.interp(at_s, time_s, flat[:, k]) for k in range(flat.shape[1])], axis=-1)


def _grid(duration_s: float, rate_hz: float) -> np.ndarray:
    return np.arange(math.floor(duration_s * rate_hz + 1e-9) + 1) / rate_hz


def dropout_mask(times_s: np.ndarray, sensors: SensorParams, rng: np.random.Generator) -> np.ndarray:
    """True where the marker is visible; occlusions arrive as a Poisson process of random durations."""
    duration = float(times_s[-1] - times_s[0]) if len(times_s) else 0.0
    count = rng.poisson(sensors.tracker_dropouts_per_s * duration)
    valid = np.ones(len(times_s), dtype=bool)
    low, high = sensors.tracker_dropout_duration_s
    for start, length in zip(
        rng.uniform(times_s[0], times_s[-1], count), rng.uniform(low, high, count), strict=True
    ):
        valid &= ~((times_s >= start) & (times_s < start + length))
    return valid


def sample_rig(
    result: SimResult, rig: RigParams, sensors: SensorParams, rng: np.random.Generator
) -> RigStreams:
    duration = float(result.time_s[-1])
    joint_names = tuple(rig.joints.names)

    t_cmd = _grid(duration, sensors.command_rate_hz)
    command = Stream(t_cmd, sample_columns(result.time_s, result.command_rad, t_cmd), joint_names)

    t_enc = _grid(duration, sensors.encoder_rate_hz)
    resolution = np.array([encoder_resolution_rad(sensors, n) for n in rig.joints.gear_ratio])
    motor = sample_columns(result.time_s, result.motor_angle_rad, t_enc)
    counts = np.floor(motor / resolution + 1e-9)  # an incremental counter changes on each edge
    encoders = Stream(t_enc, counts * resolution, joint_names)
    effort = Stream(t_enc, sample_columns(result.time_s, result.motor_torque_nm, t_enc), joint_names)

    t_strain = _grid(duration, sensors.strain_rate_hz)
    strain = surface_strain(result.curvature_per_m, rig)
    strain = sample_columns(result.time_s, strain, t_strain) + sensors.strain_noise * rng.standard_normal(
        (len(t_strain), strain.shape[1])
    )
    bridge = Stream(t_strain, strain_to_bridge_volts(strain, sensors), gauge_names(rig))

    # the tracker ticks on its own clock: tracker time = rig time + offset
    offset = sensors.tracker_clock_offset_s
    first = math.ceil(offset * sensors.tracker_rate_hz - 1e-9)
    last = math.floor((duration + offset) * sensors.tracker_rate_hz + 1e-9)
    frames = np.arange(first, last + 1)
    tracker_time = frames / sensors.tracker_rate_hz
    rig_time = tracker_time - offset
    position = sample_columns(result.time_s, result.tip_position_m, rig_time)
    position += sensors.tracker_noise_m * rng.standard_normal(position.shape)
    rotation = sample_columns(result.time_s, result.tip_rotation, rig_time).reshape(-1, 3, 3)
    u, _, vt = np.linalg.svd(rotation)  # interpolated matrices are re-orthonormalised
    quaternion = Rotation.from_matrix(u @ vt).as_quat()
    error = np.abs(sensors.tracker_noise_m * rng.standard_normal(len(frames)))
    valid = dropout_mask(rig_time, sensors, rng)
    position[~valid] = np.nan
    quaternion[~valid] = np.nan
    error[~valid] = np.nan
    tracker = TrackerStream(rig_time, tracker_time, frames, position, quaternion, error, valid)
    return RigStreams(command, encoders, effort, bridge, tracker)
