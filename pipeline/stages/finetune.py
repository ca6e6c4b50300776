"""Stage `finetune`: seed 000's teleoperation benchmark. Tune the classical controllers on training seeds,
train the residual's branching Q-network over the base controller (starting as no correction; offline
fitted-Q iteration on a fixed dataset by default, `pipeline.rl.fqi`), keep it per regime where
training-side and validation seeds show a lower E_f, then run every controller on seeded test trials with
robots never trained on, and the stability trials after a 10 → 300 ms delay jump. Writes models/dqn
(safetensors, config, learning curves), reports/metrics/finetune.json and two plots.

The algorithms live in pipeline/rl (tune, fqi, train, evaluate, summary, stats); this module orchestrates.
Workers (`--workers`): the test trials are independent and run as Ray tasks (`evaluate.evaluate_cases`);
finetune.json is byte-identical whatever their number. Tuning, training and validation run here, serially
(the online DQN's episodes act with the network the updates before them left)."""

from __future__ import annotations

import logging
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from pipeline import __version__
from pipeline.delay import rtt_traces
from pipeline.errors import ParamsError
from pipeline.fsutil import write_json
from pipeline.parallel import SERIAL, Workers
from pipeline.params import Params
from pipeline.report import plots
from pipeline.rl import evaluate, numerics, summary, table, train, tune
from pipeline.rl.env import CONTROLLERS, DEPLOYABLE
from pipeline.rl.estimator import EstimatorSpec
from pipeline.sim import teleop

log = logging.getLogger("flexid.finetune")


def outputs(params: Params, models_dir: Path, **_) -> dict[str, Path]:
    """models/dqn, the folder this stage replaces (the CLI locks it before any work)."""
    return {"--models": Path(models_dir) / "dqn"}


