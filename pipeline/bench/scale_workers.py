"""`flexid bench scale-workers`: the workers section of reports/bench/scale.json (see pipeline/bench/scale.py).

Side by side in one run on this machine, each through the stage code that `--workers` drives:

- **simulate**: `simulate.run` on a few equal-length episodes of the default rig, serially (`--workers 1`,
  in this process), through Ray with one task in flight, and with two;
- **controller_evaluation**: finetune's evaluation trials (`evaluate.evaluate_cases`, one task per case of
  five controllers) the same three ways, with the real delay estimator and an untrained policy of the
  default architecture (a trial's cost does not depend on the weights);
- **ray_overhead**: Ray's start-up, the first tasks' cost (worker processes starting and importing torch,
  Exudyn and pinocchio), and the cost per task of a trivial function, serial against Ray.

"Ray with one worker" is the same local instance reached by its address, so that `map_items` sends the
items through Ray one at a time (`Workers(count=1)` alone runs them in this process, as `--workers 1` does).
Each configuration runs `--repeats` times, the configurations interleaved round by round, and the fastest
run counts (the machine is shared: the slower runs carry someone else's load; every run is recorded). The outputs of the three configurations are compared byte for byte and the result
is recorded. On two cores the bound of the speed-up is 2, and the episodes' lengths (all equal here) set
the best schedule: both are reported beside the measured ratio.

Priority: Ray starts its workers 15 nice levels below the driver (its `worker_niceness`). On a machine where
anything else runs, such workers get a small share of the cores and lose to the serial run for that reason
alone, so the main comparison starts Ray with `RAY_worker_niceness=0` (workers at the driver's priority);
`ray_default_niceness` then repeats the serial and two-worker runs on a Ray started with the default.

Cores granted: with the kernel's scheduler autogroups (on here) the cores are shared fairly between
sessions, and this bench with its Ray workers is one session. While other sessions keep the cores busy, two
workers get this session's share, not two cores. Each run therefore records the CPU its session obtained
per second (`*_cores_granted`), and each comparison the speed-up those cores allow (`granted_bound_speedup`)
and the ratio to it, beside the ratio to the bound of 2, and the extra CPU the Ray path spends on the same
work (`cpu_overhead_2_vs_serial`).
"""

from __future__ import annotations

import argparse
import logging
import os
import shlex
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from pipeline import config, parallel
from pipeline.errors import FlexidError

log = logging.getLogger("flexid.bench")
DELAY_MODEL = config.MODELS_DIR / "delay_rnn"


def _identity(index: int) -> int:
    """The trivial task: what Ray costs per item when the item itself costs nothing."""
    return index


def _warm(index: int) -> str:
    """A first task per worker: imports what the stages' tasks import, so that their timing excludes it."""
    import exudyn  # noqa: F401
    import pinocchio  # noqa: F401

    from pipeline.rl import evaluate  # noqa: F401
    from pipeline.stages import simulate  # noqa: F401

    return f"{os.getpid()}"


def _rounds(
    repeats: int, configs: dict[str, parallel.Workers], work: Callable[[str, parallel.Workers, int], Any]
) -> tuple[dict[str, float], dict[str, list[float]], dict[str, Any]]:
    """`repeats` rounds of `work(label, workers, round)` over the configurations, interleaved (so that a
    burst of someone else's load, or a first call's imports, hits every configuration alike): each
    configuration's fastest time, all its times, and its last result."""
    runs: dict[str, list[float]] = {label: [] for label in configs}
    # the machine's 1-minute load average as each round starts: how much of the cores other users took
    runs["load_average_per_round"] = []
    results: dict[str, Any] = {}
    for repeat in range(repeats):
        runs["load_average_per_round"].append(round(os.getloadavg()[0], 2))
        for label, workers in configs.items():
            cpu_before = _group_cpu_s()
            started = time.perf_counter()
            results[label] = work(label, workers, repeat)
            wall_s = time.perf_counter() - started
            runs[label].append(round(wall_s, 4))
            if cpu_before is not None:
                cores = runs.setdefault(f"{label}_cores_granted", [])
                cores.append(round((_group_cpu_s() - cpu_before) / wall_s, 3))
    return {label: min(runs[label]) for label in configs}, runs, results


