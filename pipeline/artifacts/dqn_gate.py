"""The gate of the finetune stage's DQN (models/dqn): the greedy policy with its safety gate in the graph,
run in its own environment on fixed seeds, in memory and in each exported format: the returns must match,
and the observations met there are the held-back inputs of the numerical check.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.artifacts import gate, modules
from pipeline.artifacts.gated import Gated, exported_formats, spread
from pipeline.errors import FlexidError, ParamsError
from pipeline.params import Params

DQN_KIND = "branching_dueling_double_dqn"  # config.json `kind` of the finetune stage's models/dqn


def gate_dqn(name: str, models_dir: Path, params: Params) -> Gated:
    """The finetune stage's DQN as a greedy policy with the safety gate in the graph (increments: next
    correction = clip(correction + level, ±gate)). The gate runs the policy in its environment
    (`FinetuneEnv`, controller flexid, one regime and task from export.dqn, randomised robots, the station's
    delay GRU from models/delay_rnn as finetune uses it) on the same seeds for the in-memory network and for
    each exported format: the returns must match. The observations met there (with the correction in force)
    are the held-back inputs of the numerical check."""
    import dataclasses

    import torch

    from pipeline.rl import train
    from pipeline.rl.estimator import load_delay_estimator

    cfg = params.export
    folder = models_dir / name
    if params.finetune is None:
        raise ParamsError("params: the finetune section says how the DQN's environment is built")
    exportable = modules.dqn_policy(folder, name)
    net, config = exportable.module.q_network, exportable.config
    a, gate_nm = config["architecture"], float(config["gate_nm"])
    every, period = int(config["decision_every_control_periods"]), exportable.assumptions["control_period_s"]
    ft = params.finetune
    if list(a["levels_nm"]) != list(ft.levels_nm) or gate_nm != ft.gate_nm or every != ft.action_every:
        raise FlexidError(
            f"{folder}/config.json: levels {a['levels_nm']}, gate {gate_nm} N·m, a decision every {every} "
            f"periods; params.yaml finetune says {ft.levels_nm}, {ft.gate_nm}, {ft.action_every}: the "
            "environment would not be the one the policy was trained in; re-run finetune"
        )
    program, proto, runners = exported_formats(exportable, cfg.opset)
    delay_model = models_dir / "delay_rnn"
    estimator = load_delay_estimator(delay_model)
    regime, task = cfg.dqn.regime, cfg.dqn.task

    def make_env():
        env = train.make_env(ft, estimator, ft.eval_duration_s, controller="flexid")
        env.config = dataclasses.replace(env.config, regime=regime, task=task)
        return env

    seen: list[np.ndarray] = []

    def in_memory(observation: np.ndarray) -> np.ndarray:  # as BranchingDQN.greedy
        seen.append(observation)
        with torch.no_grad():
            q = net(torch.from_numpy(np.asarray(observation, dtype=np.float64)[None]))
        return q[0].argmax(dim=-1).numpy()

    def exported(run):
        def act(observation: np.ndarray) -> np.ndarray:
            correction = (
                observation[None, -a["branches"] :] * gate_nm
            )  # the observation holds correction/gate
            return run(np.ascontiguousarray(observation[None]), np.ascontiguousarray(correction))[1][0]

        return act

    seeds = list(cfg.dqn.seeds)
    checks, returns = gate.return_agreement(
        make_env, {fmt: exported(run) for fmt, run in runners.items()}, in_memory, seeds, cfg.dqn.return_abs
    )
    observations = np.stack(seen)
    rows = observations[spread(len(observations), cfg.held_back_rows)]
    corrections = rows[:, -a["branches"] :] * gate_nm
    source = (
        f"observations of the in-memory policy in FinetuneEnv ({regime} delay, {task}, randomised robots), "
        f"env seeds {seeds}"
    )
    tolerance = {"q_values": cfg.dqn.q_values, "action_index": 0.0, "next_correction_nm": cfg.dqn.q_values}
    step_checks, reference = gate.agreement(exportable, runners, [rows, corrections], tolerance, source)
    checks += step_checks
    pick = spread(len(rows), cfg.example_rows)
    examples = {
        "input.observation": rows[pick],
        "input.correction_nm": corrections[pick],
        **{f"output.{s.name}": r[pick] for s, r in zip(exportable.outputs, reference, strict=True)},
    }
    results = {
        "environment": {
            "regime": regime,
            "task": task,
            "duration_s": ft.eval_duration_s,
            "controller": "flexid",
        },
        "returns": returns,
        "held_back_observations": len(rows),
        "delay_estimator": str(delay_model),
    }
    return Gated(exportable, program, proto, checks, results, source, examples, tolerance, period, folder)
