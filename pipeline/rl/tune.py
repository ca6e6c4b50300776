"""The choices made before the test trials, each on seeds the evaluation never uses.

- The force loop's gains (`tune_force_loop`): every (k_p, k_i) pair of `finetune.force_loop` on the tuning
  seeds (phase 3: `tune_trials` per task and training regime), the lowest mean E_f wins (ties: the first,
  i.e. the gentlest, in the grid's order). The Smith predictors have nothing to tune: the model is the
  nominal robot, and the alignment is the estimate, the truth or the echo by construction.
- The passivity scheme's ends (`tune_passivity`): each of `finetune.passivity_ports` on the same tuning
  seeds, the lowest mean E_f wins (TDPA has no gain: its controllers remove exactly the observed excess).
- flexid's base per regime (`select_bases`): every deployable controller on the validation seeds (phase 4,
  `validation_trials` per task and training regime, and per task in the trace regime on fit-delay's
  training traces, `trace_plan`: never the test's networks), paired trial by trial against the incumbent
  (`finetune.residual_base`, the seed's Smith predictor). A challenger replaces it only where its paired
  mean difference is below −`selection_margin_n` and its bootstrap 95 % interval lies below zero; among
  several, the lowest mean. The margin keeps a base that the validation seeds cannot tell apart from the
  incumbent from being picked on noise (issue 24: one validation trial per cell picked a controller that
  lost on test).
- The DQN's exploration, levels and horizon (`train_variants`): each of `finetune.residual_variants`
  trained with the same budget and seed (`finetune.trainer`: offline fitted-Q iteration, `pipeline.rl.fqi`,
  on one dataset per set of levels; or the online DQN), its checkpoint the best of its validation checks (the first check
  is the zero correction); the variant with the lowest such check wins, ties to the first listed (so a
  variant that never beats the zero correction cannot displace the section's own choices).
- The policy flexid runs (`choose_threshold`): the best checkpoint, or the last weights under the
  conservative rule (a branch corrects only where Q promises more than a threshold over the zero
  increment), each of `finetune.advantage_thresholds`; on every validation seed, the lowest E_f wins,
  ties to the checkpoint, then to the larger threshold.
- Whether the residual is kept in a regime (`keep_residual`): flexid's greedy policy against its base on the
  validation seeds and on seeds of the training stream (phase 1, the fine-tuning phase's branch; the same
  trials for both controllers); kept where both mean differences are below zero.
"""

from __future__ import annotations

import dataclasses
import itertools
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from pipeline.params import FinetuneParams
from pipeline.rl import evaluate, fqi, stats, train
from pipeline.rl.dqn import PolicySpec
from pipeline.rl.env import ForceGains
from pipeline.rl.estimator import OnlineEstimator
from pipeline.sim import teleop

