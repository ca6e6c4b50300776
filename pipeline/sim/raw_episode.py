"""One simulated episode of the flexible arm, as a rig would have logged it: the Exudyn simulation of a
command trajectory, its sensors sampled (`sensors.sample_rig`), and the raw files encoded in memory (MCAP
with ROS 2 messages, a Motive CSV for the tracker, the ground-truth files).

Why in memory: the simulate stage runs an episode as a task on any worker (`simulate_one` reads and writes
no file) and the driver alone writes the files it returns, so a cluster's workers need not see the output
disk and the files are byte-identical whatever the number of workers. The sensors of episode `index` are
seeded from its identity (`[seed, 2, index]`), never from a generator shared across episodes.
"""

from __future__ import annotations

import functools
import io
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from pipeline import __version__
from pipeline.params import Params, RigParams, SimulateParams, effective_rig
from pipeline.sim import analysis, flexarm, rawlog, sensors, trajectories


def run_rig(
    rig: RigParams,
    sim: SimulateParams,
    trajectory: trajectories.Trajectory,
    rng: np.random.Generator,
    progress: Callable[[float], None] | None = None,
) -> tuple[flexarm.SimResult, sensors.RigStreams]:
    """The arm driven along `trajectory` with the simulate section's solver, drive delays and gauges, and
    its sensors sampled with `rng`: what every simulated run of the rig shares (the simulate stage's
    episodes, the export gate's closed loop). `progress(t)` gets the rig time reached."""
    result = flexarm.simulate_episode(
        rig,
        trajectory,
        sim.step_s,
        sim.joint_delay_s,
        sim.sensors.gauge_position_from_root_m,
        sim.newton_tolerance,
        progress,
        static_tolerance=sim.static_newton_tolerance,
    )
    return result, sensors.sample_rig(result, rig, sim.sensors, rng)


def episodes(params: Params) -> list[trajectories.Trajectory]:
    """The run's plan: the circle, then `simulate.excitation.count` excitations, each drawn from its own
    seed `[seed, 1, k]`."""
    sim = params.simulate
    rig = effective_rig(params)
    rate = sim.sensors.command_rate_hz
    plan = [trajectories.circle(rig, sim.circle, rate, "circle_00")]
    for k in range(sim.excitation.count):
        rng = np.random.default_rng([params.seed, 1, k])
        name = f"{'random' if sim.excitation.kind == 'smooth_random' else 'multisine'}_{k:02d}"
        plan.append(trajectories.excitation(rig, sim.circle, sim.excitation, rate, rng, name))
    return plan


@dataclass(frozen=True)
class EpisodeSetup:
    """What every episode of a run shares (pickled once per run for the Ray tasks)."""

    rig: RigParams
    sim: SimulateParams
    seed: int
    expected_lag_s: list[float]


@dataclass
class EpisodeOutput:
    """One simulated episode as a task returns it: its files' contents, its metrics entry, and what the
    driver logs and plots."""

    name: str
    files: dict[str, bytes]
    entry: dict
    duration_s: float
    wall_s: float
    realtime_factor: float
    circle_plot: tuple | None = None


# finished episodes the driver may hold per worker while an earlier one is still running: enough that no
# worker idles behind a slow episode, few enough that the driver holds a few episodes' files, not the run's
LOOKAHEAD_PER_WORKER = 4


