"""Offline fitted-Q iteration for the residual (Ernst, Geurts & Wehenkel, "Tree-Based Batch Mode
Reinforcement Learning", JMLR 2005; with a network as the regressor, Riedmiller's NFQ, ECML 2005).

Why offline (issue 24, first round): online DQN under per-joint ε-exploration random-walks the accumulated
correction to the gate, so its replay holds mostly corrections no greedy policy would make, and its
off-policy n-step targets gave Q(zero) ≈ −5.9 where the true value is 0: Q's errors exceeded the
advantages it had to rank. Here the data are collected once, from the base controller with small random
perturbations of its correction (`behaviour_action`: per joint, with probability `fqi_perturb` a random
increment, with probability `fqi_revert` the increment back towards zero, else hold), so the dataset is the
base's own state distribution plus short, bounded excursions whose effect on the rendered force is what
Q must learn. Then Q is regressed to a fixed point: iteration k freezes Q_k as the target network and fits
Q_{k+1}(s, a) ≈ r + γ Q_k(s', a') with at most `fqi_steps` minibatch updates, one-step transitions, a' per
`finetune.fqi_target`: ``greedy``, argmax_a' Q_{k+1}(s', a') (Ernst's FQI, double-Q), or ``behaviour``, the
action the data took next (fitted Q evaluation of the behaviour policy), the greedy policy over it being
one step of policy improvement (Brandfonbrener, Whitney, Ranganath & Bruna, "Offline RL Without Off-Policy
Evaluation", NeurIPS 2021). The default is ``behaviour``: with 5 levels per joint and targets whose noise
(the base's reference and the world's randomisation) exceeds the advantages, the maximum in the greedy
target climbs on its own noise into actions the data barely tried (measured here: Q of the zero increment
drifting from 0 to +0.7 over 40 regressions, the step between iterates growing), whereas the evaluation is
a contraction on data it has seen.

Each regression stops on the held-out fit loss (`fit_early_stopped`, `finetune.fqi_stop_every`,
`fqi_stop_patience`; `fqi_steps` the most updates): the loss of Q against Q_k's targets on half of the
held-out part, the lowest kept, the warm start Q_k itself a candidate. Why: with a fixed budget of 200
warm-started updates per regression the network fitted the targets' noise a little closer every iteration,
and the held-out residual rose without end (committed run: 0.387 → 0.631 over 40 regressions; on a held-out
part spread over all episodes, 0.694 → 0.592 at iteration 7, then → 1.49); stopped where the held-out
loss stops falling, each regression keeps only what data it was not fitted on confirm, so Q moves while
that lowers the held-out error and stays where nothing more is confirmed: a fixed point of the
early-stopped regression, where the step ‖Q_{k+1} − Q_k‖ is exactly 0.

How we know it converged: after each iteration, the Bellman residual of the new Q against its own backup,
RMS over a held-out part of the dataset (every `holdout_every`-th transition, never fitted), and the step
‖Q_{k+1} − Q_k‖ on it. Under the contraction the step falls geometrically towards the SGD noise floor and
the residual falls to a plateau (the stochastic targets' irreducible spread), measured on the held-out
part's other half (not the one that chose where to stop); converged where the last
`fqi_plateau_iterations` residuals lie within `fqi_plateau_tolerance` of their lowest. The greedy policy is
scored on validation seeds every `fqi_check_every` iterations; the checkpoint kept is the best check, and
the first check (iteration 0, the network at its zero start) is the zero correction, so the policy kept is
never worse on validation than its base."""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from pipeline.params import FinetuneParams
from pipeline.rl import numerics, train
from pipeline.rl.dqn import BranchingDQN, PolicySpec, ReplayBuffer, td_targets
from pipeline.rl.env import NO_FORCE_GAINS, OBS_DIM, ForceGains
from pipeline.rl.estimator import OnlineEstimator
from pipeline.sim import iiwa

log = logging.getLogger("flexid.finetune")
NEVER = 2**62  # the learner's own target copies are off: FQI freezes the target once per iteration


@dataclass
class Dataset:
    """The fixed transitions: the part fitted and the held-out part whose Bellman residual is the curve;
    rows: one per collected episode (phase, task, regime, the improvement it earned, its perturbations)."""

    fitted: ReplayBuffer
    held_out: ReplayBuffer
    rows: list[dict]


def behaviour_action(
    correction_nm: np.ndarray,
    levels_nm: np.ndarray,
    zero_action: int,
    perturb: float,
    revert: float,
    rng: np.random.Generator,
) -> np.ndarray:
    """Per joint: with probability `perturb` a uniformly drawn level; else with probability `revert` the
    level closest to −correction (back towards no correction); else the zero increment (hold). The
    correction so stays near zero, with excursions held for about 1/revert decisions."""
    draw = rng.random(correction_nm.size)
    random = rng.integers(0, levels_nm.size, correction_nm.size)
    back = np.abs(levels_nm[None, :] + correction_nm[:, None]).argmin(axis=1)
    return np.where(draw < perturb, random, np.where(draw < perturb + revert, back, zero_action))


