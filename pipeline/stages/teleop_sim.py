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

from pipeline import __version__, parallel
from pipeline.errors import ParamsError
from pipeline.fsutil import write_json
from pipeline.lerobot_io import writer
from pipeline.parallel import SERIAL, Workers
from pipeline.params import Params
from pipeline.sim import teleop_record

log = logging.getLogger("flexid.teleop")


def run(params: Params, out_dir: Path, metrics_path: Path, workers: Workers = SERIAL) -> dict:
    if params.teleop is None:
        raise ParamsError("params: the teleop section is missing")
    section = params.teleop
    configs, names = teleop_record.episode_configs(section, params.seed)
    episodes, metrics = [], {"episodes": {}, "fps": section.fps}
    log.info("simulating %d teleoperation episodes on %s", len(configs), workers.describe())
    recorded = parallel.map_items(
        functools.partial(teleop_record.record_episode, params.seed, section.fps),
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
        teleop_record.FEATURES,
        episodes,
        "teleoperate the iiwa under network delay",
        "kuka_iiwa7_r800",
        provenance,
    )
    write_json(metrics_path, metrics)
    return metrics
