"""Recording the teleoperation simulation as a dataset: which episodes a teleop section asks for (tasks ×
regimes × episodes_per_case, the trace regime taking the real traces in turn from seeded start points), and
each episode run under the scripted operator and logged at the encoders' rate into the frames of the
LeRobot features below.

Why the seeds are per episode (`[seed, 6, index]`, a trace's start point from `[seed, 6, 1000 + index]`):
each episode is a task of its own on any worker, and the dataset is the same whatever the number of
workers. The delay columns are what the operator station observes (the newest round-trip sample, the
packet's age: no synchronised clocks), beside the true forward delay (ground truth, for tests and reports).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.lerobot_io import writer
from pipeline.params import TeleopParams
from pipeline.sim import iiwa, rtt_traces, teleop

JOINTS = [f"iiwa_joint_{i}" for i in range(1, 8)]
# the teleop section's fields a TeleopConfig takes as they are (the channel and the episode's length)
SHARED_FIELDS = (
    "duration_s",
    "loss",
    "randomise",
    "clock_offset_s",
    "clock_drift_ppm",
    "variable_mean_s",
    "variable_sigma_s",
    "variable_correlation_s",
)


def episode_configs(section: TeleopParams, seed: int) -> tuple[list[teleop.TeleopConfig], list[str]]:
    """Every episode's configuration and name, in the order the dataset holds them."""
    cases = [
        (task, regime, k)
        for task in section.tasks
        for regime in section.regimes
        for k in range(section.episodes_per_case)
    ]
    traces = (
        {name: rtt_traces.load(Path(section.trace_dir), name) for name in section.traces}
        if "trace" in section.regimes
        else {}
    )
    trace_dir = str(Path(section.trace_dir).resolve())  # a worker's working folder is not the driver's
    shared = {name: getattr(section, name) for name in SHARED_FIELDS}
    configs, names = [], []
    for index, (task, regime, k) in enumerate(cases):
        trace, start_s = None, 0.0
        if regime == "trace":
            # the trace episodes take the traces in turn, each from a seeded point of the trace
            t_index = (section.tasks.index(task) * section.episodes_per_case + k) % len(section.traces)
            trace = section.traces[t_index]
            pick = np.random.default_rng([seed, 6, 1000 + index])
            room = traces[trace].send_s[-1] - section.duration_s - float(traces[trace].rtt_s.max()) - 2.0
            start_s = float(pick.uniform(0, max(room, 0.0)))
        configs.append(
            teleop.TeleopConfig(
                task=task, regime=regime, trace=trace, trace_start_s=start_s, trace_dir=trace_dir, **shared
            )
        )
        names.append(f"{task}_{regime}_{k:02d}" + (f"_{trace}" if trace else ""))
    return configs, names


def record(config: teleop.TeleopConfig, rng: np.random.Generator, fps: int) -> tuple[dict, dict]:
    """One episode of the scripted operator under `config`, stepped at the control rate and logged every
    CONTROL_HZ/fps steps: its frames (float32, by feature) and its statistics (RMS errors, packets, the
    randomised mass scale). An unstable episode stops at the step that diverged."""
    world = teleop.Teleop(config, rng)
    every = teleop.CONTROL_HZ // fps
    rows: dict[str, list] = {
        k: [] for k in ("q", "qd", "force", "torque", "command", "delay", "observed", "age", "force_error")
    }
    summary = {"force_error_n": [], "joint_error_rad": [], "unstable": False}
    for k in range(world.steps):
        info = world.step(np.zeros(iiwa.N_JOINTS))
        summary["force_error_n"].append(info["force_error_n"])
        summary["joint_error_rad"].append(info["joint_error_rad"])
        if info["unstable"]:
            summary["unstable"] = True
            break
        if k % every == 0:
            rows["q"].append(world.robot.q.copy())
            rows["qd"].append(world.robot.qd.copy())
            rows["force"].append(world.robot.force_world.copy())
            rows["torque"].append(world.applied.copy())
            rows["command"].append(world.command[:7].copy())
            rows["delay"].append([info["true_delay_s"]])
            rows["observed"].append([world.observed_delay])  # station-side: newest round-trip sample
            rows["age"].append([world.packet_age])
            rows["force_error"].append([info["force_error_n"]])
    frames = {
        "action": np.array(rows["command"]),
        "observation.state": np.array(rows["q"]),
        "observation.velocity": np.array(rows["qd"]),
        "observation.force": np.array(rows["force"]),
        "observation.torque": np.array(rows["torque"]),
        "observation.delay": np.array(rows["delay"]),
        "observation.delay_observed": np.array(rows["observed"]),
        "observation.packet_age": np.array(rows["age"]),
        "observation.force_error": np.array(rows["force_error"]),
    }
    stats = {
        "force_rms_error_n": float(np.sqrt(np.mean(np.square(summary["force_error_n"])))),
        "joint_rms_error_rad": float(np.sqrt(np.mean(np.square(summary["joint_error_rad"])))),
        "unstable": summary["unstable"],
        "packets_sent": world.to_robot.sent,
        "packets_lost": world.to_robot.lost,
        "packets_reordered": world.to_robot.reordered,
        "trace": config.trace,
        "trace_start_s": config.trace_start_s if config.trace else None,
        "mass_scale": world.robot.scale["mass"].round(4).tolist(),
    }
    return {k: v.astype(np.float32) for k, v in frames.items()}, stats


def record_episode(seed: int, fps: int, job: tuple[int, teleop.TeleopConfig]) -> tuple[dict, dict]:
    """Episode `index` (a Ray task): `record` on its own seed."""
    index, config = job
    return record(config, np.random.default_rng([seed, 6, index]), fps)


FEATURES = {
    "action": writer.float_feature(JOINTS),
    "observation.state": writer.float_feature(JOINTS),
    "observation.velocity": writer.float_feature(JOINTS),
    "observation.force": writer.float_feature(["fx", "fy", "fz"]),
    "observation.torque": writer.float_feature(JOINTS),
    "observation.delay": writer.float_feature(["forward_delay_s"]),
    "observation.delay_observed": writer.float_feature(["newest_round_trip_s"]),
    "observation.packet_age": writer.float_feature(["newest_echo_age_s"]),
    "observation.force_error": writer.float_feature(["force_error_n"]),
}