def simulate_one(
    setup: EpisodeSetup,
    job: tuple[int, trajectories.Trajectory],
    progress: Callable[[int, float], None] | None = None,
) -> EpisodeOutput:
    """Simulate episode `index` of the plan, sample its sensors and encode its files (a Ray task: it reads
    and writes no file, so it runs on any worker). `progress(index, t)` gets the rig time reached in the
    episode (serially only)."""
    index, trajectory = job
    rig, sim = setup.rig, setup.sim
    result, streams = run_rig(
        rig,
        sim,
        trajectory,
        np.random.default_rng([setup.seed, 2, index]),
        None if progress is None else functools.partial(progress, index),
    )
    metadata = {
        "rig": "flexid simulated 2-link 3-DOF flexible arm (Exudyn)",
        "episode": trajectory.name,
        "kind": trajectory.kind,
        "joint_names": ",".join(rig.joints.names),
        "gauge_names": ",".join(streams.strain_bridge.names),
        "gauge_factor": repr(sim.sensors.gauge_factor),
        "bridge_excitation_v": repr(sim.sensors.bridge_excitation_v),
        "encoder_pulses_per_rev": str(sim.sensors.encoder_pulses_per_rev),
        "gear_ratio": ",".join(repr(n) for n in rig.joints.gear_ratio),
        "flexid_version": __version__,
    }
    mcap = io.BytesIO()
    n_messages = rawlog.write_mcap(mcap, streams, sim.sensors.start_time_unix_s, metadata)
    tracker_csv = io.StringIO(newline="")
    rawlog.write_motive_csv(
        tracker_csv,
        streams.tracker,
        sim.sensors.tracker_rate_hz,
        f"flexid_{trajectory.name}",
        sim.sensors.start_time_unix_s,
    )
    signals = {
        "time_s": result.time_s,
        "command_rad": result.command_rad,
        "command_applied_rad": result.command_applied_rad,
        "motor_angle_rad": result.motor_angle_rad,
        "link_angle_rad": result.link_angle_rad,
        "motor_torque_nm": result.motor_torque_nm,
        "tip_position_m": result.tip_position_m,
        "curvature_per_m": result.curvature_per_m,
        "strain": sensors.surface_strain(result.curvature_per_m, rig),
    }
    entry = {
        "kind": trajectory.kind,
        "duration_s": round(trajectory.duration_s, 6),
        "steps": int(result.steps),
        "messages": n_messages,
        "static_tip_sag_mm": round(float(-result.static_tip_displacement_m[2]) * 1e3, 4),
        "static_tip_displacement_mm": np.round(result.static_tip_displacement_m * 1e3, 4).tolist(),
        "peak_servo_torque_of_rated": np.round(
            np.max(np.abs(result.motor_torque_nm), axis=0)
            / (np.asarray(rig.joints.rated_motor_torque_nm) * np.asarray(rig.joints.gear_ratio)),
            4,
        ).tolist(),
        "tracker_frames": len(streams.tracker.frame),
        "tracker_valid_fraction": round(float(streams.tracker.valid.mean()), 4),
    }
    circle_plot = None
    if trajectory.tip_target_m is not None:
        target = sensors.sample_columns(trajectory.time_s, trajectory.tip_target_m, result.time_s)
        signals["tip_target_m"] = target
        lag = analysis.response_lag_s(result.time_s, target[:, 1:], result.tip_position_m[:, 1:])
        entry["tip_lag_s"] = round(lag, 4)
        entry["tip_rms_error_mm"] = round(analysis.tracking_rms_m(target, result.tip_position_m) * 1e3, 3)
        circle_plot = (result.time_s, target, result.tip_position_m, streams.tracker, lag)
    summary = {
        "episode": trajectory.name,
        "kind": trajectory.kind,
        "joint_names": list(rig.joints.names),
        "joint_delay_s": list(sim.joint_delay_s),
        "tracker_clock_offset_s": sim.sensors.tracker_clock_offset_s,
        "expected_tip_lag_s": setup.expected_lag_s,
        "static_tip_displacement_m": result.static_tip_displacement_m.tolist(),
        "step_s": sim.step_s,
        "seed": setup.seed,
        "rig_preset": sim.rig_preset,
        "rig": rig.model_dump(),
        "sensors": sim.sensors.model_dump(),
        "flexid_version": __version__,
    }
    if result.warnings:
        entry["warnings"] = result.warnings
    files = {
        "rig.mcap": mcap.getvalue(),
        "tracker.csv": tracker_csv.getvalue().encode(),
        **rawlog.ground_truth_files(summary, signals),
    }
    return EpisodeOutput(
        trajectory.name,
        files,
        entry,
        trajectory.duration_s,
        result.wall_s,
        result.realtime_factor,
        circle_plot,
    )
