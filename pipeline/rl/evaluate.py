"""The evaluation: every controller on the same seeded trials (robot, delays and losses drawn from one seed
per trial, never a training seed), per-cell statistics with 95 % intervals, the fraction of the
no-compensation → floor gap each controller closes, and the paired test of flexid against the Smith
predictor.

The trials are independent items (`evaluate_cases` → `pipeline.parallel.map_items`, one Ray task per case
(regime, task, k) running the five controllers on that case's seed). A task gets everything as data: the
params, the greedy policy as its weights (`dqn.PolicySpec`), the delay estimator as its files' bytes
(`estimator.EstimatorSpec`), and builds its own environments; the only file it reads is a real round-trip
trace under the trace regime (`trace_dir`, an absolute path the workers must see). The results come back in
case order, so the metrics are byte-identical whatever the number of workers.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from scipy import stats

from pipeline import parallel
from pipeline.params import FinetuneParams
from pipeline.rl import train
from pipeline.rl.dqn import PolicySpec
from pipeline.rl.env import CONTROLLERS, USES_ESTIMATE, FinetuneEnv
from pipeline.rl.estimator import EstimatorSpec, OnlineEstimator, build_estimator
from pipeline.sim import iiwa, teleop

METRICS = ("force_rms_n", "force_rms_contact_n", "joint_rms_rad", "energy_nm2s", "render_rms_n")
# the approach ends at 0.5 s and the desired force starts at 0.6 s; from 1 s on, the contact is made in every
# controller and what is left is tracking under delay (the whole-episode E_f is dominated by the approach)
CONTACT_FROM_S = 1.0
WARMUP_S = 0.5  # the estimator's first round trips are not yet observed
EVAL_PHASE = 2
GAP_METRICS = ("force_rms_n", "force_rms_contact_n", "joint_rms_rad")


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
    while not done:
        obs, _, terminated, truncated, info = env.step(policy(obs))
        done = terminated or truncated
    trace = {k: np.asarray(v) for k, v in env.trace.items()}
    world = env.world
    duration_s = world.steps / teleop.CONTROL_HZ
    contact = np.arange(1, len(trace["force_error_n"]) + 1) / teleop.CONTROL_HZ >= CONTACT_FROM_S
    row = {
        "force_rms_n": float(np.sqrt(np.mean(trace["force_error_n"] ** 2))),
        "force_rms_contact_n": float(np.sqrt(np.mean(trace["force_error_n"][contact] ** 2)))
        if contact.any()
        else None,
        "joint_rms_rad": float(np.sqrt(np.mean(trace["joint_error_rad"] ** 2))),
        "energy_nm2s": world.energy_nm2s,
        "render_rms_n": float(np.sqrt(np.mean(trace["render_error_n"] ** 2))),
        "diverged": bool(terminated),
        "saturated": bool(world.saturated),
        "time_to_event_s": env.first_event_s if env.first_event_s is not None else duration_s,
        "gate_clips": int(info.get("gate_clips", 0)),
        "gate_clip_fraction": int(info.get("gate_clips", 0)) / max(1, env.gate.steps * iiwa.N_JOINTS),
    }
    if env.controller in USES_ESTIMATE:
        error_s = np.abs(trace["estimate_s"] - trace["true_delay_s"])
        warm = np.arange(len(error_s)) / teleop.CONTROL_HZ >= WARMUP_S
        row["delay_estimate_mae_ms"] = float(np.mean(error_s) * 1e3)
        row["delay_estimate_mae_after_warmup_ms"] = (
            float(np.mean(error_s[warm]) * 1e3) if warm.any() else None
        )
    return row, trace


@dataclass(frozen=True)
class EvalSetup:
    """What every evaluation trial shares (pickled once per run into the Ray tasks)."""

    cfg: FinetuneParams
    seed: int
    estimator: EstimatorSpec | OnlineEstimator
    policy: PolicySpec  # the flexid controller's greedy policy
    trace_dir: str  # absolute: a worker's working folder is not the driver's
    figure_case: tuple[str, str, int]  # (task, regime, k) whose force-error traces come back for the figure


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


def evaluate_case(setup: EvalSetup, case: EvalCase) -> dict:
    """The five controllers on one case's seed: {"rows": {controller: metrics}, "figure": {controller:
    force error per period} for the figure's case, else None}."""
    import torch

    torch.use_deterministic_algorithms(True)
    cfg = setup.cfg
    estimator = build_estimator(setup.estimator)
    greedy = setup.policy.build()
    rows: dict[str, dict] = {}
    figure: dict[str, np.ndarray] | None = (
        {} if (case.task, case.regime, case.k) == setup.figure_case else None
    )
    for controller in CONTROLLERS:
        env = train.make_env(
            cfg, estimator, cfg.eval_duration_s, setup.trace_dir, controller=controller, record=True
        )
        policy = greedy if controller == "flexid" else functools.partial(_hold, env.zero_action)
        rng = np.random.default_rng(
            [setup.seed, train.STREAM, EVAL_PHASE, case.regime_index, case.task_index, case.k]
        )
        row, trace = run_trial(env, policy, rng, case.task, case.regime, case.trace, case.trace_start_s)
        rows[controller] = row
        if figure is not None:
            figure[controller] = trace["force_error_n"]
    return {"rows": rows, "figure": figure}