def _group_cpu_s() -> float | None:
    """CPU seconds used so far by the processes of this process's scheduler autogroup (this bench, its Ray
    raylet and workers), or None where the kernel does not group. With autogroup on (Linux's default for
    desktops and this machine), the cores are shared fairly between sessions, not processes: however many
    workers this session runs, it gets its share, so the cores it was granted are measured beside the time."""
    try:
        mine = Path("/proc/self/autogroup").read_text().split()[0]
    except OSError:
        return None
    ticks = os.sysconf("SC_CLK_TCK")
    total = 0
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            if (entry / "autogroup").read_text().split()[0] != mine:
                continue
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue  # a process that ended while being read
        total += int(fields[11]) + int(fields[12])  # utime, stime (fields 14 and 15 of stat)
    return total / ticks


def _comparison(items: int, times: dict[str, float], runs: dict[str, list[float]], ideal: float) -> dict:
    serial, two = times["serial"], times["workers_2"]
    out = {"items": items, "serial_s": round(serial, 3)}
    if "workers_1" in times:
        out["workers_1_s"] = round(times["workers_1"], 3)
    out["workers_2_s"] = round(two, 3)
    out["speedup_2_vs_serial"] = round(serial / two, 3)
    if "workers_1" in times:
        out["speedup_2_vs_1"] = round(times["workers_1"] / two, 3)
    out.update(
        {
            "bound_speedup": 2.0,
            "ratio_to_bound": round(serial / two / 2.0, 3),
            "ideal_schedule_speedup": round(ideal, 3),
        }
    )
    if "workers_1" in times:
        out["ray_1_overhead_vs_serial"] = round(times["workers_1"] / serial - 1.0, 3)
    granted = {
        label: runs[f"{label}_cores_granted"][runs[label].index(times[label])]
        for label in times
        if f"{label}_cores_granted" in runs
    }
    if "serial" in granted and "workers_2" in granted:
        # what the cores this session was granted allow: one process uses at most one, two at most two
        allowed = min(2.0, granted["workers_2"]) / min(1.0, granted["serial"])
        out.update(
            {
                "cores_granted": granted,
                "cpu_s": {label: round(times[label] * cores, 3) for label, cores in granted.items()},
                "cpu_overhead_2_vs_serial": round(
                    times["workers_2"] * granted["workers_2"] / (serial * granted["serial"]) - 1.0, 3
                ),
                "granted_bound_speedup": round(allowed, 3),
                "ratio_to_granted_bound": round(serial / two / allowed, 3),
            }
        )
    out["runs_s"] = runs
    return out


def _ideal_speedup(costs: list[float], workers: int = 2) -> float:
    """Total cost over the makespan of the longest-first schedule on `workers`: what perfect workers give."""
    loads = [0.0] * workers
    for cost in sorted(costs, reverse=True):
        loads[loads.index(min(loads))] += cost
    return sum(costs) / max(loads)


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def simulate_params(params_path: Path, episodes: int, episode_s: float):
    """The default rig with `episodes` equal episodes: the circle (one revolution) and the excitations all
    last `episode_s` of rig time, so that two workers can share them evenly."""
    from pipeline.params import load_raw, parse_params

    raw = load_raw(params_path)
    circle = raw["simulate"]["circle"]
    period_s = episode_s - 2 * circle.get("settle_s", 1.0) - circle.get("ramp_s", 0.5)
    if period_s <= circle.get("ramp_s", 0.5):
        raise FlexidError(f"--episode-s {episode_s}: too short for the circle's settle and ramp")
    raw["simulate"]["circle"].update({"revolutions": 1, "period_s": period_s})
    raw["simulate"]["excitation"].update({"count": episodes - 1, "duration_s": episode_s})
    return parse_params(raw, f"{params_path} (bench: {episodes} episodes of {episode_s} s)")


