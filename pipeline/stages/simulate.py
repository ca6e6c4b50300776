"""Stage `simulate`: run the Exudyn flexible arm through the circle and the identification excitations and
write each episode's raw logs (MCAP, Motive CSV, ground truth) under datasets/raw/<episode>/.

The episodes are independent items (`pipeline.parallel.iter_items`, `--workers`): each episode's Exudyn
simulation, its sensor sampling (seeded from the episode's identity, `[seed, 2, index]`, never from a
generator shared across episodes) and the encoding of its files run in one task, which returns the files'
*bytes* to the driver; the driver alone writes them into its staging folder. So a cluster's workers need
not see the output disk, the staging folder stays the one atomic output, and the files are byte-identical
whatever the number of workers. The driver writes each episode as soon as it and every earlier one are
done (`parallel.iter_items`), so its memory holds a few episodes' files per worker (about 2 MB an episode
with the default rig), not the whole run's. Progress: serially, a bar in seconds of rig time fed by Exudyn's
step callback; on Ray, a bar per episode completed (the callback cannot cross processes)."""

from __future__ import annotations

import contextlib
import functools
import io
import logging
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from pipeline import __version__, parallel
from pipeline.errors import ParamsError
from pipeline.fsutil import atomic_dir, write_json
from pipeline.parallel import SERIAL, Workers
from pipeline.params import Params, RigParams, SimulateParams, effective_rig
from pipeline.sim import analysis, flexarm, rawlog, sensors, trajectories

log = logging.getLogger("flexid.simulate")


def episodes(params: Params) -> list[trajectories.Trajectory]:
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
    result = flexarm.simulate_episode(
        rig,
        trajectory,
        sim.step_s,
        sim.joint_delay_s,
        sim.sensors.gauge_position_from_root_m,
        sim.newton_tolerance,
        None if progress is None else functools.partial(progress, index),
    )
    rng = np.random.default_rng([setup.seed, 2, index])
    streams = sensors.sample_rig(result, rig, sim.sensors, rng)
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


def run(
    params: Params, out_dir: Path, metrics_path: Path, plots_dir: Path, workers: Workers = SERIAL
) -> dict:
    if params.simulate is None:
        raise ParamsError("params: the simulate section is missing")
    sim = params.simulate
    rig = effective_rig(params)
    for warning in flexarm.check_physical(rig):
        log.warning(warning)
    plan = episodes(params)
    expected_lag = (1.0 / np.asarray(rig.joints.position_gain_per_s)).tolist()
    total_sim = sum(t.duration_s for t in plan)
    log.info(
        "simulating %d episodes (%.1f s of rig time) at %.1f ms steps, joint delays %s s, %s",
        len(plan),
        total_sim,
        sim.step_s * 1e3,
        sim.joint_delay_s,
        workers.describe(),
    )
    metrics: dict = {"episodes": {}, "expected_tip_lag_s": expected_lag, "rig_preset": sim.rig_preset}
    # the static sag at one fixed pose (each episode's sag depends on where it starts), beside the hand
    # calculation of the same pose: the number the README quotes
    reference = flexarm.FlexArm(rig, np.asarray(analysis.REFERENCE_POSE_RAD)).solve_static(
        sim.newton_tolerance
    )
    metrics["static_sag_reference_pose"] = {
        "pose_rad": [round(q, 6) for q in analysis.REFERENCE_POSE_RAD],
        "pose": "link 1 vertical, link 2 horizontal",
        "tip_sag_mm": round(float(-reference[2]) * 1e3, 4),
        "hand_calculation_mm": round(analysis.hand_static_sag_m(rig) * 1e3, 4),
    }
    log.info(
        "static tip sag at the reference pose: %.2f mm (hand calculation %.2f mm)",
        metrics["static_sag_reference_pose"]["tip_sag_mm"],
        metrics["static_sag_reference_pose"]["hand_calculation_mm"],
    )
    setup = EpisodeSetup(rig, sim, params.seed, expected_lag)
    jobs = list(enumerate(plan))
    wall_total = 0.0
    circle_plot = None
    with atomic_dir(out_dir, stage="simulate") as staging, _rig_time_bar(plan, workers) as progress:
        outputs = parallel.iter_items(
            functools.partial(simulate_one, setup, progress=progress),
            jobs,
            workers,
            desc="simulate",
            names=[f"episode {t.name}" for _, t in jobs],
            unit="episode",
            lookahead=LOOKAHEAD_PER_WORKER * workers.count,
        )
        for output in outputs:
            episode_dir = staging / output.name
            episode_dir.mkdir()
            for file_name, content in output.files.items():
                (episode_dir / file_name).write_bytes(content)
            wall_total += output.wall_s
            metrics["episodes"][output.name] = output.entry
            if circle_plot is None and output.circle_plot is not None:
                circle_plot = output.circle_plot
            entry = output.entry
            log.info(
                "%s: %.1f s simulated in %.1f s (real-time factor %.1f), %d messages%s",
                output.name,
                output.duration_s,
                output.wall_s,
                output.realtime_factor,
                entry["messages"],
                f", tip lag {entry['tip_lag_s']:.3f} s" if "tip_lag_s" in entry else "",
            )
    # the wall times are logged, never written to the metrics: they differ from run to run
    log.info("wrote %s; total real-time factor %.1f", out_dir, total_sim / max(wall_total, 1e-9))
    write_json(metrics_path, metrics)
    if circle_plot is not None:
        from pipeline.report import plots

        time_s, target, tip, tracker, lag = circle_plot
        plots.circle_tracking(
            plots_dir / "simulate_circle.png",
            time_s,
            target,
            tip,
            tracker.rig_time_s,
            tracker.position_m,
            lag,
            float(np.mean(expected_lag)),
        )
    return metrics


@contextlib.contextmanager
def _rig_time_bar(
    plan: list[trajectories.Trajectory], workers: Workers
) -> Iterator[Callable[[int, float], None] | None]:
    """Serially, a bar in seconds of rig time that Exudyn's step callback advances; on Ray, None:
    map_items's bar counts the episodes completed."""
    if not workers.serial:
        yield None
        return
    starts_s = np.concatenate([[0.0], np.cumsum([t.duration_s for t in plan])])
    bar_format = "{desc}: {percentage:3.0f}%|{bar}| {n:.1f}/{total:.1f} sim-s [{elapsed}<{remaining}]"
    with tqdm(
        total=float(starts_s[-1]), desc="simulate", bar_format=bar_format, leave=False, mininterval=0.5
    ) as bar:

        def progress(index: int, t: float) -> None:
            bar.update(max(0.0, float(starts_s[index]) + t - bar.n))

        yield progress
