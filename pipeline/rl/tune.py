"""The choices made before the test trials, each on seeds the evaluation never uses.

- The force loop's gains (`tune_force_loop`): every (k_p, k_i) pair of `finetune.force_loop` on the tuning
  seeds (phase 3: `tune_trials` per task and training regime), the lowest mean E_f wins (ties: the first,
  i.e. the gentlest, in the grid's order). The Smith predictors have nothing to tune: the model is the
  nominal robot, and the alignment is the estimate, the truth or the echo by construction.
- The best classical controller (`score_controllers`): every deployable controller on the validation seeds
  (phase 4), per training regime; the lowest mean E_f.
- Whether the residual is kept in a regime (`keep_residual`): flexid's greedy policy against its base on the
  validation seeds and on seeds of the training stream (phase 1, the fine-tuning phase's branch; the same
  trials for both controllers); kept where both mean differences are below zero.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable

import numpy as np

from pipeline.params import FinetuneParams
from pipeline.rl import evaluate, train
from pipeline.rl.dqn import PolicySpec
from pipeline.rl.env import ForceGains
from pipeline.rl.estimator import OnlineEstimator

Policy = Callable[[np.ndarray], np.ndarray]


def episode_rows(
    cfg: FinetuneParams,
    seed: int,
    estimator: OnlineEstimator,
    controller: str,
    tuned: evaluate.Tuned,
    phase: str,
    regimes: list[str],
    trials: int,
    policy: PolicySpec | None = None,
    randomise: bool = True,
) -> dict[str, list[dict]]:
    """Per regime, the metrics of `controller` on phase `phase`'s seeds (tasks × trials), in seed order."""
    greedy = policy.build() if policy is not None else None
    out: dict[str, list[dict]] = {}
    for ri, regime in enumerate(regimes):
        env = evaluate.controller_env(
            cfg, estimator, controller, tuned, cfg.eval_duration_s, regime, record=True
        )
        act = (
            greedy
            if (greedy is not None and controller == "flexid")
            else evaluate.hold_policy(env.zero_action)
        )
        rows = []
        for ti, task in enumerate(cfg.tasks):
            for k in range(trials):
                rng = np.random.default_rng([seed, train.STREAM, train.PHASES[phase], ri, ti, k])
                rows.append(evaluate.run_trial(env, act, rng, task, regime)[0])
        out[regime] = rows
    return out


def mean_render(rows: dict[str, list[dict]]) -> float:
    return float(np.mean([r["render_rms_n"] for trials in rows.values() for r in trials]))


def tune_force_loop(
    cfg: FinetuneParams, seed: int, estimator: OnlineEstimator
) -> tuple[ForceGains, list[dict]]:
    grid = []
    for kp, ki in itertools.product(cfg.force_loop.proportional, cfg.force_loop.integral_per_s):
        gains = ForceGains(kp, ki)
        rows = episode_rows(
            cfg,
            seed,
            estimator,
            "force_loop",
            evaluate.Tuned(force_gains=gains),
            "tune",
            cfg.train_regimes,
            cfg.tune_trials,
        )
        grid.append({"proportional": kp, "integral_per_s": ki, "render_rms_n": mean_render(rows)})
    best = min(range(len(grid)), key=lambda i: grid[i]["render_rms_n"])
    return ForceGains(grid[best]["proportional"], grid[best]["integral_per_s"]), grid


def score_controllers(
    cfg: FinetuneParams,
    seed: int,
    estimator: OnlineEstimator,
    tuned: evaluate.Tuned,
    controllers: tuple[str, ...],
) -> dict[str, dict[str, float]]:
    """Validation E_f per controller and training regime, and pooled ('all')."""
    scores: dict[str, dict[str, float]] = {}
    for name in controllers:
        rows = episode_rows(
            cfg, seed, estimator, name, tuned, "validate", cfg.train_regimes, cfg.validation_trials
        )
        scores[name] = {r: float(np.mean([t["render_rms_n"] for t in rows[r]])) for r in rows}
        scores[name]["all"] = mean_render(rows)
    return scores


def validation_score(
    cfg: FinetuneParams, seed: int, estimator: OnlineEstimator, tuned: evaluate.Tuned
) -> Callable[[PolicySpec], float]:
    """validate(policy) → flexid's pooled validation E_f with that policy (the training's checks)."""

    def validate(policy: PolicySpec) -> float:
        rows = episode_rows(
            cfg,
            seed,
            estimator,
            "flexid",
            tuned,
            "validate",
            cfg.train_regimes,
            cfg.validation_trials,
            policy,
        )
        return mean_render(rows)

    return validate


def keep_residual(
    cfg: FinetuneParams, seed: int, estimator: OnlineEstimator, tuned: evaluate.Tuned, policy: PolicySpec
) -> dict[str, dict]:
    """Per training regime: flexid − base E_f on the validation seeds and on training-stream seeds; kept where
    both are below zero. The trace and jump regimes have no training episodes: kept there only where kept in
    every training regime."""
    out: dict[str, dict] = {}
    for phase in ("validate", "finetune"):
        trials = cfg.validation_trials
        learned = episode_rows(
            cfg, seed, estimator, "flexid", tuned, phase, cfg.train_regimes, trials, policy
        )
        base = episode_rows(
            cfg, seed, estimator, tuned.base or cfg.residual_base, tuned, phase, cfg.train_regimes, trials
        )
        for regime in cfg.train_regimes:
            diff = [
                a["render_rms_n"] - b["render_rms_n"]
                for a, b in zip(learned[regime], base[regime], strict=True)
            ]
            out.setdefault(regime, {})[f"{phase}_difference_n"] = float(np.mean(diff))
    for block in out.values():
        block["kept"] = bool(block["validate_difference_n"] < 0 and block["finetune_difference_n"] < 0)
    return out
