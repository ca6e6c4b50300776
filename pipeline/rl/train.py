"""Training: pre-train on the nominal iiwa, then fine-tune on randomised ones (the seed's
simulation-to-hardware step), the gate always on, every random choice from the params' seed.

Sequential by nature, so not on Ray (see pipeline/stages/finetune.py): every rollout acts with the network
the previous updates left, and draws from the one exploration generator and epsilon schedule of the run."""

from __future__ import annotations

import logging
from collections.abc import Callable

import numpy as np

from pipeline.params import FinetuneParams
from pipeline.rl.dqn import BranchingDQN, EpsilonSchedule, ReplayBuffer
from pipeline.rl.env import OBS_DIM, FinetuneEnv
from pipeline.rl.estimator import OnlineEstimator
from pipeline.sim import iiwa, teleop

log = logging.getLogger("flexid.finetune")
STREAM = 14  # this stage's branch of the seed sequence (issue 14): [seed, 14, phase, ...]
PHASES = {"pretrain": 0, "finetune": 1}  # evaluation trials use phase 2: robots never trained on


def episode_case(cfg: FinetuneParams, index: int) -> tuple[str, str]:
    """Episode `index` of a phase cycles through the tasks, then the synthetic regimes (the real traces are
    held out for the evaluation, as fit-delay holds out its test traces)."""
    regimes = cfg.train_regimes
    task = cfg.tasks[index % len(cfg.tasks)]
    regime = regimes[(index // len(cfg.tasks)) % len(regimes)]
    return task, regime


def make_env(
    cfg: FinetuneParams,
    estimator: OnlineEstimator,
    duration_s: float,
    trace_dir: str = teleop.TeleopConfig.trace_dir,
    **kwargs,
) -> FinetuneEnv:
    config = teleop.TeleopConfig(
        task=cfg.tasks[0],
        regime=cfg.train_regimes[0],
        duration_s=duration_s,
        loss=cfg.loss,
        randomise=cfg.randomise,
        trace_dir=trace_dir,
    )
    return FinetuneEnv(
        config,
        estimator,
        action_every=cfg.action_every,
        levels_nm=cfg.levels_nm,
        gate_nm=cfg.gate_nm,
        reward_scale=cfg.reward_scale,
        **kwargs,
    )


def train(
    cfg: FinetuneParams,
    seed: int,
    estimator: OnlineEstimator,
    progress: Callable[[str, dict], None] | None = None,
) -> tuple[BranchingDQN, list[dict]]:
    """Returns the learner and one learning-curve row per episode (phase, return, mean TD loss, ε, clips)."""
    agent = BranchingDQN(
        OBS_DIM,
        iiwa.N_JOINTS,
        len(cfg.levels_nm),
        tuple(cfg.hidden),
        cfg.lr,
        cfg.gamma,
        cfg.target_every,
        seed,
    )
    buffer = ReplayBuffer(cfg.replay, OBS_DIM, iiwa.N_JOINTS, np.random.default_rng([seed, STREAM, 3]))
    explore = np.random.default_rng([seed, STREAM, 4])
    env = make_env(cfg, estimator, cfg.train_duration_s)
    decisions = int(np.ceil(cfg.train_duration_s * teleop.CONTROL_HZ / cfg.action_every))
    curves: list[dict] = []
    for phase, episodes, randomise, (eps_start, eps_end) in (
        ("pretrain", cfg.pretrain_episodes, 0.0, cfg.epsilon_pretrain),
        ("finetune", cfg.finetune_episodes, cfg.randomise, cfg.epsilon_finetune),
    ):
        schedule = EpsilonSchedule(eps_start, eps_end, int(cfg.epsilon_decay_fraction * episodes * decisions))
        step = 0
        for index in range(episodes):
            task, regime = episode_case(cfg, index)
            rng = np.random.default_rng([seed, STREAM, PHASES[phase], index])
            obs, _ = env.reset(options={"task": task, "regime": regime, "randomise": randomise, "rng": rng})
            total, losses, done = 0.0, [], False
            while not done:
                epsilon = schedule(step)
                action = agent.act(obs, epsilon, explore)
                next_obs, reward, terminated, truncated, info = env.step(action)
                buffer.add(obs, action, reward, next_obs, terminated)
                if buffer.size >= cfg.learning_starts and step % cfg.train_every == 0:
                    losses.append(agent.update(buffer.sample(cfg.batch)))
                obs, total, step = next_obs, total + reward, step + 1
                done = terminated or truncated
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
            }
            curves.append(row)
            log.debug(
                "%s %d %s/%s: return %.3f, TD loss %s", phase, index, task, regime, total, row["td_loss"]
            )
            if progress is not None:
                progress(phase, row)
    return agent, curves