def _hold(zero_action: int, obs: np.ndarray) -> np.ndarray:
    """The controllers without a policy: every branch at the zero increment."""
    return np.full(iiwa.N_JOINTS, zero_action)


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


def interval(values: list[float]) -> dict:
    """Mean with a two-sided 95 % Student-t interval over trials."""
    x = np.asarray(values, dtype=float)
    mean = float(np.mean(x))
    half = float(stats.t.ppf(0.975, len(x) - 1) * np.std(x, ddof=1) / np.sqrt(len(x))) if len(x) > 1 else None
    return {"mean": mean, "ci95": [mean - half, mean + half] if half is not None else None}


def cell_summary(rows: dict[str, list[dict]]) -> dict:
    """rows[controller] = the trials of one (regime, task) cell, in the same seed order for every controller."""
    out: dict = {"controllers": {}}
    for name, trials in rows.items():
        if any(t["force_rms_contact_n"] is None for t in trials):
            raise ValueError(f"episodes shorter than {CONTACT_FROM_S} s have no contact phase to measure")
        summary = {m: interval([t[m] for t in trials]) for m in METRICS}
        summary["diverged_fraction"] = float(np.mean([t["diverged"] for t in trials]))
        summary["saturated_fraction"] = float(np.mean([t["saturated"] for t in trials]))
        summary["time_to_event_s"] = interval([t["time_to_event_s"] for t in trials])
        summary["gate_clips"] = int(sum(t["gate_clips"] for t in trials))
        if "delay_estimate_mae_ms" in trials[0]:
            for key in ("delay_estimate_mae_ms", "delay_estimate_mae_after_warmup_ms"):
                values = [t[key] for t in trials if t[key] is not None]
                summary[key] = float(np.mean(values)) if values else None
        out["controllers"][name] = summary
    # is there a gap at all? no_comp − floor on the same seeds; a fraction of a gap whose interval reaches 0 is
    # noise over noise, so it is not reported
    out["no_comp_minus_floor"] = {m: paired(rows["no_comp"], rows["floor"], m) for m in GAP_METRICS}
    significant = {
        m: bool(d["difference"]["ci95"] is not None and d["difference"]["ci95"][0] > 0)
        for m, d in out["no_comp_minus_floor"].items()
    }
    out["gap_closed"] = gap_closed({n: out["controllers"][n] for n in rows}, significant)
    if "flexid" in rows and "smith" in rows:
        out["flexid_vs_smith"] = paired(rows["flexid"], rows["smith"])
        out["flexid_vs_smith_contact"] = paired(rows["flexid"], rows["smith"], "force_rms_contact_n")
    return out


def gap_closed(summary: dict, significant: dict[str, bool]) -> dict:
    """Per metric, (no_comp − controller) / (no_comp − floor) of the cell means: 1 reaches the floor, 0 does
    nothing, < 0 is worse than no compensation, > 1 beats the floor (which has no corrections). None where
    the paired no_comp − floor interval is not above zero (no gap to close)."""
    out: dict = {}
    for metric in GAP_METRICS:
        base, floor = summary["no_comp"][metric]["mean"], summary["floor"][metric]["mean"]
        gap = base - floor
        out[metric] = {
            name: (float((base - summary[name][metric]["mean"]) / gap) if significant[metric] else None)
            for name in CONTROLLERS
            if name in summary and name not in ("no_comp", "floor")
        }
    return out


def paired(a: list[dict], b: list[dict], metric: str = "force_rms_n") -> dict:
    """Paired t-test of a against b on the same seeds: mean difference a − b with its 95 % interval, the
    relative change of the means, and the two-sided p-value."""
    x = np.array([t[metric] for t in a])
    y = np.array([t[metric] for t in b])
    diff = x - y
    result = {"metric": metric, "n": len(diff), "difference": interval(diff.tolist())}
    result["relative_change"] = float(np.mean(x) / np.mean(y) - 1) if np.mean(y) > 0 else None
    if len(diff) > 1 and np.std(diff) > 0:
        result["p_value"] = float(stats.ttest_rel(x, y).pvalue)
    else:
        result["p_value"] = None
    return result