def collect(
    cfg: FinetuneParams,
    seed: int,
    estimator: OnlineEstimator,
    base: str,
    force_gains: ForceGains = NO_FORCE_GAINS,
) -> Dataset:
    """The dataset: the training phases' episodes (pre-training's nominal robots, fine-tuning's randomised
    ones: the same worlds the online DQN trains on), each run by the behaviour policy over `base`, the
    reward (`finetune.reward`) the improvement over `base` on the same seed and decision
    (`train.base_rewards`) or the seed's −cost."""
    env = train.make_env(cfg, estimator, cfg.train_duration_s, base=base, force_gains=force_gains)
    base_env = train.make_env(
        cfg, estimator, cfg.train_duration_s, controller=base, base=base, force_gains=force_gains
    )
    levels = np.asarray(cfg.levels_nm, dtype=float)
    zero = cfg.levels_nm.index(0.0)
    fitted = ReplayBuffer(cfg.replay, OBS_DIM, iiwa.N_JOINTS, np.random.default_rng([seed, train.STREAM, 3]))
    held_out = ReplayBuffer(max(cfg.holdout_size, 1), OBS_DIM, iiwa.N_JOINTS, np.random.default_rng(0))
    behaviour = np.random.default_rng([seed, train.STREAM, 4])
    rows, seen = [], 0
    for phase, episodes, randomise in (
        ("pretrain", cfg.pretrain_episodes, 0.0),
        ("finetune", cfg.finetune_episodes, cfg.randomise),
    ):
        for index in range(episodes):
            task, regime = train.episode_case(cfg, index)
            options = {"task": task, "regime": regime, "randomise": randomise}
            reference = (
                train.base_rewards(base_env, {**options, "rng": train.episode_rng(seed, phase, index)})
                if cfg.reward == "improvement"
                else None
            )
            obs, _ = env.reset(options={**options, "rng": train.episode_rng(seed, phase, index)})
            total, done, decision, perturbed = 0.0, False, 0, 0
            action = behaviour_action(
                env.gate.correction_nm, levels, zero, cfg.fqi_perturb, cfg.fqi_revert, behaviour
            )
            while not done:
                perturbed += int(np.count_nonzero(env.gate.correction_nm))
                next_obs, reward, terminated, truncated, info = env.step(action)
                # the behaviour's next action, drawn now: the evaluation target's a' (drawn at the end too)
                next_action = behaviour_action(
                    env.gate.correction_nm, levels, zero, cfg.fqi_perturb, cfg.fqi_revert, behaviour
                )
                if reference is not None:
                    reward -= reference[min(decision, len(reference) - 1)]
                decision += 1
                # one-step transitions, bootstrapped with the learner's γ unless the episode terminated (the same
                # dataset serves variants that differ in γ)
                part = (
                    held_out if held_out.size < cfg.holdout_size and seen % cfg.holdout_every == 0 else fitted
                )
                part.add(obs, action, reward, next_obs, terminated, next_action=next_action)
                seen += 1
                obs, action, total = next_obs, next_action, total + reward
                done = terminated or truncated
            rows.append(
                {
                    "phase": phase,
                    "episode": index,
                    "task": task,
                    "regime": regime,
                    "return": total,
                    "td_loss": None,
                    "epsilon": cfg.fqi_perturb,
                    "gate_clips": info["gate_clips"],
                    "gate_clip_fraction": info["gate_clips"] / max(1, env.gate.steps * iiwa.N_JOINTS),
                    "corrected_joint_fraction": perturbed / max(1, decision * iiwa.N_JOINTS),
                    "diverged": bool(terminated),
                    "updates": 0,
                    "replay_fill": fitted.size / fitted.capacity,
                }
            )
    return Dataset(fitted, held_out, rows)


def targets(
    agent: BranchingDQN, batch: dict[str, torch.Tensor], rule: str, target_net: torch.nn.Module
) -> torch.Tensor:
    """Per-branch regression targets (batch, D) from `target_net`: ``behaviour``, r + γ Q(s', a'_data) (fitted
    Q evaluation of the behaviour policy: every a' is one the data took, so no maximum reaches actions the
    data never tried); ``greedy``, the double-Q r + γ Q(s', argmax_a' Q_online(s', a')) of Ernst's FQI."""
    with torch.no_grad():
        discount = torch.nan_to_num(batch["discount"], nan=agent.gamma)
        next_target = target_net(batch["next_obs"])
        if rule == "behaviour":
            value = next_target.gather(-1, batch["next_action"].unsqueeze(-1)).squeeze(-1)
            return (
                batch["reward"].unsqueeze(-1)
                + discount.unsqueeze(-1) * (1.0 - batch["done"].unsqueeze(-1)) * value
            )
        return td_targets(
            batch["reward"], batch["done"], discount, agent.online(batch["next_obs"]), next_target
        )


