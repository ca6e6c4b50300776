"""Training: pre-train on the nominal iiwa, then fine-tune on randomised ones (the seed's
simulation-to-hardware step), the gate always on, every random choice from the params' seed.

The policy is a residual over a base controller and starts as no correction at all (`BranchingDQN` with
`zero_action`: the greedy action is the zero increment in every state until an update says otherwise), so
training's first checkpoint is the base controller itself. The reward (`finetune.reward: improvement`) is
flexid's minus its base's on the same seed at the same decision (the base's episode is run first on a copy
of the episode's generator): the zero correction earns exactly 0 (flexid at zero is its base bit for bit), so
the network, whose value head starts at zero too, starts at the right Q for the policy it starts as, and
learns only what a correction changes (the task's own error, common to both, is gone from the targets).
Transitions enter the replay as n-step returns (`finetune.n_step`); every `holdout_every`-th goes instead to
a fixed held-out batch (`holdout_size`) whose TD loss at each check is the fit's learning curve. Every `validate_every` episodes the greedy
policy is scored on validation seeds (E_f, `validate`); the checkpoint kept is the best of these, so the
policy kept is never worse on validation than the base it started as, and the validation curve is the
evidence of convergence: converged where its last checks are within `converged_tolerance` of each other and
the held-out batch's TD loss at the last check is at most its value at the first check that saw it full.

Torch runs one thread per process with its CPU kernels pinned (`pipeline.rl.numerics`): the same weights
on every x86-64 machine, and 124 updates/s instead of 3 with two threads (issue 24).

Sequential by nature, so not on Ray (see pipeline/stages/finetune.py): every rollout acts with the network
the previous updates left, and draws from the one exploration generator and epsilon schedule of the run."""

from __future__ import annotations

import json
import logging
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.fsutil import atomic_dir
from pipeline.params import FinetuneParams
from pipeline.rl import numerics
from pipeline.rl.dqn import BranchingDQN, EpsilonSchedule, NStepAccumulator, PolicySpec, ReplayBuffer
from pipeline.rl.env import NO_FORCE_GAINS, OBS_DIM, FinetuneEnv, ForceGains
from pipeline.rl.estimator import OnlineEstimator
from pipeline.sim import iiwa, teleop

log = logging.getLogger("flexid.finetune")
STREAM = 14  # this stage's branch of the seed sequence (issue 14): [seed, 14, phase, ...]
# evaluation trials use phase 2 (robots never trained on); tuning 3 and validation 4
PHASES = {"pretrain": 0, "finetune": 1, "tune": 3, "validate": 4}


