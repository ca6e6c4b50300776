"""Stage `finetune`: train seed 000's residual DQN (pre-train on the nominal iiwa, fine-tune on randomised
ones, the safety gate on) and measure it against no compensation, the Smith predictor, the delay-shifted
feedforward alone and the zero-delay floor, on seeded trials with robots it never trained on. Writes
models/dqn (safetensors, config, learning curves), reports/metrics/finetune.json and two plots.

Workers (`--workers`): the evaluation trials are independent and run as Ray tasks, one per case (regime,
task, k) of five controllers (`pipeline.rl.evaluate.evaluate_cases`), given the trained policy as its
weights and the delay estimator as its files' bytes; finetune.json is byte-identical whatever the number
of workers. The training is not parallelised, because none of its rollouts is independent: each episode
acts with the online network as the updates of the episodes before it left it, and one exploration
generator, one epsilon schedule and one replay buffer run through all of them. Even the first episodes,
before `learning_starts` transitions allow an update (2.5 of the default 32 episodes), draw from that
shared exploration stream: running them apart would change the policy, to save a few seconds."""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from pipeline import __version__
from pipeline.errors import ParamsError
from pipeline.fsutil import atomic_dir, write_json
from pipeline.parallel import SERIAL, Workers
from pipeline.params import Params
from pipeline.report import plots
from pipeline.rl import dqn, evaluate, table, train
from pipeline.rl.env import CONTROLLERS, OBS_DIM
from pipeline.rl.estimator import EstimatorSpec
from pipeline.sim import iiwa, rtt_traces, teleop

log = logging.getLogger("flexid.finetune")

# Seed 000's Section 6 as printed (its flexid rows per regime; the Smith baseline only under variable delay)
SEED_TABLE = {
    "flexid": {
        "constant": {"force_rms_n": 0.32, "joint_rms_rad": 0.005, "energy_nm2s": 1.24, "stability_s": 12},
        "variable": {"force_rms_n": 0.48, "joint_rms_rad": 0.008, "energy_nm2s": 1.39, "stability_s": 11},
        "burst": {"force_rms_n": 0.60, "joint_rms_rad": 0.011, "energy_nm2s": 1.58, "stability_s": 10},
    },
    "smith": {"variable": {"force_rms_n": 0.68, "joint_rms_rad": 0.015, "energy_nm2s": 1.70}},
}
SEED_INCONSISTENCIES = [
    "force error: the text claims 42 % less than the Smith predictor; its table gives (0.68 − 0.48) / 0.68 = 29 % "
    "(42 % is 0.20 / 0.48, the difference over the smaller number)",
    "trajectory error: the text claims 56 % better; the table gives (0.015 − 0.008) / 0.015 = 47 %",
    "energy: the text says it rose by 10 %; the table shows 1.39 against 1.70 N·m²·s, 18 % less",
    "'across all delay regimes': the Smith baseline is given only for the variable regime",
    "trials: six per condition in Section 5.2, five in the commentary",
    "stability: 'time until divergence' of 10-12 s while 'no divergence observed in any trial'",
]


