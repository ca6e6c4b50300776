"""The evaluation: every controller on the same seeded trials (robot, delays and losses drawn from one seed
per trial, never a training or validation seed), per-regime means with bootstrap intervals, and paired tests
that fit heavy tails (`pipeline.rl.stats`), Holm-corrected over the table.

Metrics per trial (the seed's, Section 5.3, as it defines them):
- ``render_rms_n``, E_f: RMS over the episode of |f̂ − f|, the force the operator is rendered against the
  true contact force now (haptic transparency);
- ``joint_rms_rad``, E_q: RMS of |q − q_des|, q_des the nominal trajectory (the path's inverse kinematics
  without force feedback);
- ``energy_nm2s``: ∫|τ|² dt of the applied joint torques;
- ``stability_s`` (the jump trials only): the time from a 10 → 300 ms one-way delay jump until divergence
  (|q̇| > 10 rad/s, |f| > 500 N), torque saturation, the operator's command at its ±5 cm limit, or the
  pressing force leaving (0, 4·F_d] once in contact; the time left in the trial when none happens;
- ``task_force_rms_n`` / ``task_force_rms_contact_n``: the task's force-tracking error, |contact force −
  desired force| at the robot, over the episode and from 1 s on (a second, labelled metric: it holds the
  contour's sideways friction, which no controller can remove).

The trials are independent items (`evaluate_cases` → `pipeline.parallel.map_items`, one Ray task per case
(regime, task, k) running every controller on that case's seed); the results come back in case order, so
the metrics are byte-identical whatever the number of workers.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from pipeline import parallel
from pipeline.params import FinetuneParams
from pipeline.rl import numerics, stats, train
from pipeline.rl.dqn import PolicySpec
from pipeline.rl.env import CONTROLLERS, NO_FORCE_GAINS, FinetuneEnv, ForceGains
from pipeline.rl.estimator import EstimatorSpec, OnlineEstimator, build_estimator
from pipeline.sim import iiwa, teleop

METRICS = ("render_rms_n", "joint_rms_rad", "energy_nm2s", "task_force_rms_n", "task_force_rms_contact_n")
CONTACT_FROM_S = 1.0  # from 1 s on, the contact is made in every controller
WARMUP_S = 0.5  # the estimator's first round trips are not yet observed
EVAL_PHASE = 2
JUMP = "jump"
PRESSING_BAND = (0.0, 4.0 * teleop.DESIRED_FORCE_N)


@dataclass(frozen=True)
class Tuned:
    """What the stage chose on training and validation seeds and every evaluation trial uses."""

    force_gains: ForceGains = NO_FORCE_GAINS
    passivity_ports: str = "both"  # the ends the passivity scheme controls (pipeline.rl.passivity.PORTS)
    base: str | None = None  # the base the residual trained over; None: finetune.residual_base
    # flexid's base per regime (the one chosen on validation, `tune.select_bases`); missing: `base`
    bases: dict[str, str] = field(default_factory=dict)
    keep_residual: dict[str, bool] = field(default_factory=dict)  # per regime; missing: kept

    def base_for(self, regime: str, default: str) -> str:
        return self.bases.get(regime, self.base or default)

    def residual_for(self, regime: str, default: str) -> bool:
        """The learned correction acts only over the base it trained over, and where it was kept."""
        trained_over = self.base or default
        return self.base_for(regime, default) == trained_over and self.keep_residual.get(regime, True)


def controller_env(
    cfg: FinetuneParams,
    estimator: OnlineEstimator,
    controller: str,
    tuned: Tuned,
    duration_s: float,
    regime: str,
    trace_dir: str = teleop.TeleopConfig.trace_dir,
    record: bool = True,
) -> FinetuneEnv:
    return train.make_env(
        cfg,
        estimator,
        duration_s,
        trace_dir,
        controller=controller,
        record=record,
        base=tuned.base_for(regime, cfg.residual_base),
        force_gains=tuned.force_gains,
        residual=tuned.residual_for(regime, cfg.residual_base),
        passivity_ports=tuned.passivity_ports,
    )


def run_trial(
    env: FinetuneEnv,
    policy: Callable[[np.ndarray], np.ndarray],
    rng: np.random.Generator,
    task: str,
    regime: str,
    trace: str | None = None,
    trace_start_s: float = 0.0,
) -> tuple[dict, dict]:
    """One episode (under the trace regime, real trace `trace` from `trace_start_s` on); returns (its metrics,
    its per-period traces)."""
    options = {"task": task, "regime": regime, "rng": rng, "trace": trace, "trace_start_s": trace_start_s}
    obs, _ = env.reset(options=options)
    done = terminated = False
    info: dict = {}
    at_limit: list[bool] = []
    while not done:
        obs, _, terminated, truncated, info = env.step(policy(obs))
        at_limit.append(abs(env.world.operator.integral_m) >= teleop.DEPTH_LIMIT_M)
        done = terminated or truncated
    trace = {k: np.asarray(v) for k, v in env.trace.items()}
    world = env.world
    time_s = np.arange(1, len(trace["render_error_n"]) + 1) / teleop.CONTROL_HZ
    contact = time_s >= CONTACT_FROM_S

    def rms(x: np.ndarray) -> float:
        return float(np.sqrt(np.mean(x**2)))

    row = {
        "render_rms_n": rms(trace["render_error_n"]),
        "joint_rms_rad": rms(trace["joint_error_rad"]),
        "energy_nm2s": world.energy_nm2s,
        "task_force_rms_n": rms(trace["force_error_n"]),
        "task_force_rms_contact_n": rms(trace["force_error_n"][contact]) if contact.any() else None,
        "diverged": bool(terminated),
        "saturated": bool(world.saturated),
        "gate_clips": int(info.get("gate_clips", 0)),
        "gate_clip_fraction": int(info.get("gate_clips", 0)) / max(1, env.gate.steps * iiwa.N_JOINTS),
    }
    if regime == JUMP:
        row["stability_s"] = stability_time(
            env, time_s, trace, np.repeat(at_limit, env.action_every), bool(terminated)
        )
    if world.estimator is not None:
        error_s = np.abs(trace["estimate_s"] - trace["true_delay_s"])
        warm = time_s - 1 / teleop.CONTROL_HZ >= WARMUP_S
        row["delay_estimate_mae_after_warmup_ms"] = (
            float(np.mean(error_s[warm]) * 1e3) if warm.any() else None
        )
    return row, trace


def stability_time(
    env: FinetuneEnv, time_s: np.ndarray, trace: dict, at_limit: np.ndarray, diverged: bool
) -> float:
    """Seconds from the delay jump to the first loss of stability (see the module's definition)."""
    jump_s, end_s = env.world.config.jump_at_s, env.world.steps / teleop.CONTROL_HZ
    pressing = trace["pressing_force_n"]
    after = time_s > jump_s
    lost = after & ((pressing <= PRESSING_BAND[0]) | (pressing > PRESSING_BAND[1]) | at_limit[: len(time_s)])
    events = [time_s[lost][0]] if lost.any() else []
    if env.first_event_s is not None and env.first_event_s > jump_s:
        events.append(env.first_event_s)  # divergence or torque saturation
    if diverged:
        events.append(time_s[-1])
    return float(min(events) - jump_s) if events else float(end_s - jump_s)


@dataclass(frozen=True)
class EvalSetup:
    """What every evaluation trial shares (pickled once per run into the Ray tasks)."""

    cfg: FinetuneParams
    seed: int
    estimator: EstimatorSpec | OnlineEstimator
    policy: PolicySpec  # the flexid controller's greedy policy
    trace_dir: str  # absolute: a worker's working folder is not the driver's
    figure_case: tuple[str, str, int]  # (task, regime, k) whose force-error traces come back for the figure
    tuned: Tuned = Tuned()


@dataclass(frozen=True)
class EvalCase:
    """One (regime, task, k) trial; under the trace regime, which real trace and from where (drawn by the
    driver, which has the traces' lengths)."""

    regime_index: int
    regime: str
    task_index: int
    task: str
    k: int
    trace: str | None = None
    trace_start_s: float = 0.0

    @property
    def name(self) -> str:
        return f"trial {self.regime}/{self.task}/{self.k}"


def hold_policy(zero_action: int) -> Callable[[np.ndarray], np.ndarray]:
    return functools.partial(_hold, zero_action)


def _hold(zero_action: int, obs: np.ndarray) -> np.ndarray:
    """The controllers without a policy: every branch at the zero increment."""
    return np.full(iiwa.N_JOINTS, zero_action)


def evaluate_case(setup: EvalSetup, case: EvalCase) -> dict:
    """Every controller on one case's seed: {"rows": {controller: metrics}, "figure": {controller: rendered
    force error per period} for the figure's case, else None}."""
    numerics.pin()  # its own process: before its first torch operation (pipeline.rl.numerics)
    cfg = setup.cfg
    estimator = build_estimator(setup.estimator)
    greedy = setup.policy.build()
    duration_s = cfg.jump_duration_s if case.regime == JUMP else cfg.eval_duration_s
    rows: dict[str, dict] = {}
    figure = {} if (case.task, case.regime, case.k) == setup.figure_case else None
    for controller in CONTROLLERS:
        env = controller_env(
            cfg, estimator, controller, setup.tuned, duration_s, case.regime, setup.trace_dir
        )
        policy = greedy if controller == "flexid" else hold_policy(env.zero_action)
        rng = np.random.default_rng(
            [setup.seed, train.STREAM, EVAL_PHASE, case.regime_index, case.task_index, case.k]
        )
        row, trace = run_trial(env, policy, rng, case.task, case.regime, case.trace, case.trace_start_s)
        rows[controller] = row
        if figure is not None:
            figure[controller] = trace["render_error_n"]
    return {"rows": rows, "figure": figure}


def evaluate_cases(
    setup: EvalSetup, cases: Sequence[EvalCase], workers: parallel.Workers = parallel.SERIAL
) -> list[dict]:
    """`evaluate_case` over `cases`, in order, on `workers`."""
    return parallel.map_items(
        functools.partial(evaluate_case, setup),
        cases,
        workers,
        desc="finetune: evaluate",
        names=[c.name for c in cases],
        unit="trial",
    )


def test_cases(cfg: FinetuneParams, seed: int, traces: dict) -> tuple[list[EvalCase], dict]:
    """The test cases (regime × task × trial, then the jump trials) and where the trace trials start."""
    names = list(traces)
    cases, trace_trials = [], {t: [] for t in cfg.tasks}
    for ri, regime in enumerate(cfg.regimes):
        for ti, task in enumerate(cfg.tasks):
            for k in range(cfg.trials):
                name, start_s = None, 0.0
                if regime == "trace":
                    # as teleop-sim: the trials take the traces in turn, each from a seeded point of the trace
                    name = names[(ti * cfg.trials + k) % len(names)]
                    pick = np.random.default_rng([seed, train.STREAM, EVAL_PHASE, 1000 + ri, ti, k])
                    room = (
                        traces[name].send_s[-1] - cfg.eval_duration_s - float(traces[name].rtt_s.max()) - 2.0
                    )
                    start_s = float(pick.uniform(0, max(room, 0.0)))
                    trace_trials[task].append({"trace": name, "start_s": start_s})
                cases.append(EvalCase(ri, regime, ti, task, k, name, start_s))
    jump_index = len(cfg.regimes)
    for ti, task in enumerate(cfg.tasks):
        cases += [EvalCase(jump_index, JUMP, ti, task, k) for k in range(cfg.jump_trials)]
    return cases, trace_trials


def mean_ci(values: list[float], seed: int) -> dict:
    x = np.asarray(values, dtype=float)
    return {"mean": float(np.mean(x)), "ci95": stats.bootstrap_mean_ci(x, seed), "n": len(x)}


def summarise(trials: dict[str, list[dict]], seed: int) -> dict:
    """trials[controller] = the trials of one regime, in the same seed order for every controller."""
    out: dict = {}
    for name, rows in trials.items():
        summary = {m: mean_ci([t[m] for t in rows], seed) for m in METRICS if rows[0].get(m) is not None}
        if "stability_s" in rows[0]:
            summary["stability_s"] = mean_ci([t["stability_s"] for t in rows], seed)
        summary["diverged_fraction"] = float(np.mean([t["diverged"] for t in rows]))
        summary["saturated_fraction"] = float(np.mean([t["saturated"] for t in rows]))
        summary["gate_clip_fraction"] = float(np.mean([t["gate_clip_fraction"] for t in rows]))
        values = [
            t["delay_estimate_mae_after_warmup_ms"]
            for t in rows
            if t.get("delay_estimate_mae_after_warmup_ms")
        ]
        if values:
            summary["delay_estimate_mae_after_warmup_ms"] = float(np.mean(values))
        out[name] = summary
    return out


def paired_test(trials: dict[str, list[dict]], a: str, b: str, metric: str, seed: int) -> dict:
    test = stats.paired([t[metric] for t in trials[a]], [t[metric] for t in trials[b]], seed)
    return {"a": a, "b": b, "metric": metric, **test}
