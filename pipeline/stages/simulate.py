"""Stage `simulate`: run the Exudyn flexible arm through the circle and the identification excitations and
write each episode's raw logs (MCAP, Motive CSV, ground truth) under datasets/raw/<episode>/.

The episodes are independent items (`pipeline.parallel.iter_items`, `--workers`): each episode's Exudyn
simulation (`pipeline.sim.raw_episode.simulate_one`), its sensor sampling (seeded from the episode's identity, `[seed, 2, index]`, never from a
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
import logging
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
from tqdm import tqdm

from pipeline import parallel
from pipeline.errors import ParamsError
from pipeline.fsutil import atomic_dir, write_json
from pipeline.parallel import SERIAL, Workers
from pipeline.params import Params, effective_rig
from pipeline.sim import analysis, flexarm, trajectories
from pipeline.sim.raw_episode import LOOKAHEAD_PER_WORKER, EpisodeSetup, episodes, simulate_one

log = logging.getLogger("flexid.simulate")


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
        sim.static_newton_tolerance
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