Policy = Callable[[np.ndarray], np.ndarray]
log = logging.getLogger("flexid.finetune")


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
    traces: TracePlan | None = None,
) -> dict[str, list[dict]]:
    """Per regime, the metrics of `controller` on phase `phase`'s seeds (tasks × trials), in seed order.
    The trace regime needs `traces` (`trace_plan`): which real trace each (task, trial) replays and from where."""
    greedy = policy.build() if policy is not None else None
    out: dict[str, list[dict]] = {}
    for ri, regime in enumerate(regimes):
        trace_dir = traces.trace_dir if traces is not None else teleop.TeleopConfig.trace_dir
        if regime == "trace" and traces is None:
            raise ValueError("the trace regime's validation needs a trace plan (tune.trace_plan)")
        env = evaluate.controller_env(
            cfg, estimator, controller, tuned, cfg.eval_duration_s, regime, trace_dir, record=True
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
                name, start_s = traces.starts[(ti, k)] if regime == "trace" else (None, 0.0)
                rows.append(evaluate.run_trial(env, act, rng, task, regime, name, start_s)[0])
        out[regime] = rows
    return out


@dataclass(frozen=True)
class TracePlan:
    """The trace regime's validation trials: per (task index, trial), the real trace replayed and its start (s)."""

    trace_dir: str
    starts: dict[tuple[int, int], tuple[str, float]]


def trace_plan(cfg: FinetuneParams, seed: int, traces: dict, trace_dir: str) -> TracePlan:
    """The validation trials of the trace regime, drawn as `evaluate.test_cases` draws the test's but on the
    validation phase's seeds and over `traces`: fit-delay's training traces, disjoint from its test traces
    (the networks the test replays are never seen by a choice). The delay estimator was fitted on these
    traces, so the estimate-based incumbent (smith) is at an advantage here: a challenger that wins anyway
    wins despite it."""
    names = list(traces)
    starts = {}
    for ti in range(len(cfg.tasks)):
        for k in range(cfg.validation_trials):
            name = names[(ti * cfg.validation_trials + k) % len(names)]
            pick = np.random.default_rng([seed, train.STREAM, train.PHASES["validate"], 1000, ti, k])
            room = traces[name].send_s[-1] - cfg.eval_duration_s - float(traces[name].rtt_s.max()) - 2.0
            starts[(ti, k)] = (name, float(pick.uniform(0, max(room, 0.0))))
    return TracePlan(str(trace_dir), starts)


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


def tune_passivity(
    cfg: FinetuneParams, seed: int, estimator: OnlineEstimator, tuned: evaluate.Tuned
) -> tuple[str, list[dict]]:
    grid = []
    for ports in cfg.passivity_ports:
        rows = episode_rows(
            cfg,
            seed,
            estimator,
            "passivity",
            replace(tuned, passivity_ports=ports),
            "tune",
            cfg.train_regimes,
            cfg.tune_trials,
        )
        grid.append({"ports": ports, "render_rms_n": mean_render(rows)})
    best = min(range(len(grid)), key=lambda i: grid[i]["render_rms_n"])
    return grid[best]["ports"], grid


def validation_render(
    cfg: FinetuneParams,
    seed: int,
    estimator: OnlineEstimator,
    tuned: evaluate.Tuned,
    controllers: tuple[str, ...],
    traces: TracePlan | None = None,
) -> dict[str, dict[str, list[float]]]:
    """Per controller and training regime, and pooled over those ('all'), the validation trials' E_f in seed
    order; with `traces`, the trace regime's too (not pooled: the residual trains on the synthetic regimes)."""
    regimes = [*cfg.train_regimes, *(["trace"] if traces is not None else [])]
    out: dict[str, dict[str, list[float]]] = {}
    for name in controllers:
        rows = episode_rows(
            cfg, seed, estimator, name, tuned, "validate", regimes, cfg.validation_trials, traces=traces
        )
        out[name] = {r: [t["render_rms_n"] for t in rows[r]] for r in rows}
        out[name]["all"] = [x for r in cfg.train_regimes for x in out[name][r]]
    return out


def select_bases(
    render: dict[str, dict[str, list[float]]], incumbent: str, margin_n: float, seed: int
) -> dict[str, dict]:
    """Per regime (and 'all'): the validation table (every controller's mean E_f and its paired difference
    against the incumbent) and the base the rule picks (see the module's docstring)."""
    out: dict[str, dict] = {}
    for regime in render[incumbent]:
        reference = np.asarray(render[incumbent][regime])
        table, winners = {}, []
        for name, per_regime in render.items():
            values = np.asarray(per_regime[regime])
            entry = {"mean_render_rms_n": float(values.mean())}
            if name != incumbent:
                test = stats.paired(values, reference, seed)
                entry.update(
                    {
                        "difference_n": test["mean_difference"],
                        "ci95_bootstrap": test["ci95_bootstrap"],
                        "p_sign_flip": test["p_sign_flip"],
                    }
                )
                ci = test["ci95_bootstrap"]
                if test["mean_difference"] < -margin_n and ci is not None and ci[1] < 0:
                    winners.append(name)
            table[name] = entry
        chosen = min(winners, key=lambda n: table[n]["mean_render_rms_n"]) if winners else incumbent
        lowest = min(table, key=lambda n: table[n]["mean_render_rms_n"])
        out[regime] = {
            "base": chosen,
            "lowest_mean": lowest,
            "trials": len(reference),
            "controllers": table,
        }
    return out


def train_variants(
    cfg: FinetuneParams,
    seed: int,
    estimator: OnlineEstimator,
    tuned: evaluate.Tuned,
    force_gains: ForceGains,
) -> tuple[FinetuneParams, train.TrainResult, list[dict]]:
    """Train every residual variant over `tuned.base`; returns the winner's section, its training result
    and one row per variant (its choices, its validation checks with the TD loss between them)."""
    rows, best = [], None
    datasets: dict[tuple[float, ...], fqi.Dataset] = {}  # FQI: variants with the same levels share one
    for variant in cfg.residual_variants:
        chosen = cfg.with_variant(variant)
        validate = validation_score(chosen, seed, estimator, tuned)
        started = time.perf_counter()
        if chosen.trainer == "fqi":
            levels = tuple(chosen.levels_nm)
            if levels not in datasets:
                datasets[levels] = fqi.collect(chosen, seed, estimator, tuned.base, force_gains)
            result = fqi.train_fqi(
                chosen, seed, estimator, validate, tuned.base, force_gains, datasets[levels]
            )
        else:
            result = train.train(chosen, seed, estimator, None, validate, tuned.base, force_gains)
        score = min((c["render_rms_n"] for c in result.checks), default=float("inf"))
        log.info(
            "residual variant %s: best check E_f %.4f N (episode %d), %d updates in %.0f s",
            variant.name,
            score,
            result.kept_episode,
            result.agent.updates,
            time.perf_counter() - started,
        )
        rows.append(
            {
                "name": variant.name,
                "overrides": variant.overrides(),
                "best_check_render_rms_n": score,
                "kept_checkpoint_episode": result.kept_episode,
                "converged": result.converged,
                "updates": result.agent.updates,
                "replay_fill": result.curves[-1]["replay_fill"] if result.curves else 0.0,
                "checks": with_td_loss(result),
                **({"residual_curve": result.residual_curve} if result.residual_curve is not None else {}),
            }
        )
        if best is None or score < best[0]:
            best = (score, chosen, result, len(rows) - 1)
    assert best is not None  # residual_variants has at least one entry (params)
    for i, row in enumerate(rows):
        row["chosen"] = i == best[3]
    return best[1], best[2], rows


def with_td_loss(result: train.TrainResult) -> list[dict]:
    """The validation checks, each with the mean TD loss of the training episodes since the previous one
    (the two curves that say whether training converged)."""
    out, start = [], 0
    for check in result.checks:
        window = [r["td_loss"] for r in result.curves[start : check["episode"]] if r["td_loss"] is not None]
        out.append({**check, "td_loss": float(np.mean(window)) if window else None})
        start = check["episode"]
    return out


def choose_threshold(
    cfg: FinetuneParams,
    seed: int,
    estimator: OnlineEstimator,
    tuned: evaluate.Tuned,
    result: train.TrainResult,
) -> tuple[PolicySpec, list[dict]]:
    """The policy flexid runs: the best validation checkpoint as it is, or the last weights under the
    conservative rule (`dqn.greedy_action`) with one of `finetune.advantage_thresholds`, whichever has the
    lowest pooled E_f on every validation seed (ties: the checkpoint, then the larger threshold)."""
    zero = cfg.levels_nm.index(0.0)
    score = validation_score(
        cfg.model_copy(update={"check_trials": cfg.validation_trials}), seed, estimator, tuned
    )
    candidates = [("checkpoint", 0.0, result.policy)]
    if result.final is not None:
        candidates += [
            ("last", t, dataclasses.replace(result.final, zero_action=zero, threshold=t))
            for t in sorted(cfg.advantage_thresholds, reverse=True)
        ]
    grid = [
        {"weights": name, "threshold": t, "render_rms_n": score(policy)} for name, t, policy in candidates
    ]
    best = min(range(len(grid)), key=lambda i: grid[i]["render_rms_n"])  # ties: the first listed
    return candidates[best][2], grid


def validation_score(
    cfg: FinetuneParams, seed: int, estimator: OnlineEstimator, tuned: evaluate.Tuned
) -> Callable[[PolicySpec], float]:
    """validate(policy) → flexid's pooled validation E_f with that policy over the base it trains over, in
    every training regime (the training's checks, on the first `check_trials` validation seeds per cell)."""
    over_trained_base = replace(tuned, bases={}, keep_residual={})

    def validate(policy: PolicySpec) -> float:
        rows = episode_rows(
            cfg,
            seed,
            estimator,
            "flexid",
            over_trained_base,
            "validate",
            cfg.train_regimes,
            cfg.check_trials,
            policy,
        )
        return mean_render(rows)

    return validate


def keep_residual(
    cfg: FinetuneParams, seed: int, estimator: OnlineEstimator, tuned: evaluate.Tuned, policy: PolicySpec
) -> dict[str, dict]:
    """Per training regime whose base is the one the residual trained over: flexid − base E_f on the
    validation seeds and on training-stream seeds, with the validation difference's bootstrap interval;
    kept where both means are below zero. The trace and jump regimes have no training episodes: kept there
    only where kept in every training regime."""
    trained_over = tuned.base or cfg.residual_base
    regimes = [r for r in cfg.train_regimes if tuned.base_for(r, cfg.residual_base) == trained_over]
    out: dict[str, dict] = {}
    if not regimes:
        return out
    everywhere = replace(tuned, keep_residual={})
    for phase in ("validate", "finetune"):
        trials = cfg.validation_trials
        learned = episode_rows(cfg, seed, estimator, "flexid", everywhere, phase, regimes, trials, policy)
        base = episode_rows(cfg, seed, estimator, trained_over, tuned, phase, regimes, trials)
        for regime in regimes:
            diff = [
                a["render_rms_n"] - b["render_rms_n"]
                for a, b in zip(learned[regime], base[regime], strict=True)
            ]
            out.setdefault(regime, {})[f"{phase}_difference_n"] = float(np.mean(diff))
            if phase == "validate":
                out[regime]["validate_ci95_bootstrap"] = stats.bootstrap_mean_ci(np.array(diff), seed)
    for block in out.values():
        block["kept"] = bool(block["validate_difference_n"] < 0 and block["finetune_difference_n"] < 0)
    return out