def bench_simulate(params, configs: dict[str, parallel.Workers], repeats: int) -> dict:
    from pipeline.stages import simulate

    plan = simulate.episodes(params)
    with tempfile.TemporaryDirectory(prefix="flexid-bench-workers-") as tmp:

        def work(label: str, workers: parallel.Workers, repeat: int) -> dict:
            out = Path(tmp) / f"{label}_{repeat}"
            simulate.run(params, out / "raw", out / "simulate.json", out / "plots", workers)
            return {**_files(out / "raw"), "simulate.json": (out / "simulate.json").read_bytes()}

        times, runs, outputs = _rounds(repeats, configs, work)
    log.info("simulate: %s", runs)
    result = _comparison(len(plan), times, runs, _ideal_speedup([t.duration_s for t in plan]))
    result["rig_s_per_episode"] = [round(t.duration_s, 3) for t in plan]
    result["step_s"] = params.simulate.step_s
    result["identical_outputs"] = all(o == outputs["serial"] for o in outputs.values())
    return result


def bench_evaluation(
    params_path: Path, delay_model: Path, cases: int, configs: dict[str, parallel.Workers], repeats: int
) -> dict:
    import torch

    from pipeline.params import load_params
    from pipeline.rl import dqn, evaluate
    from pipeline.rl.env import OBS_DIM
    from pipeline.rl.estimator import EstimatorSpec
    from pipeline.sim import iiwa, teleop

    params = load_params(params_path)
    cfg = params.finetune
    if cfg is None:
        raise FlexidError(f"{params_path}: the finetune section is missing")
    torch.manual_seed(params.seed)
    net = dqn.BranchingDuelingQNet(OBS_DIM, iiwa.N_JOINTS, len(cfg.levels_nm), tuple(cfg.hidden))
    trace_dir = params.teleop.trace_dir if params.teleop is not None else teleop.TeleopConfig.trace_dir
    setup = evaluate.EvalSetup(
        cfg,
        params.seed,
        EstimatorSpec.read(delay_model),
        dqn.PolicySpec.of(net),
        str(Path(trace_dir).resolve()),
        (cfg.tasks[0], cfg.regimes[0], 0),
    )
    # the synthetic regimes' cases in the stage's order (the trace regime reads files: left out here)
    regimes = [(ri, r) for ri, r in enumerate(cfg.regimes) if r != "trace"]
    grid = [
        evaluate.EvalCase(ri, regime, ti, task, k)
        for ri, regime in regimes
        for ti, task in enumerate(cfg.tasks)
        for k in range(cfg.trials)
    ]
    chosen = grid[:: max(1, len(grid) // cases)][:cases]  # spread over the regimes and tasks

    def work(label: str, workers: parallel.Workers, repeat: int) -> list:
        return [r["rows"] for r in evaluate.evaluate_cases(setup, chosen, workers)]

    times, runs, outputs = _rounds(repeats, configs, work)
    log.info("controller evaluation: %s", runs)
    result = _comparison(len(chosen), times, runs, _ideal_speedup([1.0] * len(chosen)))
    result["controllers_per_item"] = 5
    result["eval_duration_s"] = cfg.eval_duration_s
    result["cases"] = [c.name for c in chosen]
    result["policy"] = "untrained, default architecture (seeded)"
    result["delay_estimator"] = str(delay_model)
    result["identical_outputs"] = all(o == outputs["serial"] for o in outputs.values())
    return result


def bench_overhead(tasks: int, configs: dict[str, parallel.Workers], repeats: int) -> dict:
    def work(label: str, workers: parallel.Workers, repeat: int) -> list:
        return parallel.map_items(_identity, range(tasks), workers, desc="trivial tasks")

    work("warm", parallel.SERIAL, 0)  # the serial path's first call imports torch (in _run_item)
    times, runs, results = _rounds(repeats, configs, work)
    if any(r != list(range(tasks)) for r in results.values()):
        raise RuntimeError("the trivial tasks came back wrong")
    return {
        "tasks": tasks,
        "serial_s": round(times["serial"], 4),
        "workers_1_s": round(times["workers_1"], 4),
        "workers_2_s": round(times["workers_2"], 4),
        # one task in flight: each item's whole round trip through Ray (submit, run, fetch) beyond serial
        "per_task_ms": round((times["workers_1"] - times["serial"]) / tasks * 1e3, 3),
        "per_task_ms_2_workers": round((times["workers_2"] - times["serial"]) / tasks * 1e3, 3),
        "runs_s": runs,
    }


def _scheduler() -> dict:
    """How this machine shares its cores, which bounds what a second worker can win here."""
    try:
        autogroup = Path("/proc/sys/kernel/sched_autogroup_enabled").read_text().strip() == "1"
    except OSError:
        autogroup = None
    return {
        "sched_autogroup": autogroup,
        "note": "with autogroup the cores are shared fairly between sessions (this bench, its Ray workers "
        "included, is one): while other sessions keep the cores busy, two workers get about this session's "
        "share, not two cores; *_cores_granted in runs_s is the CPU this session obtained per second of "
        "each run",
    }


def _start_ray() -> float:
    started = time.perf_counter()
    parallel.start_local(num_cpus=2)
    return time.perf_counter() - started


def _warm_up(workers: parallel.Workers) -> tuple[float, list[str]]:
    started = time.perf_counter()
    pids = parallel.map_items(_warm, range(2), workers, desc="warm-up")
    return time.perf_counter() - started, pids


def main(
    params_path: Path = config.PARAMS,
    delay_model: Path = DELAY_MODEL,
    episodes: int = 4,
    episode_s: float = 6.0,
    cases: int = 8,
    overhead_tasks: int = 200,
    repeats: int = 2,
    out_dir: Path | None = None,
    command: str | None = None,
) -> dict:
    import ray

    from pipeline.bench import scale

    if episodes < 2 or cases < 2:
        raise FlexidError("--episodes and --cases: at least 2, or two workers have nothing to share")
    if ray.is_initialized():
        raise FlexidError("Ray is already running in this process: the bench measures its start")
    sim_params = simulate_params(Path(params_path), episodes, episode_s)  # refused before Ray starts
    if not Path(delay_model).is_dir():
        raise FlexidError(f"{delay_model}: no delay estimator (run `flexid fit-delay` or `dvc checkout`)")
    load_before = os.getloadavg()
    # Ray starts its workers `worker_niceness` (default 15) above the driver: on a machine where anything
    # else runs, they get a small share of the cores and lose to the serial run for that reason alone. The
    # main comparison puts them at the driver's priority; the default is measured after it.
    niceness_before = os.environ.get(parallel.NICENESS_ENV)
    os.environ[parallel.NICENESS_ENV] = "0"
    start_s = _start_ray()
    address = ray.get_runtime_context().gcs_address
    configs = {
        "serial": parallel.SERIAL,
        # the same local instance by its address: map_items goes through Ray with one task in flight
        "workers_1": parallel.Workers(count=1, address=address),
        "workers_2": parallel.Workers(count=2),
    }
    warmup_s, pids = _warm_up(configs["workers_2"])
    _warm(0)  # and the same imports in this process, for the serial runs, with the plots the driver draws
    from pipeline.report import plots  # noqa: F401

    log.info("Ray started in %.2f s; the first tasks took %.2f s (workers %s)", start_s, warmup_s, pids)
    overhead = bench_overhead(overhead_tasks, configs, repeats)
    overhead.update({"start_s": round(start_s, 3), "first_tasks_s": round(warmup_s, 3)})
    log.info("Ray overhead: %s", overhead)
    results = {
        "simulate": bench_simulate(sim_params, configs, repeats),
        "controller_evaluation": bench_evaluation(
            Path(params_path), Path(delay_model), cases, configs, repeats
        ),
        "ray_overhead": overhead,
        "worker_niceness": "the driver's (RAY_worker_niceness=0)",
        "scheduler": _scheduler(),
    }
    # the same two-worker runs with Ray's default worker niceness, against the serial run beside them
    ray.shutdown()
    # set, not removed: flexid's own start-up (parallel._init) would put an unset value back to 0
    os.environ[parallel.NICENESS_ENV] = parallel.RAY_DEFAULT_NICENESS
    _start_ray()
    _warm_up(configs["workers_2"])
    default = {"serial": parallel.SERIAL, "workers_2": configs["workers_2"]}
    results["ray_default_niceness"] = {
        "worker_niceness": f"the driver's + {parallel.RAY_DEFAULT_NICENESS} (Ray's default worker_niceness)",
        "simulate": bench_simulate(sim_params, default, repeats),
        "controller_evaluation": bench_evaluation(
            Path(params_path), Path(delay_model), cases, default, repeats
        ),
    }
    if niceness_before is None:
        os.environ.pop(parallel.NICENESS_ENV)
    else:
        os.environ[parallel.NICENESS_ENV] = niceness_before
    results.update(
        {
            "repeats": repeats,
            "timing": "each configuration's fastest of `repeats` interleaved runs, Ray already started and its "
            "workers warm (start_s and first_tasks_s are those one-off costs)",
            "load_average_before_after": [round(load_before[0], 2), round(os.getloadavg()[0], 2)],
            "ray": ray.__version__,
            "command": command or "flexid bench scale-workers",
        }
    )
    path = scale.update_section("workers", results, out_dir or scale.BENCH_DIR)
    log.info("wrote the workers section of %s", path)
    for name in ("simulate", "controller_evaluation"):
        r = results[name]
        log.info(
            "%s: serial %.2f s, Ray 1 worker %.2f s, Ray 2 workers %.2f s: speed-up %.2f (bound 2, %.0f %% of it; "
            "cores granted %s, which allow %s), identical outputs: %s",
            name,
            r["serial_s"],
            r["workers_1_s"],
            r["workers_2_s"],
            r["speedup_2_vs_serial"],
            100 * r["ratio_to_bound"],
            r.get("cores_granted"),
            r.get("granted_bound_speedup"),
            r["identical_outputs"],
        )
        d = results["ray_default_niceness"][name]
        log.info(
            "%s at Ray's default worker niceness: serial %.2f s, Ray 2 workers %.2f s: speed-up %.2f",
            name,
            d["serial_s"],
            d["workers_2_s"],
            d["speedup_2_vs_serial"],
        )
    return results


def add_cli(bench_sub: argparse._SubParsersAction) -> None:
    p = bench_sub.add_parser(
        "scale-workers",
        help="speed-up of 1 against 2 Ray workers for simulate and the controller evaluation, and Ray's "
        "overhead per task: the workers section of reports/bench/scale.json",
        description=(__doc__ or "").split("\n\n", 1)[1],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument(
        "--params", type=Path, default=config.PARAMS, help="params whose rig and finetune are used"
    )
    p.add_argument("--delay-model", type=Path, default=DELAY_MODEL, help="fit-delay's model (the estimator)")
    p.add_argument("--episodes", type=int, default=4, help="simulate: episodes (the circle and excitations)")
    p.add_argument("--episode-s", type=float, default=6.0, help="simulate: rig time of each episode (s)")
    p.add_argument("--cases", type=int, default=8, help="evaluation: cases of five controllers each")
    p.add_argument("--overhead-tasks", type=int, default=200, help="trivial tasks for Ray's per-task cost")
    p.add_argument("--repeats", type=int, default=2, help="runs of each configuration (the fastest counts)")
    p.add_argument("--out-dir", type=Path, default=None, help="where scale.json goes (default reports/bench)")

    def run(args: argparse.Namespace) -> None:
        main(
            args.params,
            args.delay_model,
            args.episodes,
            args.episode_s,
            args.cases,
            args.overhead_tasks,
            args.repeats,
            args.out_dir,
            "flexid " + " ".join(shlex.quote(a) for a in sys.argv[1:]),
        )

    p.set_defaults(func=run)