def fit_step(agent: BranchingDQN, batch: dict[str, torch.Tensor], rule: str) -> float:
    """One Adam step on the Huber loss of Q(s, a) against the frozen target network's targets."""
    y = targets(agent, batch, rule, agent.target)
    q = agent.online(batch["obs"]).gather(-1, batch["action"].unsqueeze(-1)).squeeze(-1)
    loss = torch.nn.functional.smooth_l1_loss(q, y)
    agent.optimiser.zero_grad()
    loss.backward()
    torch.nn.utils.clip_grad_norm_(agent.online.parameters(), 10.0)
    agent.optimiser.step()
    agent.updates += 1
    return float(loss.detach())


def bellman_rms(agent: BranchingDQN, batch: dict[str, torch.Tensor], rule: str = "greedy") -> float:
    """RMS over transitions and branches of Q(s, a) − (its backup under `rule`), the same network on both
    sides: zero exactly at the fixed point of the (sampled) Bellman operator."""
    y = targets(agent, batch, rule, agent.online)
    return float(torch.sqrt(torch.mean((taken_q(agent, batch) - y) ** 2)))


def taken_q(agent: BranchingDQN, batch: dict[str, torch.Tensor]) -> torch.Tensor:
    with torch.no_grad():
        return agent.online(batch["obs"]).gather(-1, batch["action"].unsqueeze(-1)).squeeze(-1)


def fit_loss(agent: BranchingDQN, batch: dict[str, torch.Tensor], rule: str) -> float:
    """The Huber loss of the online Q against the frozen target network's targets on `batch` (no step)."""
    with torch.no_grad():
        y = targets(agent, batch, rule, agent.target)
    return float(torch.nn.functional.smooth_l1_loss(taken_q(agent, batch), y))


def fit_early_stopped(
    agent: BranchingDQN,
    fitted: ReplayBuffer,
    stop: dict[str, torch.Tensor],
    max_steps: int,
    batch: int,
    rule: str,
    every: int,
    patience: int,
) -> tuple[list[float], int]:
    """One regression, stopped on the held-out fit loss (early stopping as regularisation: Prechelt,
    "Early Stopping — But When?", 1998; for the regression inside fitted-Q iteration, Riedmiller 2005).
    Every `every` updates the Huber loss against Q_k's targets on the stopping part `stop`; after `patience`
    evaluations without a new lowest the regression ends and the weights at the lowest come back. The warm
    start Q_k itself (zero updates) is the first candidate, so an iteration whose targets hold nothing the
    held-out part confirms leaves Q unchanged. Returns the minibatch losses and the updates kept."""
    best_loss = fit_loss(agent, stop, rule)
    best_weights = {k: v.clone() for k, v in agent.online.state_dict().items()}
    kept, since, losses = 0, 0, []
    for step in range(1, max_steps + 1):
        losses.append(fit_step(agent, fitted.sample(batch), rule))
        if step % every and step != max_steps:
            continue
        loss = fit_loss(agent, stop, rule)
        if loss < best_loss:
            best_loss, kept, since = loss, step, 0
            best_weights = {k: v.clone() for k, v in agent.online.state_dict().items()}
        else:
            since += 1
            if since >= patience:
                break
    agent.online.load_state_dict(best_weights)
    return losses, kept


