"""`flexid bench teleop`: one control period of the teleoperation environment, as teleop-sim's episodes and
the finetune stage's trials take it, in bare pinocchio `aba` calls' worth measured in the same run; the
operator's IK beside its textbook form (answers checked equal); and the delay estimator's cost per control
tick beside the 2 ms control period. Written to reports/bench/teleop.json with the machine and its load.

Why `aba` is the unit: it is the one library call a physics step cannot do without (pinocchio's articulated
body algorithm, about 2.4 µs here), so "a period costs N aba calls" says how far the environment's Python is
from the library it stands on, and the ratio survives a loaded machine better than a time does: each case is
timed in CPU time between two aba blocks, its ratio taken to their mean, and the median over `repeat`
interleaved repeats is reported.

The cases (the contour task under the variable regime, the randomised robot, zero corrections):
- ``teleop_sim``: `Teleop` under teleop-sim's recording operator, no estimator: 2 physics steps a period;
- ``trial_no_comp``: a finetune trial's `FinetuneEnv` (the benchmark operator) without compensation:
  the same world, 2 physics steps;
- ``trial_smith_echo``: the echo-aligned Smith predictor, which runs its own robot model beside the world:
  4 physics steps a period;
- ``trial_flexid``: the learned residual over the Smith predictor (the finetune stage's incumbent base)
  with the delay estimator running every tick (models/delay_rnn's GRU if given, else the newest sample);
  the policy's forward pass is the trainer's, once a decision, and not timed here.
Each case's reset is timed on its own (the median: the operator's plan, IK over the whole path, cached by
`teleop.nominal_plan` after a process's first episode of a task and length), and the plan once, cold.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from pipeline.bench.record import BENCH_DIR, write_bench
from pipeline.delay import baselines, episodes, network
from pipeline.nn import delay_rnn
from pipeline.rl import env as finetune_env
from pipeline.rl.estimator import LastObserved, OnlineEstimator, load_delay_estimator
from pipeline.sim import iiwa, teleop

TARGET_ABA_CALLS_PER_PERIOD = 40.0  # issue 26: the environment's step at most 40 bare aba calls' worth
ABA_CALLS = 20_000  # per repeat: ~50 ms, long enough for CPU time's resolution
TASK, REGIME = "contour", "variable"  # contact and motion: the task that exercises every term of a step


def _textbook_inverse_kinematics(robot: iiwa.Iiwa, target_m, q0, iterations: int) -> np.ndarray:
    """The IK iteration as written before issue 26 (the naive method): forward kinematics and the Jacobian
    as two pinocchio calls, np.linalg.norm, np.linalg.solve and np.eye on every iteration."""
    q = np.array(q0, dtype=float)
    for _ in range(iterations):
        error = target_m - robot.flange_pose(q).translation
        if np.linalg.norm(error) < iiwa.IK_TOLERANCE_M:
            break
        jac = robot.jacobian(q)[:3]
        q = q + jac.T @ np.linalg.solve(jac @ jac.T + 1e-4 * np.eye(3), error)
    return q


def _cpu_seconds(work: Callable[[], object]) -> float:
    start = time.process_time()
    work()
    return time.process_time() - start


class _Case:
    """One environment as its user builds and steps it: `reset` builds a fresh episode (its own seed),
    `run` steps it to its end with zero corrections (teleop-sim's loop, or FinetuneEnv.step per decision)."""

    def __init__(self, name: str, estimator: OnlineEstimator | None, physics_steps: int, duration_s: float):
        self.name, self.estimator, self.physics_steps = name, estimator, physics_steps
        self.duration_s = duration_s
        self.seed = 0

    def reset(self) -> None:
        self.seed += 1
        if self.name == "teleop_sim":
            config = teleop.TeleopConfig(task=TASK, regime=REGIME, duration_s=self.duration_s)
            self.world = teleop.Teleop(config, np.random.default_rng([26, self.seed]))
            return
        config = teleop.TeleopConfig(
            task=TASK, regime=REGIME, duration_s=self.duration_s, operator=teleop.OperatorSettings()
        )
        controller = self.name.removeprefix("trial_")
        self.env = finetune_env.FinetuneEnv(config, self.estimator, controller=controller, base="smith")
        self.env.reset(seed=self.seed)
        self.world = self.env.world

    def run(self) -> None:
        if self.name == "teleop_sim":
            zero = np.zeros(iiwa.N_JOINTS)
            for _ in range(self.world.steps):
                self.world.step(zero)
            return
        hold = np.full(iiwa.N_JOINTS, self.env.zero_action)
        done = False
        while not done:
            _, _, terminated, truncated, _ = self.env.step(hold)
            done = terminated or truncated


def _environment(periods: int, repeats: int, estimator: OnlineEstimator, robot: iiwa.Iiwa) -> dict:
    pin, model, data = robot.pin, robot.model, robot.data
    rng = np.random.default_rng(0)
    q, qd, tau = rng.uniform(-1, 1, 7), rng.uniform(-1, 1, 7), rng.uniform(-5, 5, 7)

    def aba_block() -> None:
        for _ in range(ABA_CALLS):
            pin.aba(model, data, q, qd, tau)

    duration_s = periods / teleop.CONTROL_HZ
    cases = [
        _Case("teleop_sim", None, 2, duration_s),
        _Case("trial_no_comp", estimator, 2, duration_s),
        _Case("trial_smith_echo", estimator, 4, duration_s),
        _Case("trial_flexid", estimator, 4, duration_s),
    ]
    aba_s, per_period, per_reset = [], {c.name: [] for c in cases}, {c.name: [] for c in cases}
    for _ in range(repeats):
        for case in cases:
            # aba timed right before and right after each case: the ratio's two sides share the machine's
            # state of that moment (another process's burst slows both)
            before = _cpu_seconds(aba_block) / ABA_CALLS
            reset_s = _cpu_seconds(case.reset)
            run_s = _cpu_seconds(case.run)
            after = _cpu_seconds(aba_block) / ABA_CALLS
            aba_here = 0.5 * (before + after)
            aba_s += [before, after]
            per_reset[case.name].append(reset_s / aba_here)
            per_period[case.name].append(run_s / case.world.k / aba_here)
    aba = float(np.median(aba_s))
    # the operator's plan (IK over the whole path), which a process computes once per task and length
    # (`teleop.nominal_plan`) and every later reset reads: timed cold, on its own
    plan_s = _cpu_seconds(lambda: teleop.Operator(iiwa.Iiwa(), TASK, duration_s, iiwa.WALL).plan())
    results = {}
    for case in cases:
        calls = float(np.median(per_period[case.name]))
        results[case.name] = {
            "aba_calls_per_period": calls,
            "us_per_period": calls * aba * 1e6,
            "physics_steps_per_period": case.physics_steps,
            "aba_calls_per_physics_step": calls / case.physics_steps,
            "reset_ms": float(np.median(per_reset[case.name])) * aba * 1e3,
            "within_target": calls <= TARGET_ABA_CALLS_PER_PERIOD,
        }
    return {
        "aba_us": aba * 1e6,
        "aba_calls_per_s": 1.0 / aba,
        "cases": results,
        "plan_ms": plan_s * 1e3,
        "plan_targets": periods + 1,
    }


def _ik(robot: iiwa.Iiwa, repeats: int) -> dict:
    """The operator's IK (4 iterations, warm-started, along the contour) against the textbook iteration:
    the same joint angles, bit for bit, and the time ratio."""
    path, _ = teleop.task_path(TASK, 2.0, teleop.CONTROL_HZ, teleop.start_position(TASK))
    targets = path + np.random.default_rng(3).normal(0, 0.005, path.shape)  # the force loop's depth moves it
    start_q = robot.inverse_kinematics(path[0], teleop.Q_HOME, iterations=300)

    def run(solve) -> np.ndarray:
        q, rows = start_q, []
        for target in targets:
            q = solve(target, q)
            rows.append(q)
        return np.array(rows)

    def fast(target, q):
        return robot.inverse_kinematics(target, q, iterations=4)

    def slow(target, q):
        return _textbook_inverse_kinematics(robot, target, q, 4)

    equal = bool(np.array_equal(run(fast), run(slow)))
    ratios = [_cpu_seconds(lambda: run(slow)) / _cpu_seconds(lambda: run(fast)) for _ in range(repeats)]
    return {"targets": len(targets), "textbook_over_flexid": float(np.median(ratios)), "equal": equal}


def _estimator_ticks(model_dir: Path | None, hidden: int, ticks: int) -> dict:
    """Per-tick cost of the online GRU estimator and of its base alone, on a burst episode."""
    period = 1.0 / teleop.CONTROL_HZ
    spec = episodes.LinkSpec(period, ticks * period + 0.5, 0.0, 0.01, 0.03, 50.0, network.RegimeShape())
    ep = episodes.synthetic("burst", spec, np.random.default_rng(0), "bench")
    obs = ep.log.observed()
    stream = [baselines.StationTick.from_log(obs, k) for k in range(len(ep.log))]
    source = "untrained (architecture only)"
    if model_dir is not None and (model_dir / "model.safetensors").is_file():
        model, config = delay_rnn.load(model_dir)
        base_cfg = config["architecture"]["base"]
        base = baselines.Choice(base_cfg["name"], tuple(base_cfg["params"].items())).online(period)
        hidden = config["architecture"]["hidden"]
        source = str(model_dir)
    else:
        torch.manual_seed(0)
        model = delay_rnn.DelayGRU(hidden).double().eval()
        base = baselines.AgeAware(period)
    results, worst = {}, {}
    for label, estimator in (
        ("base_only", base),
        ("gru_with_base", delay_rnn.GRUDelayEstimator(model, base, period)),
    ):
        estimator.reset()
        times = np.empty(len(stream))
        for i, tick in enumerate(stream):
            start = time.perf_counter()
            estimator.update(tick)
            times[i] = time.perf_counter() - start
        results[label] = float(times.mean() * 1e3)
        worst[label] = float(np.percentile(times, 99) * 1e3)
    return {
        "model": source,
        "hidden": hidden,
        "ticks": len(stream),
        "ms_per_tick": results,
        "p99_ms_per_tick": worst,
    }


def main(
    steps: int = 1000,
    model_dir: Path | None = Path("models/delay_rnn"),
    out_dir: Path = BENCH_DIR,
    repeat: int = 5,
) -> dict:
    """steps: control periods per case and repeat (one episode of steps × 2 ms); repeat: interleaved
    repeats (medians reported)."""
    torch.set_num_threads(1)
    load_before = os.getloadavg()
    have_model = model_dir is not None and (model_dir / "model.safetensors").is_file()
    estimator = load_delay_estimator(model_dir) if have_model else LastObserved()
    robot = iiwa.Iiwa()
    environment = _environment(steps, repeat, estimator, robot)
    ik = _ik(robot, repeat)
    est = _estimator_ticks(model_dir, 16, steps)
    budget_ms = 1e3 / teleop.CONTROL_HZ
    gru_ms = est["ms_per_tick"]["gru_with_base"]
    world = environment["cases"]["teleop_sim"]
    results = {
        "aba_calls_per_s": environment["aba_calls_per_s"],
        "env_steps_per_s": 1e6 / world["us_per_period"],  # teleop-sim's control periods per CPU second
        "realtime_factor": 1e6 / world["us_per_period"] / teleop.CONTROL_HZ,
        "target_aba_calls_per_period": TARGET_ABA_CALLS_PER_PERIOD,
        "environment": environment,
        "estimator_in_trial_flexid": str(model_dir) if have_model else "LastObserved (no delay model)",
        "ik": ik,
        "control_period_ms": budget_ms,
        "delay_estimator": est,
        "gru_ms_per_tick_over_control_period": gru_ms / budget_ms,
        "gru_p99_ms_over_control_period": est["p99_ms_per_tick"]["gru_with_base"] / budget_ms,
        "gru_step_every_ticks": delay_rnn.STEP_TICKS,
        "periods_per_case": steps,
        "repeats": repeat,
        "load_average_1min": {"before": load_before[0], "after": os.getloadavg()[0]},
    }
    path = write_bench("teleop", results, out_dir)
    print("flexid bench teleop (CPU time; medians of interleaved repeats)")
    print(
        f"  bare pinocchio aba:  {environment['aba_us']:.2f} µs = {environment['aba_calls_per_s']:,.0f} aba calls/s"
    )
    print(
        f"  one control period (2 ms) of the {TASK} task, in aba calls' worth (target ≤ {TARGET_ABA_CALLS_PER_PERIOD:g}):"
    )
    for name, case in environment["cases"].items():
        print(
            f"    {name:<18} {case['aba_calls_per_period']:6.1f} aba calls ({case['us_per_period']:6.1f} µs, "
            f"{case['physics_steps_per_period']} physics steps: {case['aba_calls_per_physics_step']:.1f} each); "
            f"reset {case['reset_ms']:.1f} ms (plan cached)"
        )
    print(
        f"  the operator's plan ({environment['plan_targets']} IK targets, once per task and length): "
        f"{environment['plan_ms']:.0f} ms cold"
    )
    print(
        f"  operator IK, {ik['targets']} warm-started targets: the textbook iteration takes "
        f"{ik['textbook_over_flexid']:.2f}× flexid's; same joint angles bit for bit: {ik['equal']}"
    )
    print(
        f"  delay estimator ({est['model']}, hidden {est['hidden']}): GRU + base {gru_ms:.3f} ms per tick "
        f"(base alone {est['ms_per_tick']['base_only']:.4f} ms), {gru_ms / budget_ms:.1%} of a {budget_ms:g} ms "
        f"control period; 99th percentile {est['p99_ms_per_tick']['gru_with_base']:.3f} ms"
    )
    print(f"  load average (1 min): {load_before[0]:.1f} before, {os.getloadavg()[0]:.1f} after")
    print(f"  written to {path}")
    return results
