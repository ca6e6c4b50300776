"""Offline fitted-Q iteration (pipeline.rl.fqi, issue 24 item 6): the regression reaches the hand-derived
fixed point of a tiny MDP and its held-out Bellman residual falls to a plateau; the behaviour policy's
perturbations stay small and revert; with no perturbation the dataset's improvement rewards are exactly 0;
and a validation that never beats the zero correction keeps the zero start, so flexid stays its base."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pipeline.rl import dqn, fqi, train
from pipeline.rl.estimator import LastObserved
from tests.test_finetune import TINY


@pytest.mark.parametrize("rule, fixed_point", [("greedy", 8 / 3), ("behaviour", 2.0)])
def test_fqi_reaches_the_fixed_point_of_a_tiny_mdp_and_its_held_out_residual_plateaus(rule, fixed_point):
    """Two states alternating whatever the action, two branches of three levels, rewards additive per branch:
    branch 0 earns +1 for level 2 in state 0 and for level 0 in state 1, branch 1 earns +1 at level 1.
    From uniformly random actions (one-step, γ 0.5, never terminating) the per-branch fixed point for the
    best level is x = 1 + 1/3 (the other branch's mean under the data) + γ·V(s'): greedy (Ernst's FQI),
    V = x, so x = 8/3; behaviour (fitted Q evaluation of the uniform policy), V = the mean over levels,
    2/3 + γV = 4/3, so x = 2 and every other level 1. A learner that ignored the bootstrap would give 4/3,
    one that maximised in the evaluation 8/3."""
    rng = np.random.default_rng(0)
    gamma = 0.5
    r0 = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    r1 = np.array([0.0, 1.0, 0.0])
    obs = np.eye(2)
    fitted = dqn.ReplayBuffer(3000, 2, 2, np.random.default_rng(1))
    held = dqn.ReplayBuffer(600, 2, 2, np.random.default_rng(2))
    actions = rng.integers(0, 3, (3601, 2))
    for i in range(3600):
        state, action = i % 2, actions[i]
        reward = r0[state, action[0]] + r1[action[1]]
        part = held if i % 6 == 0 else fitted
        part.add(obs[state], action, reward, obs[1 - state], False, next_action=actions[i + 1])
    agent = dqn.BranchingDQN(
        2, 2, 3, (16,), lr=3e-3, gamma=gamma, target_every=fqi.NEVER, seed=0, zero_action=1
    )
    curve = fqi.regress(agent, fitted, held, iterations=14, steps=150, batch=64, zero_action=1, rule=rule)
    residual = [row["held_out_bellman_rms"] for row in curve]
    steps = [row["held_out_step_rms"] for row in curve]
    # the step between iterates contracts (γ 0.5: halves each iteration, to the SGD noise) ...
    assert steps[-1] < 0.1 * steps[0]
    # ... and the residual settles on the targets' irreducible spread, which it cannot go below
    assert train.plateau(residual, 4, 0.05)
    with torch.no_grad():
        q = agent.online(torch.from_numpy(obs)).numpy()
    np.testing.assert_array_equal(q.argmax(-1), [[2, 1], [0, 1]])
    np.testing.assert_allclose(q.max(-1), fixed_point, atol=0.1)
    if rule == "behaviour":
        np.testing.assert_allclose(np.sort(q, axis=-1)[..., :2], 1.0, atol=0.15)


def test_the_behaviour_reverts_to_zero_holds_and_perturbs_at_its_rate():
    levels = np.array([-0.5, -0.25, 0.0, 0.25, 0.5])
    rng = np.random.default_rng(0)
    correction = np.array([0.75, -0.25, 0.0, 2.0, -0.5, 0.25, 0.0])
    back = fqi.behaviour_action(correction, levels, 2, 0.0, 1.0, rng)
    np.testing.assert_array_equal(levels[back], [-0.5, 0.25, 0.0, -0.5, 0.5, -0.25, 0.0])  # nearest to −c
    np.testing.assert_array_equal(fqi.behaviour_action(correction, levels, 2, 0.0, 0.0, rng), np.full(7, 2))
    draws = np.array([fqi.behaviour_action(np.zeros(7), levels, 2, 0.1, 0.0, rng) for _ in range(4000)])
    # a random level with probability 0.1, of which 1/5 is the zero level itself: 8 % of joints move
    assert abs(np.mean(draws != 2) - 0.08) < 0.01


def test_without_perturbation_the_improvement_is_zero_and_the_zero_start_is_kept():
    quiet = TINY.model_copy(
        update={"fqi_perturb": 0.0, "fqi_iterations": 3, "fqi_steps": 5, "fqi_check_every": 1}
    )
    data = fqi.collect(quiet, 0, LastObserved(), "smith")
    assert data.fitted.size > 0 and not np.any(data.fitted.reward[: data.fitted.size])  # flexid at 0 = base
    noisy = fqi.collect(quiet.model_copy(update={"fqi_perturb": 0.3}), 0, LastObserved(), "smith")
    assert np.count_nonzero(noisy.fitted.reward[: noisy.fitted.size]) > 0.5 * noisy.fitted.size
    # a validation that scores every trained check worse than the start keeps the start: the zero correction
    scores = iter([1.0, 2.0, 3.0, 4.0])
    result = fqi.train_fqi(quiet, 0, LastObserved(), lambda policy: next(scores), "smith", dataset=noisy)
    assert result.kept_episode == 0 and [c["iteration"] for c in result.checks] == [0, 1, 2, 3]
    assert len(result.residual_curve) == 3 and result.agent.updates == 15
    greedy = dqn.PolicySpec.of(result.agent.online).build()
    for obs in noisy.fitted.obs[:50]:
        np.testing.assert_array_equal(greedy(obs), np.full(7, TINY.levels_nm.index(0.0)))
    moved = result.final.build()
    assert any(not np.array_equal(moved(o), np.full(7, 2)) for o in noisy.fitted.obs[:200])


def _overfitting_regression(seed: int = 0) -> tuple[dqn.BranchingDQN, dqn.ReplayBuffer, dict]:
    """A one-step regression that overfits: reward = obs[0] + unit noise, 48 fitted transitions in 4
    dimensions, a wide network at a high step size; the stopping part (400 transitions) is drawn alike."""
    rng = np.random.default_rng(seed)

    def buffer(n: int, stream: int) -> dqn.ReplayBuffer:
        out = dqn.ReplayBuffer(n, 4, 1, np.random.default_rng(stream))
        for _ in range(n):
            obs = rng.normal(size=4)
            out.add(obs, [int(rng.integers(0, 2))], obs[0] + rng.normal(), obs, True, next_action=[0])
        return out

    fitted, stop = buffer(48, 1), buffer(400, 2)
    agent = dqn.BranchingDQN(4, 1, 2, (64, 64), lr=1e-2, gamma=0.5, target_every=fqi.NEVER, seed=seed)
    return agent, fitted, stop.take(np.arange(stop.size))


def test_each_regression_stops_at_the_lowest_held_out_fit_loss():
    """The early-stopped regression (`fit_early_stopped`) against the same fit run to the end by hand: it
    ends after `patience` evaluations without a new lowest held-out loss, and its weights are those at that
    lowest, bit for bit. The case overfits (the held-out loss falls, then rises before the budget), so a
    regression that ignored the held-out part, or stopped but kept its last weights, fails here."""
    every, patience, budget = 10, 3, 200
    agent, fitted, stop = _overfitting_regression()
    agent.target.load_state_dict(agent.online.state_dict())
    losses = [fqi.fit_loss(agent, stop, "behaviour")]
    weights = [{k: v.clone() for k, v in agent.online.state_dict().items()}]
    for step in range(1, budget + 1):
        fqi.fit_step(agent, fitted.sample(32), "behaviour")
        if step % every == 0:
            losses.append(fqi.fit_loss(agent, stop, "behaviour"))
            weights.append({k: v.clone() for k, v in agent.online.state_dict().items()})
    best, since, ended = 0, 0, len(losses) - 1
    for i in range(1, len(losses)):
        best, since = (i, 0) if losses[i] < losses[best] else (best, since + 1)
        if since >= patience:
            ended = i
            break
    assert best > 0 and ended < len(losses) - 1  # it learns first and overfits before the budget
    assert min(losses[ended:]) > losses[best] and losses[-1] > 1.05 * losses[best]

    agent, fitted, stop = _overfitting_regression()
    agent.target.load_state_dict(agent.online.state_dict())
    _, kept = fqi.fit_early_stopped(agent, fitted, stop, budget, 32, "behaviour", every, patience)
    assert kept == best * every and agent.updates == ended * every
    for name, value in agent.online.state_dict().items():
        torch.testing.assert_close(value, weights[best][name], rtol=0, atol=0)
    assert fqi.fit_loss(agent, stop, "behaviour") == pytest.approx(losses[best], rel=1e-12)