def regress(
    agent: BranchingDQN,
    fitted: ReplayBuffer,
    held_out: ReplayBuffer,
    iterations: int,
    steps: int,
    batch: int,
    zero_action: int,
    after: Callable[[int, dict], None] | None = None,
    rule: str = "greedy",
    stop_every: int = 0,
    stop_patience: int = 1,
) -> list[dict]:
    """Fitted-Q iteration on fixed data: `iterations` times, freeze Q_k as the target and fit Q_{k+1}
    (Huber, `fit_step`; warm-started from Q_k, as NFQ). `stop_every` 0: `steps` minibatch updates per
    regression; else at most `steps`, stopped on the held-out fit loss (`fit_early_stopped`) of the held-out
    part's even transitions, the odd ones measuring the residual curve (so the curve is not scored on the
    data that chose where to stop). One row per iteration: the fit loss, the updates kept, and on the
    residual part the loss against Q_k's targets, the Bellman residual of Q_{k+1} (`bellman_rms`), the step
    ‖Q_{k+1} − Q_k‖ and Q's mean for the zero increment. after(iteration, row), if given, runs after each."""
    held = held_out.take(np.arange(held_out.size)) if held_out.size else None
    stop = None
    if stop_every and held_out.size >= 2:
        stop = held_out.take(np.arange(0, held_out.size, 2))
        held = held_out.take(np.arange(1, held_out.size, 2))
    curve = []
    for iteration in range(1, iterations + 1):
        previous = taken_q(agent, held) if held is not None else None
        agent.target.load_state_dict(agent.online.state_dict())  # Q_k, frozen for this regression
        if stop is not None:
            losses, kept = fit_early_stopped(
                agent, fitted, stop, steps, batch, rule, stop_every, stop_patience
            )
        else:
            losses, kept = [fit_step(agent, fitted.sample(batch), rule) for _ in range(steps)], steps
        row = {
            "iteration": iteration,
            "fit_loss": float(np.mean(losses)),
            "updates": agent.updates,
            "updates_kept": kept,
        }
        if stop is not None:
            row["stop_fit_loss"] = fit_loss(agent, stop, rule)
        if held is not None:
            row["held_out_fit_loss"] = fit_loss(agent, held, rule)  # against Q_k's targets: generalisation
            row["held_out_bellman_rms"] = bellman_rms(agent, held, rule)
            row["held_out_step_rms"] = float(torch.sqrt(torch.mean((taken_q(agent, held) - previous) ** 2)))
            with torch.no_grad():  # what Q says of no correction
                row["held_out_q_zero_mean"] = float(torch.mean(agent.online(held["obs"])[:, :, zero_action]))
        curve.append(row)
        if after is not None:
            after(iteration, row)
    return curve


def train_fqi(
    cfg: FinetuneParams,
    seed: int,
    estimator: OnlineEstimator,
    validate: Callable[[PolicySpec], float] | None = None,
    base: str | None = None,
    force_gains: ForceGains = NO_FORCE_GAINS,
    dataset: Dataset | None = None,
) -> train.TrainResult:
    """Collect (or take) the dataset, iterate the regression `fqi_iterations` times, check the greedy policy
    on validation every `fqi_check_every` iterations; the kept weights are the best check's (None or
    `validate_every` 0: the last weights)."""
    numerics.pin()
    base = base or cfg.residual_base
    data = dataset if dataset is not None else collect(cfg, seed, estimator, base, force_gains)
    zero = cfg.levels_nm.index(0.0)
    agent = BranchingDQN(
        OBS_DIM, iiwa.N_JOINTS, len(cfg.levels_nm), tuple(cfg.hidden), cfg.lr, cfg.gamma, NEVER, seed, zero
    )
    if cfg.validate_every == 0:
        validate = None
    curve: list[dict] = []  # filled by `regress` as it goes (the checks read its last row)
    checks: list[dict] = []
    best: tuple[float, int, dict] | None = None
    episodes = len(data.rows)

    def check(iteration: int) -> None:
        nonlocal best
        if validate is None:
            return
        score = float(validate(PolicySpec.of(agent.online)))
        checks.append(
            {
                "episode": episodes,
                "iteration": iteration,
                "render_rms_n": score,
                "updates": agent.updates,
                "held_out_td_loss": curve[-1]["held_out_bellman_rms"] if curve else None,
                "held_out_transitions": data.held_out.size,
            }
        )
        log.info("FQI iteration %d: validation E_f %.4f N", iteration, score)
        if best is None or score < best[0]:
            best = (score, iteration, {k: v.clone() for k, v in agent.online.state_dict().items()})

    def check_every(iteration: int, row: dict) -> None:
        curve.append(row)
        if cfg.fqi_check_every and iteration % cfg.fqi_check_every == 0:
            check(iteration)

    check(0)
    regress(
        agent,
        data.fitted,
        data.held_out,
        cfg.fqi_iterations,
        cfg.fqi_steps,
        cfg.fqi_batch,
        zero,
        check_every,
        cfg.fqi_target,
        cfg.fqi_stop_every,
        cfg.fqi_stop_patience,
    )
    if validate is not None and checks[-1]["iteration"] != cfg.fqi_iterations:
        check(cfg.fqi_iterations)
    final = PolicySpec.of(agent.online)
    kept = cfg.fqi_iterations
    residuals = [r["held_out_bellman_rms"] for r in curve if "held_out_bellman_rms" in r]
    converged = all(math.isfinite(r) for r in residuals) and train.plateau(
        residuals, cfg.fqi_plateau_iterations, cfg.fqi_plateau_tolerance
    )
    if best is not None:
        agent.online.load_state_dict(best[2])
        kept = best[1]
    return train.TrainResult(agent, data.rows, checks, kept, converged, final, curve)
