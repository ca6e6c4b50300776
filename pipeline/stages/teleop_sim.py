"""Stage `teleop-sim`: the simulated iiwa 7 R800 under the delay regimes (the seed's constant, variable and
burst, and replays of real round-trip traces), operated by the scripted operator for each task, logged at
the encoders' rate into a LeRobot v3 dataset (datasets/teleop). The delay columns are what the operator
station observes (round-trip samples, packet age: no synchronised clocks), beside the true forward delay
(ground truth, for tests and reports only).

The episodes are independent items (`pipeline.parallel.map_items`, `--workers`): each is seeded from its
own index (`[seed, 6, index]`; a trace episode's start point from `[seed, 6, 1000 + index]`, drawn by the
driver, which has the traces' lengths), runs in its own task and returns its frames to the driver, which
writes the one LeRobot dataset. The only file a task reads is a real round-trip trace under the trace
regime (`teleop.trace_dir`, made absolute; a cluster's workers must see it). The dataset and metrics are
the same whatever the number of workers."""

from __future__ import annotations

import functools
import logging
from pathlib import Path

import numpy as np

from pipeline import __version__, parallel
from pipeline.errors import ParamsError
from pipeline.fsutil import write_json
from pipeline.lerobot_io import writer
from pipeline.parallel import SERIAL, Workers
from pipeline.params import Params
from pipeline.sim import iiwa, rtt_traces, teleop

log = logging.getLogger("flexid.teleop")
JOINTS = [f"iiwa_joint_{i}" for i in range(1, 8)]


def record(config: teleop.TeleopConfig, rng: np.random.Generator, fps: int) -> tuple[dict, dict]:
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


def run(params: Params, out_dir: Path, metrics_path: Path, workers: Workers = SERIAL) -> dict:
    if params.teleop is None:
        raise ParamsError("params: the teleop section is missing")
    section = params.teleop
    cases = [
        (task, regime, k)
        for task in section.tasks
        for regime in section.regimes
        for k in range(section.episodes_per_case)
    ]
    episodes, metrics = [], {"episodes": {}, "fps": section.fps}
    traces = (
        {name: rtt_traces.load(Path(section.trace_dir), name) for name in section.traces}
        if "trace" in section.regimes
        else {}
    )
    trace_dir = str(Path(section.trace_dir).resolve())  # a worker's working folder is not the driver's
    configs, names = [], []
    for index, (task, regime, k) in enumerate(cases):
        trace, start_s = None, 0.0
        if regime == "trace":
            # the trace episodes take the traces in turn, each from a seeded point of the trace
            t_index = (section.tasks.index(task) * section.episodes_per_case + k) % len(section.traces)
            trace = section.traces[t_index]
            pick = np.random.default_rng([params.seed, 6, 1000 + index])
            room = traces[trace].send_s[-1] - section.duration_s - float(traces[trace].rtt_s.max()) - 2.0
            start_s = float(pick.uniform(0, max(room, 0.0)))
        configs.append(
            teleop.TeleopConfig(
                task=task,
                regime=regime,
                duration_s=section.duration_s,
                loss=section.loss,
                randomise=section.randomise,
                clock_offset_s=section.clock_offset_s,
                clock_drift_ppm=section.clock_drift_ppm,
                variable_mean_s=section.variable_mean_s,
                variable_sigma_s=section.variable_sigma_s,
                variable_correlation_s=section.variable_correlation_s,
                trace=trace,
                trace_start_s=start_s,
                trace_dir=trace_dir,
            )
        )
        names.append(f"{task}_{regime}_{k:02d}" + (f"_{trace}" if trace else ""))
    log.info("simulating %d teleoperation episodes on %s", len(cases), workers.describe())
    recorded = parallel.map_items(
        functools.partial(record_episode, params.seed, section.fps),
        list(enumerate(configs)),
        workers,
        desc="teleop-sim",
        names=[f"episode {n}" for n in names],
        unit="episode",
    )
    for name, config, (frames, stats) in zip(names, configs, recorded, strict=True):
        episodes.append(writer.Episode(name, frames))
        metrics["episodes"][name] = {"task": config.task, "regime": config.regime, **stats}
        log.info(
            "%s: force RMS error %.2f N, joint RMS error %.4f rad%s",
            name,
            stats["force_rms_error_n"],
            stats["joint_rms_error_rad"],
            " (UNSTABLE)" if stats["unstable"] else "",
        )
    provenance = {
        "created_by": f"flexid {__version__} teleop-sim",
        "repo_id": section.repo_id,
        "fps": section.fps,
        "robot": "KUKA LBR iiwa 7 R800 (pipeline/assets/iiwa7_r800.urdf), pinocchio aba at 1 kHz",
        "episodes": [
            {"index": i, "name": e.name, **metrics["episodes"][e.name]} for i, e in enumerate(episodes)
        ],
        "params": section.model_dump(),
        "seed": params.seed,
    }
    writer.write(
        out_dir,
        section.repo_id,
        section.fps,
        FEATURES,
        episodes,
        "teleoperate the iiwa under network delay",
        "kuka_iiwa7_r800",
        provenance,
    )
    write_json(metrics_path, metrics)
    return metrics