def run(
    params: Params,
    models_dir: Path,
    metrics_path: Path,
    plots_dir: Path,
    delay_model: Path,
    workers: Workers = SERIAL,
) -> dict:
    if params.finetune is None:
        raise ParamsError("params: the finetune section is missing")
    cfg, seed = params.finetune, params.seed
    numerics_in_force = numerics.pin()  # before the first torch operation (the delay estimator's load)
    estimator_spec = EstimatorSpec.read(delay_model)
    estimator = estimator_spec.build()
    started = time.perf_counter()

    gains, grid = tune.tune_force_loop(cfg, seed, estimator)
    log.info(
        "force loop: k_p %.2f, k_i %.1f /s on the tuning seeds", gains.proportional, gains.integral_per_s
    )
    tuned = evaluate.Tuned(force_gains=gains, base=cfg.residual_base)
    ports, passivity_grid = tune.tune_passivity(cfg, seed, estimator, tuned)
    log.info("passivity: %s controlled on the tuning seeds", ports)
    tuned = replace(tuned, passivity_ports=ports)
    trace_dir = params.teleop.trace_dir if params.teleop is not None else teleop.TeleopConfig.trace_dir
    # the trace regime's base is chosen on fit-delay's training traces (disjoint from the test's networks)
    validation_traces = params.fit_delay.train_traces if "trace" in cfg.regimes and params.fit_delay else []
    plan = (
        tune.trace_plan(
            cfg, seed, {n: rtt_traces.load(Path(trace_dir), n) for n in validation_traces}, trace_dir
        )
        if validation_traces
        else None
    )
    render = tune.validation_render(cfg, seed, estimator, tuned, DEPLOYABLE, plan)
    selection = tune.select_bases(render, cfg.residual_base, cfg.selection_margin_n, seed)
    bases = {r: selection[r]["base"] for r in selection}  # per regime (trace included), and pooled ('all')
    # the residual trains over the pooled choice of the synthetic regimes; the jump trials take it too
    tuned = replace(
        tuned,
        base=bases["all"],
        bases={r: bases.get(r, bases["all"]) for r in [*cfg.regimes, evaluate.JUMP]},
    )
    log.info("flexid's base per regime, chosen on validation seeds: %s", tuned.bases)

    # the DQN's choices (levels, horizon, exploration) on the validation seeds; the winner's section is the
    # one the rest of the stage uses (those fields act on flexid only)
    cfg, result, variants = tune.train_variants(cfg, seed, estimator, tuned, gains)
    log.info("residual variant chosen on validation: %s", next(v["name"] for v in variants if v["chosen"]))
    policy, threshold_grid = tune.choose_threshold(cfg, seed, estimator, tuned, result)
    log.info("conservative threshold %.3g on validation: %s", policy.threshold, threshold_grid)
    trained_s = time.perf_counter() - started
    kept = tune.keep_residual(cfg, seed, estimator, tuned, policy)
    everywhere = bool(kept) and all(block["kept"] for block in kept.values())
    keep = {r: kept[r]["kept"] if r in kept else everywhere for r in [*cfg.regimes, evaluate.JUMP]}
    tuned = replace(tuned, keep_residual=keep)
    in_force = {r: tuned.residual_for(r, cfg.residual_base) for r in keep}
    log.info("trained %d updates in %.0f s; residual in force: %s", result.agent.updates, trained_s, in_force)

    # the trace regime replays fit-delay's held-out test traces (never seen by the estimator's training)
    test_traces = params.fit_delay.test_traces if "trace" in cfg.regimes and params.fit_delay else []
    traces = {name: rtt_traces.load(Path(trace_dir), name) for name in test_traces}
    cases, trace_trials = evaluate.test_cases(cfg, seed, traces)
    figure_regime = "variable" if "variable" in cfg.regimes else cfg.regimes[0]
    figure_task = "contour" if "contour" in cfg.tasks else cfg.tasks[0]
    setup = evaluate.EvalSetup(
        cfg,
        seed,
        estimator_spec,
        policy,
        str(Path(trace_dir).resolve()),
        (figure_task, figure_regime, 0),
        tuned,
    )
    log.info("evaluating %d trials of %d controllers on %s", len(cases), len(CONTROLLERS), workers.describe())
    results = evaluate.evaluate_cases(setup, cases, workers)
    rows = {r: {c: [] for c in CONTROLLERS} for r in [*cfg.regimes, evaluate.JUMP]}
    figure: dict = {}
    for case, out in zip(cases, results, strict=True):
        for controller in CONTROLLERS:
            rows[case.regime][controller].append(out["rows"][controller])
        figure = out["figure"] or figure
    jump_rows = rows.pop(evaluate.JUMP)
    comparison = summary.compare(rows, jump_rows, tuned.bases, seed)
    metrics = {
        "controllers": list(CONTROLLERS),
        "definitions": summary.DEFINITIONS,
        "trials_per_cell": cfg.trials,
        "eval_duration_s": cfg.eval_duration_s,
        "trace_trials": trace_trials if "trace" in cfg.regimes else {},
        "operator": summary.operator_loop(cfg),
        "tuning": {
            "force_loop_grid": grid,
            "force_loop": {"proportional": gains.proportional, "integral_per_s": gains.integral_per_s},
            "passivity_grid": passivity_grid,
            "passivity_ports": ports,
            "base_selection": {
                "incumbent": cfg.residual_base,
                "margin_n": cfg.selection_margin_n,
                "rule": "a challenger replaces the incumbent where its paired validation mean difference is "
                f"below -{cfg.selection_margin_n} N and its bootstrap 95 % interval below zero; the lowest "
                "mean among such",
                "trace_validation_traces": list(validation_traces),
                "per_regime": selection,
            },
            "flexid_base": tuned.bases,
            "residual_trained_over": tuned.base,
            "residual_kept": kept,
            "residual_in_force": in_force,
        },
        **comparison,
        "training": {
            "episodes": {"pretrain": cfg.pretrain_episodes, "finetune": cfg.finetune_episodes},
            "updates": result.agent.updates,
            "replay_fill": result.curves[-1]["replay_fill"],
            "variants": variants,
            "advantage_threshold_grid": threshold_grid,
            "advantage_threshold": policy.threshold,
            "trainer": cfg.trainer,
            "validation_checks": tune.with_td_loss(result),
            "residual_curve": result.residual_curve,  # FQI: held-out Bellman residual per iteration
            "kept_checkpoint_episode": result.kept_episode,
            "converged": result.converged,
            "converged_rule": (
                f"the last {cfg.fqi_plateau_iterations} held-out Bellman residuals (RMS) within "
                f"{cfg.fqi_plateau_tolerance:.0%} of their lowest (each regression stopped on the held-out "
                "fit loss, the residual measured on the held-out part's other half)"
                if cfg.trainer == "fqi"
                else f"the last {cfg.converged_checks} validation E_f within {cfg.converged_tolerance:.0%} of "
                "their best, and the fixed held-out batch's TD loss at the last check at most at the first full one"
            ),
            "gate_clip_fraction": float(np.mean([r["gate_clip_fraction"] for r in result.curves])),
            "numerics": numerics_in_force,
        },
        "delay_estimator": str(delay_model),
        "seed_table": summary.SEED_TABLE,
        "seed_inconsistencies": summary.SEED_INCONSISTENCIES,
    }
    metrics["seed_shaped_table"] = summary.seed_shaped_table(metrics)
    metrics["findings"]["residual_note"] = summary.residual_note(metrics)
    train.write_model(
        models_dir / "dqn",
        result,
        cfg,
        seed,
        str(delay_model),
        tuned,
        f"flexid {__version__} finetune",
        numerics_in_force,
        policy.threshold,
    )
    plots.finetune_learning(plots_dir / "finetune_learning.png", result.curves)
    time_s = np.arange(1, round(cfg.eval_duration_s * teleop.CONTROL_HZ) + 1) / teleop.CONTROL_HZ
    title = f"rendered force error |f̂ − f| under {figure_regime} delay, {figure_task}, trial 0 (seed 000's Figure 1)"
    plots.force_error_traces(plots_dir / "finetune_force_error.png", time_s, figure, title)
    write_json(metrics_path, metrics)
    log.info("the table (python -m pipeline.rl.table %s):\n%s", metrics_path, table.markdown(metrics))
    log.info("finetune done in %.0f s (tuning and training %.0f s)", time.perf_counter() - started, trained_s)
    return metrics