def episode_case(cfg: FinetuneParams, index: int) -> tuple[str, str]:
    """Episode `index` of a phase cycles through the tasks, then the synthetic regimes (the real traces are
    held out for the evaluation, as fit-delay holds out its test traces)."""
    regimes = cfg.train_regimes
    task = cfg.tasks[index % len(cfg.tasks)]
    regime = regimes[(index // len(cfg.tasks)) % len(regimes)]
    return task, regime


def teleop_config(cfg: FinetuneParams, duration_s: float, trace_dir: str) -> teleop.TeleopConfig:
    return teleop.TeleopConfig(
        task=cfg.tasks[0],
        regime=cfg.train_regimes[0],
        duration_s=duration_s,
        loss=cfg.loss,
        randomise=cfg.randomise,
        trace_dir=trace_dir,
        operator=teleop.OperatorSettings(cfg.operator.bandwidth_hz, cfg.operator.phase_margin_deg),
    )


def make_env(
    cfg: FinetuneParams,
    estimator: OnlineEstimator,
    duration_s: float,
    trace_dir: str = teleop.TeleopConfig.trace_dir,
    **kwargs,
) -> FinetuneEnv:
    """The environment under the benchmark operator; kwargs go to `FinetuneEnv` (controller, base,
    force_gains, ...), flexid's base defaulting to `finetune.residual_base`."""
    kwargs.setdefault("base", cfg.residual_base)
    return FinetuneEnv(
        teleop_config(cfg, duration_s, trace_dir),
        estimator,
        action_every=cfg.action_every,
        levels_nm=cfg.levels_nm,
        gate_nm=cfg.gate_nm,
        reward_scale=cfg.reward_scale,
        **kwargs,
    )


@dataclass
class TrainResult:
    agent: BranchingDQN
    curves: list[dict]  # one row per training episode
    checks: list[dict]  # one row per validation check: episode, E_f
    kept_episode: int  # the episode count (FQI: the iteration) of the checkpoint kept (0: zero correction)
    converged: bool
    final: PolicySpec | None = None  # the last weights (before the best checkpoint was restored)
    residual_curve: list[dict] | None = (
        None  # FQI: per iteration, the held-out Bellman residual (pipeline.rl.fqi)
    )

    @property
    def policy(self) -> PolicySpec:
        return PolicySpec.of(self.agent.online)


def train(
    cfg: FinetuneParams,
    seed: int,
    estimator: OnlineEstimator,
    progress: Callable[[str, dict], None] | None = None,
    validate: Callable[[PolicySpec], float] | None = None,
    base: str | None = None,
    force_gains: ForceGains = NO_FORCE_GAINS,
) -> TrainResult:
    """Train the residual over `base` (default `finetune.residual_base`). validate(policy) → validation
    E_f (N); None (or `finetune.validate_every` 0) skips the checks and keeps the last weights."""
    numerics.pin()
    agent = BranchingDQN(
        OBS_DIM,
        iiwa.N_JOINTS,
        len(cfg.levels_nm),
        tuple(cfg.hidden),
        cfg.lr,
        cfg.gamma,
        cfg.target_every,
        seed,
        zero_action=cfg.levels_nm.index(0.0),
    )
    buffer = ReplayBuffer(cfg.replay, OBS_DIM, iiwa.N_JOINTS, np.random.default_rng([seed, STREAM, 3]))
    # the fixed held-out batch: every `holdout_every`-th transition until `holdout_size` are held, never
    # trained on; its TD loss at each check is the learning curve that says whether the fit converges
    held_out = ReplayBuffer(max(cfg.holdout_size, 1), OBS_DIM, iiwa.N_JOINTS, np.random.default_rng(0))
    explore = np.random.default_rng([seed, STREAM, 4])
    base = base or cfg.residual_base
    env = make_env(cfg, estimator, cfg.train_duration_s, base=base, force_gains=force_gains)
    base_env = (
        make_env(cfg, estimator, cfg.train_duration_s, controller=base, base=base, force_gains=force_gains)
        if cfg.reward == "improvement"
        else None
    )
    decisions = int(np.ceil(cfg.train_duration_s * teleop.CONTROL_HZ / cfg.action_every))
    curves: list[dict] = []
    checks: list[dict] = []
    best: tuple[float, int, dict] | None = None
    if cfg.validate_every == 0:
        validate = None  # no checks: the last weights are kept (the smoke run's small CI budget)

    def check(episodes_done: int) -> None:
        nonlocal best
        if validate is None:
            return
        score = float(validate(PolicySpec.of(agent.online)))
        held = agent.td_loss(held_out.take(np.arange(held_out.size))) if held_out.size else None
        checks.append(
            {
                "episode": episodes_done,
                "render_rms_n": score,
                "updates": agent.updates,
                "held_out_td_loss": held,
                "held_out_transitions": held_out.size,
            }
        )
        log.info("validation after %d episodes: E_f %.4f N", episodes_done, score)
        if best is None or score < best[0]:
            best = (score, episodes_done, {k: v.clone() for k, v in agent.online.state_dict().items()})

    check(0)
    done_episodes = seen = 0
    for phase, episodes, randomise, (eps_start, eps_end) in (
        ("pretrain", cfg.pretrain_episodes, 0.0, cfg.epsilon_pretrain),
        ("finetune", cfg.finetune_episodes, cfg.randomise, cfg.epsilon_finetune),
    ):
        schedule = EpsilonSchedule(eps_start, eps_end, int(cfg.epsilon_decay_fraction * episodes * decisions))
        step = 0
        for index in range(episodes):
            task, regime = episode_case(cfg, index)
            options = {"task": task, "regime": regime, "randomise": randomise}
            reference = (
                base_rewards(base_env, {**options, "rng": episode_rng(seed, phase, index)})
                if base_env is not None
                else None
            )
            obs, _ = env.reset(options={**options, "rng": episode_rng(seed, phase, index)})
            total, losses, done, render, returns = 0.0, [], False, [], NStepAccumulator(cfg.n_step, cfg.gamma)
            decision = 0
            while not done:
                epsilon = schedule(step)
                action = agent.act(obs, epsilon, explore)
                next_obs, reward, terminated, truncated, info = env.step(action)
                if reference is not None:
                    # the improvement over the base on the same seed at the same decision: the zero
                    # correction earns 0 (bit for bit: flexid at zero is its base), so Q learns differences
                    reward -= reference[min(decision, len(reference) - 1)]
                decision += 1
                for item in returns.add(obs, action, reward, next_obs, terminated, truncated):
                    if held_out.size < cfg.holdout_size and seen % cfg.holdout_every == 0:
                        held_out.add(*item[:5], discount=item[5])
                    else:
                        buffer.add(*item[:5], discount=item[5])
                    seen += 1
                render.append(info["render_error_n"])
                if buffer.size >= cfg.learning_starts and step % cfg.train_every == 0:
                    losses.append(agent.update(buffer.sample(cfg.batch)))
                obs, total, step = next_obs, total + reward, step + 1
                done = terminated or truncated
            done_episodes += 1
            row = {
                "phase": phase,
                "episode": index,
                "task": task,
                "regime": regime,
                "return": total,
                "td_loss": float(np.mean(losses)) if losses else None,
                "epsilon": epsilon,
                "gate_clips": info["gate_clips"],
                "gate_clip_fraction": info["gate_clips"] / max(1, env.gate.steps * iiwa.N_JOINTS),
                "diverged": bool(terminated),
                "updates": agent.updates,
                "replay_fill": buffer.size / buffer.capacity,
            }
            curves.append(row)
            if progress is not None:
                progress(phase, row)
            if cfg.validate_every and done_episodes % cfg.validate_every == 0:
                check(done_episodes)
    if validate is not None and (not checks or checks[-1]["episode"] != done_episodes):
        check(done_episodes)
    kept, converged = done_episodes, False
    final = PolicySpec.of(agent.online)
    if best is not None:
        agent.online.load_state_dict(best[2])
        kept = best[1]
        checked = [c["render_rms_n"] for c in checks]
        converged = plateau(checked, cfg.converged_checks, cfg.converged_tolerance) and held_out_falling(
            checks, cfg.holdout_size
        )
    return TrainResult(agent, curves, checks, kept, converged, final)


def plateau(values: list[float], window: int, tolerance: float) -> bool:
    """The last `window` values within `tolerance` (relative) of their lowest (the convergence rule of both
    trainers: the DQN's validation checks, fitted-Q's held-out Bellman residuals)."""
    tail = values[-window:]
    return len(tail) == window and max(tail) - min(tail) <= tolerance * max(min(tail), 1e-12)


def held_out_falling(checks: list[dict], holdout_size: int) -> bool:
    """The fixed held-out batch's TD loss at the last check at most its value at the first check that saw the
    batch full (True without a held-out batch: nothing to say)."""
    if holdout_size == 0:
        return True
    full = [c["held_out_td_loss"] for c in checks if c["held_out_transitions"] == holdout_size]
    return len(full) >= 2 and full[-1] <= full[0]


def episode_rng(seed: int, phase: str, index: int) -> np.random.Generator:
    """Training episode `index` of `phase`'s generator: the same world for flexid and its base's reference."""
    return np.random.default_rng([seed, STREAM, PHASES[phase], index])


def base_rewards(env: FinetuneEnv, options: dict) -> list[float]:
    """The base controller's reward per decision on one episode (the reference of the improvement reward)."""
    env.reset(options=options)
    out, done = [], False
    hold = np.full(iiwa.N_JOINTS, env.zero_action)
    while not done:
        _, reward, terminated, truncated, _ = env.step(hold)
        out.append(reward)
        done = terminated or truncated
    return out


def write_model(
    folder: Path,
    result: TrainResult,
    cfg: FinetuneParams,
    seed: int,
    delay_model: str,
    tuned,
    created_by: str,
    numerics_in_force: dict[str, str] | None = None,
    advantage_threshold: float = 0.0,
) -> None:
    """models/dqn: the kept weights (safetensors), config.json (what export and the card read: architecture,
    gate, decision period, the base it corrects and the force loop's gains), the learning curves and the
    validation checks."""
    from safetensors.torch import save_file

    config = {
        "kind": "branching_dueling_double_dqn",
        "created_by": created_by,
        "reference": "Tavakoli, Pardo & Kormushev, Action Branching Architectures for Deep RL, AAAI 2018",
        "architecture": {
            "obs_dim": OBS_DIM,
            "observation": "q, q̇, 10·(target − q), 0.1·(force − desired), 10·delay estimate (s), "
            "correction/gate, 10·echo age (s), 10·delay bound (s), 0.1·n·(f̂ at the held command − f)",
            "branches": iiwa.N_JOINTS,
            "levels_nm": cfg.levels_nm,
            "hidden": cfg.hidden,
            "dtype": "float64",
        },
        "action": "per joint, an increment of the torque correction; correction = clip(previous + increment, ±gate)",
        "residual_over": tuned.base or cfg.residual_base,
        "greedy_rule": {
            "zero_action": cfg.levels_nm.index(0.0),
            "advantage_threshold": advantage_threshold,
            "rule": "a branch leaves the zero increment only where max_a Q exceeds Q(zero) by more than the "
            "threshold (pipeline.rl.dqn.greedy_action)",
        },
        "force_loop_gains": {
            "proportional": tuned.force_gains.proportional,
            "integral_per_s": tuned.force_gains.integral_per_s,
        },
        "flexid_base": tuned.bases,
        "passivity_ports": tuned.passivity_ports,
        "residual_in_force": {r: tuned.residual_for(r, cfg.residual_base) for r in tuned.keep_residual},
        "gate_nm": cfg.gate_nm,
        "decision_every_control_periods": cfg.action_every,
        "control_hz": teleop.CONTROL_HZ,
        "delay_estimator": delay_model,
        "numerics": numerics_in_force or {},
        "params": cfg.model_dump(),
        "seed": seed,
    }
    with atomic_dir(folder) as tmp:
        state = {k: v.contiguous() for k, v in result.agent.online.state_dict().items()}
        save_file(state, str(tmp / "model.safetensors"))
        (tmp / "config.json").write_text(json.dumps(config, indent=2, ensure_ascii=False) + "\n")
        (tmp / "curves.json").write_text(json.dumps(result.curves, indent=2) + "\n")
        (tmp / "validation.json").write_text(json.dumps(result.checks, indent=2) + "\n")