def _summarise(
    rows: dict[str, dict[str, dict[str, list[dict]]]], regimes: list[str], tasks: list[str]
) -> tuple[dict, dict]:
    cells = {r: {t: evaluate.cell_summary(rows[r][t]) for t in tasks} for r in regimes}
    per_regime = {}
    for regime in regimes:
        pooled = {c: [trial for t in tasks for trial in rows[regime][t][c]] for c in CONTROLLERS}
        per_regime[regime] = evaluate.cell_summary(pooled)
    return cells, per_regime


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
    import torch

    torch.use_deterministic_algorithms(True)
    estimator_spec = EstimatorSpec.read(delay_model)
    estimator = estimator_spec.build()
    started = time.perf_counter()

    total = cfg.pretrain_episodes + cfg.finetune_episodes
    bar = tqdm(total=total, desc="finetune: train", unit="episode", leave=False)

    def progress(phase: str, row: dict) -> None:
        bar.update(1)
        bar.set_postfix(phase=phase, ret=f"{row['return']:.2f}")

    agent, curves = train.train(cfg, seed, estimator, progress)
    bar.close()
    trained_s = time.perf_counter() - started
    log.info("trained %d episodes, %d updates in %.0f s", total, agent.updates, trained_s)

    trace_dir = params.teleop.trace_dir if params.teleop is not None else teleop.TeleopConfig.trace_dir
    # the trace regime replays fit-delay's held-out test traces (never seen by the estimator's training)
    test_traces = params.fit_delay.test_traces if "trace" in cfg.regimes and params.fit_delay else []
    traces = {name: rtt_traces.load(Path(trace_dir), name) for name in test_traces}
    figure_task = "contour" if "contour" in cfg.tasks else cfg.tasks[0]
    figure_regime = "variable" if "variable" in cfg.regimes else cfg.regimes[0]
    cases = []
    trial_traces: dict = {r: {t: [] for t in cfg.tasks} for r in cfg.regimes}
    for ri, regime in enumerate(cfg.regimes):
        for ti, task in enumerate(cfg.tasks):
            for k in range(cfg.trials):
                name, start_s = None, 0.0
                if regime == "trace":
                    # as teleop-sim: the trials take the traces in turn, each from a seeded point of the trace
                    name = test_traces[(ti * cfg.trials + k) % len(test_traces)]
                    pick = np.random.default_rng([seed, train.STREAM, evaluate.EVAL_PHASE, 1000 + ri, ti, k])
                    room = (
                        traces[name].send_s[-1] - cfg.eval_duration_s - float(traces[name].rtt_s.max()) - 2.0
                    )
                    start_s = float(pick.uniform(0, max(room, 0.0)))
                    trial_traces[regime][task].append({"trace": name, "start_s": start_s})
                cases.append(evaluate.EvalCase(ri, regime, ti, task, k, name, start_s))
    # each case a task of its own, given the policy's weights and the estimator's files as data
    setup = evaluate.EvalSetup(
        cfg,
        seed,
        estimator_spec,
        dqn.PolicySpec.of(agent.online),
        str(Path(trace_dir).resolve()),
        (figure_task, figure_regime, 0),
    )
    log.info("evaluating %d trials of %d controllers on %s", len(cases), len(CONTROLLERS), workers.describe())
    results = evaluate.evaluate_cases(setup, cases, workers)
    rows: dict = {r: {t: {c: [] for c in CONTROLLERS} for t in cfg.tasks} for r in cfg.regimes}
    figure: dict[str, np.ndarray] = {}
    for case, result in zip(cases, results, strict=True):
        for controller in CONTROLLERS:
            rows[case.regime][case.task][controller].append(result["rows"][controller])
        if result["figure"] is not None:
            figure = result["figure"]
        log.debug(
            "%s/%s trial %d: %s",
            case.regime,
            case.task,
            case.k,
            {c: result["rows"][c]["force_rms_n"] for c in CONTROLLERS},
        )
    cells, per_regime = _summarise(rows, cfg.regimes, cfg.tasks)
    verdict = {}
    for regime in cfg.regimes:
        verdict[regime] = {}
        for key, metric in (
            ("flexid_vs_smith", "force_rms_n"),
            ("flexid_vs_smith_contact", "force_rms_contact_n"),
        ):
            test = per_regime[regime][key]
            verdict[regime][metric] = {
                "flexid": per_regime[regime]["controllers"]["flexid"][metric]["mean"],
                "smith": per_regime[regime]["controllers"]["smith"][metric]["mean"],
                "relative_change": test["relative_change"],
                "p_value": test["p_value"],
                "flexid_beats_smith": bool(
                    test["difference"]["ci95"] is not None and test["difference"]["ci95"][1] < 0
                ),
            }
        test = per_regime[regime]["flexid_vs_smith"]
        log.info(
            "%s: E_f no-comp %.3f, smith %.3f, shifted-ff %.3f, flexid %.3f, floor %.3f N; flexid vs smith %+.1f %% (p=%s)",
            regime,
            *(per_regime[regime]["controllers"][c]["force_rms_n"]["mean"] for c in CONTROLLERS),
            100 * (test["relative_change"] or 0.0),
            None if test["p_value"] is None else f"{test['p_value']:.3g}",
        )
    gate_clips = sum(row["gate_clips"] for row in curves)
    metrics = {
        "controllers": list(CONTROLLERS),
        "definitions": {
            "force_rms_n": "RMS over the episode of |contact force − desired force| at the robot (N)",
            "force_rms_contact_n": "the same from 1 s on: the contact made, tracking under delay (N)",
            "render_rms_n": "RMS of |force the operator feels − contact force now| (the seed's E_f, N)",
            "joint_rms_rad": "RMS of |q − nominal planned q| (rad)",
            "energy_nm2s": "∫|τ|² dt of the applied joint torques (N·m²·s)",
            "time_to_event_s": "time to divergence or torque saturation; the episode's length when neither",
            "gap_closed": "(no_comp − controller) / (no_comp − floor), cell means",
            "flexid_vs_smith": "paired t-test on force_rms_n over the same seeds: flexid − smith",
            "flexid_vs_smith_contact": "the same on force_rms_contact_n",
        },
        "trials_per_cell": cfg.trials,
        "trace_trials": {r: v for r, v in trial_traces.items() if r == "trace"},
        "trace_regime": "fit_delay.test_traces replayed (both ways half the measured round trip); "
        "evaluation only, the policy trains on the synthetic regimes",
        "eval_duration_s": cfg.eval_duration_s,
        "per_regime": per_regime,
        "cells": cells,
        "flexid_vs_smith": verdict,
        "training": {
            "episodes": {"pretrain": cfg.pretrain_episodes, "finetune": cfg.finetune_episodes},
            "updates": agent.updates,
            "final_return": {
                p: [r["return"] for r in curves if r["phase"] == p][-1] for p in ("pretrain", "finetune")
            },
            "gate_clips": gate_clips,
            "gate_clip_fraction": float(np.mean([r["gate_clip_fraction"] for r in curves])),
        },
        "delay_estimator": str(delay_model),
        "seed_table": SEED_TABLE,
        "seed_inconsistencies": SEED_INCONSISTENCIES,
    }
    from safetensors.torch import save_file

    config = {
        "kind": "branching_dueling_double_dqn",
        "created_by": f"flexid {__version__} finetune",
        "reference": "Tavakoli, Pardo & Kormushev, Action Branching Architectures for Deep RL, AAAI 2018",
        "architecture": {
            "obs_dim": OBS_DIM,
            "observation": "q, q̇, 10·(target − q), 0.1·(force − desired), 10·delay estimate (s), correction/gate",
            "branches": iiwa.N_JOINTS,
            "levels_nm": cfg.levels_nm,
            "hidden": cfg.hidden,
            "dtype": "float64",
        },
        "action": "per joint, an increment of the torque correction; correction = clip(previous + increment, ±gate)",
        "gate_nm": cfg.gate_nm,
        "decision_every_control_periods": cfg.action_every,
        "control_hz": teleop.CONTROL_HZ,
        "delay_estimator": str(delay_model),
        "params": cfg.model_dump(),
        "seed": seed,
    }
    with atomic_dir(models_dir / "dqn") as tmp:
        state = {k: v.contiguous() for k, v in agent.online.state_dict().items()}
        save_file(state, str(tmp / "model.safetensors"))
        (tmp / "config.json").write_text(json.dumps(config, indent=2, ensure_ascii=False) + "\n")
        (tmp / "curves.json").write_text(json.dumps(curves, indent=2) + "\n")
    plots.finetune_learning(plots_dir / "finetune_learning.png", curves)
    time_s = np.arange(1, round(cfg.eval_duration_s * teleop.CONTROL_HZ) + 1) / teleop.CONTROL_HZ
    plots.force_error_traces(
        plots_dir / "finetune_force_error.png",
        time_s,
        figure,
        f"force error under {figure_regime} delay, {figure_task}, trial 0 (seed 000's Figure 1)",
    )
    write_json(metrics_path, metrics)
    log.info("the table (python -m pipeline.rl.table %s):\n%s", metrics_path, table.markdown(metrics))
    log.info("finetune done in %.0f s (training %.0f s)", time.perf_counter() - started, trained_s)
    return metrics
