"""Seed 000's teleoperation benchmark (issues 14, 24): the safety gate, the branching network's per-branch
double-Q targets and its zero start, the Smith predictor's exactness (echo alignment under bursts), the
benchmark operator's derived gain, floor against no compensation on unseen seeds, flexid at zero correction
equal to its base bit for bit, the heavy-tail statistics, the delay estimator's adapter, determinism of
training, and the stage."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from pipeline.errors import FlexidError, ParamsError
from pipeline.nn import delay_rnn
from pipeline.params import FinetuneParams, parse_params
from pipeline.rl import dqn, evaluate, passivity, stats, train, tune
from pipeline.rl import env as env_module
from pipeline.rl.env import OBS_DIM, FinetuneEnv
from pipeline.rl.estimator import LastObserved, load_delay_estimator
from pipeline.rl.smith import SmithPredictor
from pipeline.sim import teleop
from tests.conftest import with_updates

TINY = FinetuneParams(
    tasks=["hold"],
    regimes=["constant"],
    trials=2,
    eval_duration_s=1.1,
    train_duration_s=0.3,
    pretrain_episodes=2,
    finetune_episodes=1,
    hidden=[16],
    replay=500,
    batch=16,
    learning_starts=16,
    target_every=10,
    force_loop={"proportional": [0.0, 1.0], "integral_per_s": [0.0]},
    validate_every=1,
    validation_trials=2,
    advantage_thresholds=[0.1],
    passivity_ports=["slave", "both"],
    jump_trials=1,
    jump_duration_s=2.2,
    residual_variants=[{"name": "section"}],  # one variant (the default tries params.yaml's two)
    fqi_iterations=3,
    fqi_steps=10,
    fqi_batch=16,
    fqi_check_every=1,
)


# ------------------------------------------------------------------------------------------ the gate
def test_gate_never_passes_a_correction_beyond_its_limit_and_counts_every_clip():
    rng = np.random.default_rng(3)
    gate = teleop.SafetyGate(1.5, n_joints=7)
    running, expected_clips, expected_removed = np.zeros(7), np.zeros(7, dtype=int), 0.0
    for _ in range(400):
        increment = rng.uniform(-0.8, 0.8, 7)
        passed = gate.apply(increment)
        assert np.all(np.abs(passed) <= 1.5)
        wanted = running + increment  # the reference: accumulate, then clip, by hand
        over = np.abs(wanted) > 1.5
        expected_clips += over
        expected_removed += float(np.sum(np.abs(wanted[over]) - 1.5))
        running = np.clip(wanted, -1.5, 1.5)
        np.testing.assert_array_equal(passed, running)
    assert expected_clips.sum() > 50  # the walk does reach the limit: the count is exercised
    np.testing.assert_array_equal(gate.clips, expected_clips)
    assert gate.clipped_nm == pytest.approx(expected_removed, rel=1e-12)


def test_gate_binds_with_the_seed_levels_and_the_world_refuses_an_ungated_correction():
    env = teleop.TeleopEnv(teleop.TeleopConfig(task="hold", regime="constant", duration_s=0.2))
    env.reset(seed=0)
    for step in range(1, 9):  # +0.5 N·m increments: 2 N·m after 4 steps, then every joint clips
        obs, *_, info = env.step(np.full(7, 4))
        np.testing.assert_allclose(obs[-7:], min(0.5 * step, 2.0))
        assert info["gate_clips"] == 7 * max(0, step - 4)
    with pytest.raises(ValueError, match="gate"):
        env.world.step(np.full(7, 2.5))


# ----------------------------------------------------------------------------------- the network
def test_per_branch_double_q_targets_on_a_hand_built_transition():
    reward = torch.tensor([1.0, -2.0], dtype=torch.float64)
    done = torch.tensor([0.0, 1.0], dtype=torch.float64)
    # two branches, three levels; the online net's argmax differs from the target net's in branch 0
    online = torch.tensor(
        [[[0.0, 5.0, 1.0], [2.0, 0.0, 0.0]], [[9.0, 0.0, 0.0], [0.0, 0.0, 9.0]]], dtype=torch.float64
    )
    target = torch.tensor(
        [[[7.0, 3.0, 0.0], [4.0, 8.0, 1.0]], [[1.0, 1.0, 1.0], [1.0, 1.0, 1.0]]], dtype=torch.float64
    )
    y = dqn.td_targets(reward, done, 0.9, online, target)
    # transition 0: branch 0 takes level 1 (online) valued 3 (target), branch 1 level 0 valued 4
    # transition 1: terminal, so the reward alone in both branches
    expected = torch.tensor([[1.0 + 0.9 * 3.0, 1.0 + 0.9 * 4.0], [-2.0, -2.0]], dtype=torch.float64)
    torch.testing.assert_close(y, expected, rtol=0, atol=1e-15)


def test_dueling_heads_share_the_value_and_centre_each_branch():
    net = dqn.BranchingDuelingQNet(obs_dim=2, branches=2, levels=3, hidden=())
    with torch.no_grad():
        net.value.weight[:] = torch.tensor([[2.0, 0.0]])
        net.value.bias.zero_()
        net.advantage.weight.zero_()
        net.advantage.bias[:] = torch.tensor([1.0, 2.0, 6.0, 0.0, 0.0, 3.0])
    q = net(torch.tensor([[1.0, 0.0]], dtype=torch.float64))
    expected = torch.tensor([[[2 - 2.0, 2 - 1.0, 2 + 3.0], [2 - 1.0, 2 - 1.0, 2 + 2.0]]], dtype=torch.float64)
    torch.testing.assert_close(q, expected, rtol=0, atol=1e-15)


def test_an_update_moves_each_branch_toward_its_own_target():
    agent = dqn.BranchingDQN(OBS_DIM, 7, 5, (32,), lr=1e-2, gamma=0.0, target_every=1000, seed=0)
    obs = np.random.default_rng(0).normal(size=(1, OBS_DIM))
    batch = {
        "obs": torch.from_numpy(obs),
        "action": torch.tensor([[0, 1, 2, 3, 4, 0, 1]]),
        "reward": torch.tensor([3.0], dtype=torch.float64),
        "next_obs": torch.from_numpy(obs),
        "done": torch.tensor([1.0], dtype=torch.float64),
    }
    taken = lambda: agent.online(batch["obs"]).gather(-1, batch["action"].unsqueeze(-1)).squeeze()  # noqa: E731
    before = (taken() - 3.0).abs().sum().item()
    for _ in range(50):
        agent.update(batch)
    assert (taken() - 3.0).abs().sum().item() < 0.1 * before


def test_n_step_returns_sum_the_discounted_rewards_and_bootstrap_only_when_not_terminated():
    acc = dqn.NStepAccumulator(3, 0.5)
    out = []
    for t, r in enumerate([1.0, 2.0, 4.0, 8.0]):
        out += acc.add(t, t, r, t + 1, terminated=False, truncated=t == 3)
    # t=0 completes after three steps; at the truncation the last three flush with 3, 2 and 1 steps
    assert [(o[0], o[2], o[3], o[4], o[5]) for o in out] == [
        (0, 1 + 0.5 * 2 + 0.25 * 4, 3, False, 0.125),
        (1, 2 + 0.5 * 4 + 0.25 * 8, 4, False, 0.125),
        (2, 4 + 0.5 * 8, 4, False, 0.25),
        (3, 8.0, 4, False, 0.5),
    ]
    acc = dqn.NStepAccumulator(3, 0.5)
    ended = acc.add(0, 0, 1.0, 1, terminated=False, truncated=False) + acc.add(1, 1, 2.0, 2, True, False)
    assert [(o[2], o[4]) for o in ended] == [(2.0, True), (2.0, True)] or [o[2] for o in ended] == [2.0, 2.0]
    assert [o[0] for o in ended] == [0, 1] and all(o[4] for o in ended)
    assert ended[0][2] == 1 + 0.5 * 2


def test_the_dqn_update_finds_the_optimum_of_a_tiny_mdp_and_its_held_out_td_loss_falls():
    """Two states alternating whatever the action, two branches of three levels, rewards additive per branch:
    branch 0 earns +1 for level 2 in state 0 and for level 0 in state 1, branch 1 earns +1 at level 1.
    With the rest independent of a branch's action, Q_d(s, a) − Q_d(s, a') is exactly r_d(s, a) − r_d(s, a'):
    learned from uniformly random actions (off-policy, 3-step returns, γ 0.5, episodes of 6 decisions,
    truncated: they bootstrap), the greedy policy must be the optimum in both states and the differences
    within 0.2 of the truth (a fifth of the effect). The greedy level's value is the fixed point of the
    uncorrected 3-step target: x = 1 + 1/3 (the other branch's mean) + (γ + γ²)·2/3 (two random decisions)
    + γ³·x, i.e. x = 44/21 in both branches and states (with γ instead of γ³ it would be 11/3)."""
    rng = np.random.default_rng(0)
    gamma, n = 0.5, 3
    r0 = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])  # branch 0: r0[state, level]
    r1 = np.array([0.0, 1.0, 0.0])  # branch 1, any state
    obs = np.eye(2)
    buffer = dqn.ReplayBuffer(4000, 2, 2, np.random.default_rng(1))
    held = dqn.ReplayBuffer(400, 2, 2, np.random.default_rng(2))
    for episode in range(500):
        acc, state = dqn.NStepAccumulator(n, gamma), episode % 2
        for t in range(6):
            action = rng.integers(0, 3, 2)
            reward = r0[state, action[0]] + r1[action[1]]
            for item in acc.add(obs[state], action, reward, obs[1 - state], False, t == 5):
                (held if episode % 5 == 0 else buffer).add(*item[:5], discount=item[5])
            state = 1 - state
    agent = dqn.BranchingDQN(2, 2, 3, (16,), lr=3e-3, gamma=gamma, target_every=50, seed=0, zero_action=1)
    fixed = held.take(np.arange(held.size))
    losses = [agent.td_loss(fixed)]
    for _ in range(5):
        for _ in range(200):
            agent.update(buffer.sample(32))
        losses.append(agent.td_loss(fixed))
    # the held-out TD loss falls by half, then plateaus (what is left is the other branch's and the later
    # decisions' random rewards in the target, which no Q can predict)
    assert losses[-1] < 0.6 * losses[0]
    assert max(losses[-3:]) - min(losses[-3:]) < 0.05 * min(losses[-3:])
    with torch.no_grad():
        q = agent.online(torch.from_numpy(obs)).numpy()  # (state, branch, level)
    np.testing.assert_array_equal(q.argmax(-1), [[2, 1], [0, 1]])  # the optimum in both states
    for state in (0, 1):
        np.testing.assert_allclose(q[state, 0] - q[state, 0, 1], r0[state] - r0[state, 1], atol=0.2)
        np.testing.assert_allclose(q[state, 1] - q[state, 1, 1], r1 - r1[1], atol=0.2)
    np.testing.assert_allclose(q.max(-1), 44 / 21, atol=0.2)


# ----------------------------------------------------------------------------------- the Smith predictor
def _perceived(config: teleop.TeleopConfig, alignment: str | None, round_trip_s: float = 0.0) -> np.ndarray:
    world = teleop.Teleop(config, np.random.default_rng(1))
    if alignment is not None:
        world.smith = SmithPredictor(world, alignment=alignment)
        world.smith.round_trip_s = round_trip_s
    out = []
    for _ in range(world.steps):
        world.step(np.zeros(7))
        out.append(world.perceived_force.copy())
    return np.array(out)


def _rms(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=1))))


def test_smith_predictor_reproduces_the_undelayed_response_with_an_exact_model_and_delay():
    # nominal robot (the model is exact), constant 50 ms each way, no loss (the delay is exact)
    config = teleop.TeleopConfig(task="hold", regime="constant", duration_s=1.2, loss=0.0, randomise=0.0)
    floor = _perceived(replace(config, zero_delay=True), None)
    assert np.max(np.linalg.norm(floor, axis=1)) > 2.0  # the contact happened
    for alignment in ("estimate", "oracle", "echo"):
        np.testing.assert_allclose(_perceived(config, alignment, 0.1), floor, rtol=0, atol=1e-9)
    # the effect it removes is of newtons: without the predictor, or with a 10 ms wrong delay, it is not exact
    assert np.max(np.abs(_perceived(config, None) - floor)) > 0.5
    assert np.max(np.abs(_perceived(config, "estimate", 0.09) - floor)) > 0.1


def test_under_bursts_only_the_echo_alignment_renders_the_undelayed_force():
    # 10 ms / 300 ms spells: the round trip of the command sent now is not the age of the reply arriving now.
    # The echo leaves only the robot's held and skipped commands at each jump (measured 0.071 N RMS), the
    # true round trip of the command sent now 0.60 N
    config = teleop.TeleopConfig(task="hold", regime="burst", duration_s=2.0, loss=0.0, randomise=0.0)
    floor = _perceived(replace(config, zero_delay=True), None)
    echo, oracle = _perceived(config, "echo"), _perceived(config, "oracle")
    assert _rms(echo, floor) < 0.15
    assert _rms(oracle, floor) > 3 * _rms(echo, floor)
    with pytest.raises(ValueError, match="alignment"):
        SmithPredictor(teleop.Teleop(config, np.random.default_rng(1)), alignment="guess")


class _AuditedPassivity(passivity.TimeDomainPassivity):
    """The scheme with a second set of books kept from what it returns (the command the robot tracks, the
    force the operator is rendered), not from its own variables: W_S and W_M recomputed independently."""

    def __init__(self, world, ports="both"):
        super().__init__(world, ports)
        self.audit = {"master_in": [], "slave_in": [], "master_out": 0.0, "slave_out": 0.0}
        self.audit_master, self.audit_slave = [], []

    def _v(self, q, qd):
        return float(-self.normal @ (self.world.nominal.jacobian(q)[:3] @ qd))

    def robot_command(self, q_cmd, qd_cmd, command_tick):
        q_new, qd_new = super().robot_command(q_cmd, qd_cmd, command_tick)
        a, dt = self.audit, 1 / teleop.CONTROL_HZ
        power = float(self.normal @ self.world.robot.force_world) * self._v(q_cmd, qd_new)
        a["slave_out"] += max(power, 0) * dt
        a["slave_in"].append((a["slave_in"][-1] if a["slave_in"] else 0) + max(-power, 0) * dt)
        sent = command_tick - 1
        received = a["master_in"][min(sent, len(a["master_in"]) - 1)] if sent >= 0 and a["master_in"] else 0
        self.audit_slave.append(received - a["slave_out"])
        return q_new, qd_new

    def render(self, sent, force_n, feedback_tick):
        rendered = super().render(sent, force_n, feedback_tick)
        a, dt = self.audit, 1 / teleop.CONTROL_HZ
        q, qd, _ = np.split(np.asarray(sent), 3)
        power = float(self.normal @ rendered) * self._v(q, qd)
        a["master_out"] += max(-power, 0) * dt
        a["master_in"].append((a["master_in"][-1] if a["master_in"] else 0) + max(power, 0) * dt)
        received = a["slave_in"][feedback_tick] if feedback_tick >= 0 else 0
        self.audit_master.append(received - a["master_out"])
        return rendered


def _passivity_trial(monkeypatch, ports: str, regime: str = "burst"):
    monkeypatch.setattr(env_module, "TimeDomainPassivity", _AuditedPassivity)
    env = evaluate.controller_env(
        TINY, LastObserved(), "passivity", evaluate.Tuned(passivity_ports=ports), 2.0, regime
    )
    row, _ = evaluate.run_trial(env, evaluate.hold_policy(2), np.random.default_rng(5), "hold", regime)
    return row, env.world.passivity


def test_the_passivity_observers_never_go_negative_after_their_controllers_act(monkeypatch):
    # observers only: the delayed channel creates energy under bursts (measured: W_M down to -0.11 J,
    # W_S to -0.06 J), so the check below is not vacuous
    _, watched = _passivity_trial(monkeypatch, "none")
    assert min(watched.audit_master) < -0.01 and min(watched.audit_slave) < -0.01
    np.testing.assert_allclose(watched.audit_master, watched.master_observed_j, atol=1e-12)
    assert watched.dissipated_master_j == watched.dissipated_slave_j == 0.0 and watched.offset_m == 0.0
    _, both = _passivity_trial(monkeypatch, "both")
    steps = round(2.0 * teleop.CONTROL_HZ)
    for observed in (both.audit_master, both.audit_slave, both.master_observed_j, both.slave_observed_j):
        assert len(observed) == steps and min(observed) >= -1e-12  # after the controller acted
    # the controllers did act, by millijoules, and the robot's slowed its penetration (TDPA's drift)
    assert both.dissipated_master_j > 1e-4 and both.dissipated_slave_j > 1e-3 and both.offset_m < -1e-3
    # each end alone keeps its own observer, not the other's
    _, master = _passivity_trial(monkeypatch, "master")
    assert min(master.audit_master) >= -1e-12 > min(master.audit_slave)
    _, slave = _passivity_trial(monkeypatch, "slave")
    assert min(slave.audit_slave) >= -1e-12 > min(slave.audit_master)
    # cumulative energies never decrease (each end sends a running total: a lost packet loses nothing)
    assert np.all(np.diff(both.master_in_j) >= 0) and np.all(np.diff(both.slave_in_j) >= 0)
    with pytest.raises(ValueError, match="passivity ports"):
        _passivity_trial(monkeypatch, "operator")


# ----------------------------------------------------------------------------------- the benchmark operator
def test_operator_gain_gives_the_stated_phase_margin_at_the_crossover():
    stiffness, bandwidth, margin, dead = 3000.0, 2 * np.pi * 2.0, np.deg2rad(60.0), 0.002
    gain, crossover = teleop.operator_gain(stiffness, bandwidth, margin, dead)
    s = 1j * crossover
    loop = gain / s * bandwidth / (s + bandwidth) * stiffness * np.exp(-s * dead)
    assert abs(loop) == pytest.approx(1.0, rel=1e-9)
    assert np.angle(loop) + np.pi == pytest.approx(margin, abs=1e-9)
    # a wider operator bandwidth allows a higher crossover at the same margin
    assert teleop.operator_gain(stiffness, 2 * bandwidth, margin, dead)[1] > crossover
    with pytest.raises(ValueError, match="phase margin"):
        teleop.operator_gain(stiffness, bandwidth, np.deg2rad(95.0), dead)


def test_the_zero_delay_loop_reaches_the_desired_force_and_the_recording_operator_is_unchanged():
    config = teleop.TeleopConfig(
        task="hold", regime="constant", duration_s=2.0, operator=teleop.OperatorSettings()
    )
    world = teleop.Teleop(replace(config, zero_delay=True), np.random.default_rng(0))
    pressing = []
    for _ in range(world.steps):
        world.step(np.zeros(7))
        pressing.append(float(np.dot(world.robot.force_world, world.robot.contact.normal)))
    assert np.mean(pressing[-250:]) == pytest.approx(teleop.DESIRED_FORCE_N, abs=0.1)  # settled in 1.4 s
    assert world.operator_crossover_rad_s == pytest.approx(7.0, abs=1.0)
    legacy = teleop.Teleop(replace(config, operator=None), np.random.default_rng(0))
    assert (
        legacy.operator.gain_m_per_ns == teleop.RECORDING_GAIN_M_PER_NS and legacy.operator.smoothing is None
    )


def test_floor_beats_no_compensation_on_seeds_never_used_for_tuning():
    # seed 7 at the evaluation phase: no tuning, validation or training episode draws from it
    cfg = TINY.model_copy(update={"tasks": ["hold", "contour", "press_turn"]})
    tuned = evaluate.Tuned()
    diffs = {"render_rms_n": [], "task_force_rms_contact_n": []}
    for ri, regime in enumerate(("constant", "variable", "burst")):
        for ti, task in enumerate(cfg.tasks):
            rows = {}
            for controller in ("floor", "no_comp"):
                env = evaluate.controller_env(cfg, LastObserved(), controller, tuned, 2.0, regime)
                rng = np.random.default_rng([7, train.STREAM, evaluate.EVAL_PHASE, ri, ti, 0])
                rows[controller] = evaluate.run_trial(env, evaluate.hold_policy(2), rng, task, regime)[0]
            for metric in diffs:
                diffs[metric].append(rows["floor"][metric] - rows["no_comp"][metric])
    for metric, values in diffs.items():
        ci = stats.bootstrap_mean_ci(np.array(values), 0)
        assert ci[1] < 0, metric  # the paired interval lies below zero
    assert max(diffs["render_rms_n"]) < -0.1  # every pair, by a tenth of a newton at least


# ----------------------------------------------------------------------------------- the estimator
def _write_gru(folder, hidden: int = 4) -> None:
    """A delay_rnn model in fit-delay's format (an untrained GRU over the last-observed baseline)."""
    from safetensors.torch import save_file

    torch.manual_seed(0)
    model = delay_rnn.DelayGRU(hidden).double()
    folder.mkdir(parents=True, exist_ok=True)
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(folder / "model.safetensors"))
    arch = {
        "hidden": hidden,
        "base": {"name": "last", "params": {}},
        "control_period_s": 1 / teleop.CONTROL_HZ,
    }
    (folder / "config.json").write_text(json.dumps({"kind": "delay_rnn", "architecture": arch}))


def test_delay_estimator_adapter_loads_fit_delays_model_and_names_a_missing_one(tmp_path):
    _write_gru(tmp_path / "delay_rnn")
    estimator = load_delay_estimator(tmp_path / "delay_rnn")
    world = teleop.Teleop(
        teleop.TeleopConfig(task="hold", regime="constant", duration_s=0.4),
        np.random.default_rng(0),
        estimator,
    )
    for _ in range(world.steps):
        world.step(np.zeros(7))
    # a constant delay observed every tick: the bias-free GRU adds nothing to the base, the round trip
    assert world.delay_estimate_s == pytest.approx(0.1, abs=0.006)
    with pytest.raises(FlexidError, match="delay estimator"):
        load_delay_estimator(tmp_path / "nowhere")


# ----------------------------------------------------------------------------------- env and training
def test_finetune_env_passes_gymnasium_checks():
    from gymnasium.utils.env_checker import check_env

    env = train.make_env(TINY, LastObserved(), TINY.train_duration_s)
    check_env(env, skip_render_check=True)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (OBS_DIM,) and obs.dtype == np.float64


def test_same_seed_gives_the_same_policy_bit_for_bit():
    def weights(seed: int) -> dict[str, torch.Tensor]:
        result = train.train(TINY, seed, LastObserved())
        assert result.agent.updates > 0 and len(result.curves) == 3
        return result.agent.online.state_dict()

    first, again, other = weights(0), weights(0), weights(1)
    assert all(torch.equal(first[k], again[k]) for k in first)
    assert not all(torch.equal(first[k], other[k]) for k in first)
    assert torch.get_num_threads() == 1  # training pins torch to one thread


def test_the_improvement_reward_of_the_zero_correction_is_exactly_zero_and_exploring_is_not():
    quiet = TINY.model_copy(
        update={"epsilon_pretrain": [0.0, 0.0], "epsilon_finetune": [0.0, 0.0], "learning_starts": 10_000}
    )
    for base in ("smith", "passivity"):
        result = train.train(quiet, 0, LastObserved(), base=base)
        assert [row["return"] for row in result.curves] == [0.0] * 3, base  # flexid at zero is its base
    cost = train.train(quiet.model_copy(update={"reward": "cost"}), 0, LastObserved())
    assert all(row["return"] < 0 for row in cost.curves)  # the seed's −cost: the task's own error
    exploring = train.train(
        quiet.model_copy(update={"epsilon_pretrain": [1.0, 1.0], "epsilon_finetune": [1.0, 1.0]}),
        0,
        LastObserved(),
    )
    assert all(row["return"] != 0.0 for row in exploring.curves)


def test_the_residual_starts_as_no_correction_and_then_equals_its_base_bit_for_bit():
    agent = dqn.BranchingDQN(OBS_DIM, 7, 5, (16,), lr=1e-3, gamma=0.9, target_every=10, seed=3, zero_action=2)
    greedy = dqn.PolicySpec.of(agent.online).build()
    for obs in np.random.default_rng(0).normal(scale=5.0, size=(50, OBS_DIM)):
        np.testing.assert_array_equal(greedy(obs), np.full(7, 2))  # the zero increment in every state
    for base in env_module.DEPLOYABLE:
        tuned = evaluate.Tuned(force_gains=evaluate.ForceGains(1.0, 10.0), base=base)
        rows, traces = {}, {}
        for controller in ("flexid", base):
            env = evaluate.controller_env(TINY, LastObserved(), controller, tuned, 1.2, "burst")
            policy = greedy if controller == "flexid" else evaluate.hold_policy(env.zero_action)
            rows[controller], traces[controller] = evaluate.run_trial(
                env, policy, np.random.default_rng(4), "hold", "burst"
            )
        for key in ("render_error_n", "force_error_n", "joint_error_rad", "pressing_force_n"):
            np.testing.assert_array_equal(traces["flexid"][key], traces[base][key])
        assert rows["flexid"]["energy_nm2s"] == rows[base]["energy_nm2s"]
    # ... and a trained policy that does correct does change the trajectory (the comparison is not vacuous)
    env = evaluate.controller_env(TINY, LastObserved(), "flexid", tuned, 1.2, "burst")
    pushed, _ = evaluate.run_trial(env, lambda obs: np.full(7, 4), np.random.default_rng(4), "hold", "burst")
    assert pushed["energy_nm2s"] != rows["flexid"]["energy_nm2s"]


def test_the_observation_carries_the_echo_age_and_the_delay_bound_through_a_stall():
    # 10 ms each way until 1.5 s, then 300 ms: no reply reaches the station for ~0.6 s after the jump
    env = train.make_env(TINY, LastObserved(), 2.6)
    env.config = replace(env.config, jump_at_s=1.5)
    obs, _ = env.reset(options={"task": "hold", "regime": "jump", "rng": np.random.default_rng(2)})
    seen = {}
    while env.world.k < env.world.steps:
        obs, *_ = env.step(np.full(7, env.zero_action))
        seen[round(env.world.time_s, 2)] = obs[-3:] / np.array([10.0, 10.0, 0.1])
    age, bound, _ = seen[1.4]
    assert age == pytest.approx(0.02, abs=0.003) and bound == pytest.approx(0.02, abs=0.003)
    age, bound, _ = seen[1.74]
    # in the stall (no reply from 1.51 s until the first 10 + 300 ms one at 1.81 s) the newest sample (and the
    # estimate) still say 20 ms; only the echo's age says otherwise
    assert bound == pytest.approx(0.02, abs=0.003) and age > 0.2
    age, bound, _ = seen[2.5]
    assert bound == pytest.approx(0.6, abs=0.005) and age == pytest.approx(0.6, abs=0.005)
    # the robot's view of the rendering error (f̂ when its command was sent, against f now) is newtons in
    # contact and zero before
    errors = np.array([v[2] for t, v in seen.items() if t > 0.7])
    assert abs(seen[0.2][2]) < 1e-12 and np.max(np.abs(errors)) > 0.5


def test_the_exact_model_diagnostic_runs_the_trials_own_robot_and_smith_echo_the_nominal_one():
    for controller, exact in (("smith_exact_model", True), ("smith_echo", False)):
        env = evaluate.controller_env(TINY, LastObserved(), controller, evaluate.Tuned(), 1.0, "variable")
        env.reset(options={"task": "hold", "rng": np.random.default_rng(3)})
        robot, model = env.world.robot, env.world.smith.model
        assert np.any(robot.scale["mass"] != 1.0)  # a randomised robot
        for key in ("mass", "friction"):
            assert np.array_equal(model.scale[key], robot.scale[key]) == exact, (controller, key)


def test_the_base_rule_keeps_the_incumbent_unless_a_challenger_wins_by_the_margin():
    rng = np.random.default_rng(0)
    incumbent = 1.0 + rng.normal(0, 0.2, 9)
    render = {
        "smith": {"variable": list(incumbent)},
        "close": {"variable": list(incumbent - 0.015 + rng.normal(0, 0.001, 9))},  # better, under the margin
        # better on average by 0.044 N, by luck: the paired differences swing ±0.9 N
        "noisy": {"variable": list(incumbent + np.array([-0.9, 0.5, 0.3, -0.6, 0.2, -0.4, 0.3, -0.2, 0.4]))},
        "clear": {"variable": list(incumbent - 0.05 + rng.normal(0, 0.005, 9))},
        "clearer": {"variable": list(incumbent - 0.08 + rng.normal(0, 0.005, 9))},
    }
    only = {k: render[k] for k in ("smith", "close", "noisy")}
    kept = tune.select_bases(only, "smith", 0.02, 0)["variable"]
    assert kept["base"] == "smith" and kept["lowest_mean"] == "noisy"
    assert (
        kept["controllers"]["noisy"]["ci95_bootstrap"][0]
        < 0
        < kept["controllers"]["noisy"]["ci95_bootstrap"][1]
    )
    picked = tune.select_bases(render, "smith", 0.02, 0)["variable"]
    assert picked["base"] == "clearer" and picked["trials"] == 9
    assert picked["controllers"]["clear"]["ci95_bootstrap"][1] < 0
    # a margin wider than every gain keeps the incumbent
    assert tune.select_bases(render, "smith", 0.1, 0)["variable"]["base"] == "smith"


def test_the_conservative_rule_corrects_only_where_q_beats_the_zero_increment_by_the_threshold():
    agent = dqn.BranchingDQN(OBS_DIM, 7, 5, (8,), lr=1e-3, gamma=0.9, target_every=10, seed=0, zero_action=2)
    with torch.no_grad():  # every branch: level 4 beats the zero increment by 0.05, branch 0 by 0.5
        bias = torch.zeros(7, 5, dtype=torch.float64)
        bias[:, 4] = 0.05
        bias[0, 4] = 0.5
        agent.online.advantage.bias.copy_(bias.reshape(-1))
    obs = np.zeros(OBS_DIM)
    plain = dqn.PolicySpec.of(agent.online)
    np.testing.assert_array_equal(plain.build()(obs), np.full(7, 4))
    cautious = replace(plain, zero_action=2, threshold=0.1)
    np.testing.assert_array_equal(cautious.build()(obs), [4, 2, 2, 2, 2, 2, 2])
    np.testing.assert_array_equal(replace(plain, zero_action=2, threshold=0.01).build()(obs), np.full(7, 4))
    np.testing.assert_array_equal(replace(plain, zero_action=2, threshold=1.0).build()(obs), np.full(7, 2))


def test_the_jump_regime_steps_the_one_way_delay_from_10_to_300_ms():
    world = teleop.Teleop(
        teleop.TeleopConfig(regime="jump", duration_s=3.0, jump_at_s=1.5), np.random.default_rng(0)
    )
    t = np.arange(len(world.forward_delay)) / teleop.CONTROL_HZ
    np.testing.assert_array_equal(world.forward_delay[t < 1.5], 0.01)
    np.testing.assert_array_equal(world.forward_delay[t >= 1.5], 0.3)
    np.testing.assert_array_equal(world.backward_delay, world.forward_delay)


# ----------------------------------------------------------------------------------- statistics
def test_sign_flip_and_wilcoxon_see_a_heavy_tailed_shift_a_t_test_misses():
    from scipy import stats as scipy_stats

    # twelve small positive differences and one large negative outlier: the mean is not far from zero in
    # units of the outlier-inflated standard error, but eleven signs out of thirteen agree
    diff = np.array([0.8, 0.7, 0.9, 0.75, 0.85, 0.8, 0.7, 0.9, 0.78, 0.82, 0.76, 0.8, -9.0])
    assert scipy_stats.ttest_1samp(diff, 0).pvalue > 0.5
    assert stats.wilcoxon_p(diff) < 0.05
    # exact sign flips over all 2^13 patterns: reference by brute force
    signs = np.array(np.meshgrid(*[[-1, 1]] * 13)).reshape(13, -1).T
    expected = np.mean(np.abs(signs @ diff) >= abs(diff.sum()) - 1e-12)
    assert stats.sign_flip_p(diff, 0) == pytest.approx(expected, rel=1e-12)
    assert stats.sign_flip_p(np.full(4, 1.0), 0) == pytest.approx(2 / 16)


def test_holm_adjusts_by_rank_and_keeps_order():
    adjusted = stats.holm([0.01, 0.04, None, 0.03, 0.005])
    # four tests: ranks 0.005·4, 0.01·3, 0.03·2, max(0.04·1, running 0.06)
    assert adjusted[2] is None
    assert [adjusted[i] for i in (0, 1, 3, 4)] == pytest.approx([0.03, 0.06, 0.06, 0.02], rel=1e-12)
    interval = stats.bootstrap_mean_ci(np.array([1.0, 2.0, 3.0, 4.0]), 0)
    assert 1.0 < interval[0] < 2.5 < interval[1] < 4.0


def test_floor_and_no_comp_share_the_robot_and_differ_only_by_the_network():
    envs = {
        c: FinetuneEnv(teleop.TeleopConfig(duration_s=0.3), LastObserved(), controller=c)
        for c in ("no_comp", "floor")
    }
    for env in envs.values():
        env.reset(options={"rng": np.random.default_rng(5)})
    a, b = envs["no_comp"].world, envs["floor"].world
    np.testing.assert_array_equal(a.robot.scale["mass"], b.robot.scale["mass"])
    assert (
        np.all(b.forward_delay == 0)
        and np.all(a.forward_delay > 0)
        and not b.to_robot.lost_mask.any()
        and a.to_robot.lost_mask.any()
    )


def test_a_trace_trial_replays_the_real_round_trips():
    from pipeline.delay import rtt_traces
    from pipeline.rl import evaluate

    trace = rtt_traces.load(teleop.TeleopConfig.trace_dir, "010")  # a 4G link: round trips near 1 s
    start_s = 1000.0
    env = FinetuneEnv(teleop.TeleopConfig(duration_s=1.1), LastObserved(), controller="no_comp", record=True)
    row, recorded = evaluate.run_trial(
        env,
        lambda obs: np.full(7, env.zero_action),
        np.random.default_rng(2),
        "hold",
        "trace",
        "010",
        start_s,
    )
    world = env.world
    one_way = rtt_traces.one_way_delay(trace, start_s, 1.1, 1 / teleop.CONTROL_HZ)
    # both directions take half the measured round trip of the trace window, tick by tick
    np.testing.assert_allclose(world.forward_delay[: len(one_way)], one_way, atol=1e-12)
    np.testing.assert_allclose(world.backward_delay[: len(one_way)], one_way, atol=1e-12)
    # a command's round trip is the probe's that is in flight when it is sent (the next sample to arrive),
    # within the 2 ms tick, against round trips of about 1 s that no synthetic regime (≤ 0.3 s) reaches
    t_s = start_s + np.arange(len(recorded["true_delay_s"])) / teleop.CONTROL_HZ
    k = np.searchsorted(trace.send_s, t_s, side="right")
    expected_s = trace.rtt_s[np.minimum(k, len(trace.rtt_s) - 1)]
    assert np.mean(recorded["true_delay_s"]) > 0.5
    assert np.median(np.abs(recorded["true_delay_s"] - expected_s)) < 2 / teleop.CONTROL_HZ
    assert row["joint_rms_rad"] > 0.01  # the robot lags the nominal path by a half-second forward delay


def test_the_trace_regime_needs_fit_delays_test_traces_and_a_synthetic_regime_to_train_on(smoke_raw):
    raw = with_updates(smoke_raw, {"finetune.regimes": ["constant", "trace"]})
    with pytest.raises(ParamsError, match="test_traces"):
        parse_params(raw, "params.smoke.yaml")  # the smoke overlay's fit-delay has no test traces
    traces = {"fit_delay.test_traces": ["036"], "fit_delay.train_traces": ["005"]}
    parse_params(with_updates(raw, traces), "params.smoke.yaml")
    with pytest.raises(ParamsError, match="synthetic regime"):
        parse_params(with_updates(raw, {"finetune.regimes": ["trace"]}), "params.smoke.yaml")


# ----------------------------------------------------------------------------------- the stage
def test_stage_writes_the_policy_the_table_and_the_plots(tmp_path, smoke_params):
    from pipeline.rl.env import CONTROLLERS
    from pipeline.stages import finetune

    _write_gru(tmp_path / "delay_rnn")
    tiny = TINY.model_copy(update={"regimes": ["constant", "trace"]})
    fit_delay = smoke_params.fit_delay.model_copy(
        update={"test_traces": ["003", "036"], "train_traces": ["005", "023"]}
    )
    params = smoke_params.model_copy(update={"finetune": tiny, "fit_delay": fit_delay})
    metrics = finetune.run(
        params, tmp_path / "models", tmp_path / "finetune.json", tmp_path / "plots", tmp_path / "delay_rnn"
    )
    on_disk = json.loads((tmp_path / "finetune.json").read_text())
    assert on_disk["controllers"] == list(CONTROLLERS)
    assert set(on_disk["per_regime"]) == {"constant", "trace"}
    for regime in ("constant", "trace"):
        block = on_disk["per_regime"][regime]
        floor = block["controllers"]["floor"]["render_rms_n"]["mean"]
        assert (
            floor < 1e-6 < block["controllers"]["no_comp"]["render_rms_n"]["mean"]
        )  # f̂ = f without a network
        # flexid is its base where the residual is not in force, bit for bit
        base = on_disk["tuning"]["flexid_base"][regime]
        assert block["best_classical"] == base
        if not on_disk["tuning"]["residual_in_force"][regime]:
            for metric in ("render_rms_n", "joint_rms_rad", "energy_nm2s"):
                assert block["controllers"]["flexid"][metric] == block["controllers"][base][metric]
        for test in block["tests"]:
            assert test["n"] == TINY.trials
            assert test["p_holm"] is None or test["p_holm"] >= test["p_sign_flip"]
    # the stability trials: a time within what is left after the jump, for every controller
    left = TINY.jump_duration_s - 1.5
    for name, summary in on_disk["stability_after_jump"].items():
        assert 0 <= summary["stability_s"]["mean"] <= left + 1e-9, name
    # the choices: the force loop's gains from its grid, the best classical among the deployable ones
    chosen = on_disk["tuning"]["force_loop"]
    grid = on_disk["tuning"]["force_loop_grid"]
    assert min(grid, key=lambda g: g["render_rms_n"])["proportional"] == chosen["proportional"]
    # the base rule: the incumbent unless a challenger's paired difference is below -margin with its
    # interval below zero; then the lowest mean among such challengers
    selection = on_disk["tuning"]["base_selection"]
    for regime, block in selection["per_regime"].items():
        table = block["controllers"]
        winners = [
            name
            for name, entry in table.items()
            if name != selection["incumbent"]
            and entry["difference_n"] < -selection["margin_n"]
            and entry["ci95_bootstrap"][1] < 0
        ]
        expected = (
            min(winners, key=lambda n: table[n]["mean_render_rms_n"]) if winners else selection["incumbent"]
        )
        assert block["base"] == expected, regime
    # the trace regime's base is chosen on its own validation table, on traces the test never replays
    assert on_disk["tuning"]["flexid_base"]["trace"] == selection["per_regime"]["trace"]["base"]
    assert selection["per_regime"]["trace"]["trials"] == TINY.validation_trials * len(TINY.tasks)
    validation_traces = selection["trace_validation_traces"]
    assert validation_traces and not set(validation_traces) & set(fit_delay.test_traces)
    assert on_disk["tuning"]["flexid_base"]["jump"] == selection["per_regime"]["all"]["base"]
    assert (
        on_disk["tuning"]["passivity_ports"]
        == min(on_disk["tuning"]["passivity_grid"], key=lambda g: g["render_rms_n"])["ports"]
    )
    # the kept checkpoint is the best validation check, and the first check is the zero correction
    # (FQI, the default trainer: checks by regression, one residual-curve row per regression)
    checks = on_disk["training"]["validation_checks"]
    assert on_disk["training"]["trainer"] == "fqi"
    assert checks[0]["iteration"] == 0 and checks[0]["updates"] == 0
    kept = min(checks, key=lambda c: c["render_rms_n"])["iteration"]
    assert on_disk["training"]["kept_checkpoint_episode"] == kept
    curve = on_disk["training"]["residual_curve"]
    assert [r["iteration"] for r in curve] == list(range(1, TINY.fqi_iterations + 1))
    assert (
        all(r["held_out_bellman_rms"] > 0 for r in curve)
        and "Bellman" in on_disk["training"]["converged_rule"]
    )
    # the policy run: the checkpoint or the last weights under the conservative rule, the lowest on validation
    grid = on_disk["training"]["advantage_threshold_grid"]
    assert [g["weights"] for g in grid] == ["checkpoint", "last"]
    best = min(grid, key=lambda g: g["render_rms_n"])
    assert on_disk["training"]["advantage_threshold"] == best["threshold"]
    assert [v["chosen"] for v in on_disk["training"]["variants"]] == [True]
    note = on_disk["findings"]["residual_note"]
    assert "constant: flexid − " in note and f"{grid[0]['render_rms_n']:.3f} N" in note
    # the trace trials take fit-delay's test traces in turn, from seeded points
    trials = on_disk["trace_trials"]["hold"]
    assert [t["trace"] for t in trials] == ["003", "036"] and trials[0]["start_s"] > 0
    # the trace regime is evaluation only: the policy trained on the synthetic regime
    curves = json.loads((tmp_path / "models" / "dqn" / "curves.json").read_text())
    assert {row["regime"] for row in curves} == {"constant"}
    assert metrics["training"]["updates"] > 0
    for name in ("model.safetensors", "config.json", "curves.json", "validation.json"):
        assert (tmp_path / "models" / "dqn" / name).is_file()
    assert (tmp_path / "plots" / "finetune_force_error.png").stat().st_size > 0
    assert (tmp_path / "plots" / "finetune_learning.png").stat().st_size > 0


def test_stage_refuses_a_missing_delay_model_and_writes_nothing(tmp_path, smoke_params):
    from pipeline.stages import finetune

    params = smoke_params.model_copy(update={"finetune": TINY})
    with pytest.raises(FlexidError, match="delay estimator"):
        finetune.run(
            params, tmp_path / "models", tmp_path / "m.json", tmp_path / "plots", tmp_path / "missing"
        )
    assert not (tmp_path / "models").exists() and not (tmp_path / "m.json").exists()


# ----------------------------------------------------------------------------------- numerics
_HASH_WEIGHTS = """
import hashlib, sys
if sys.argv[1] == "pinned":
    from pipeline.rl import numerics
    numerics.pin()
import torch
from pipeline.rl import dqn
OBS_DIM = int(sys.argv[2])
torch.set_num_threads(1)
torch.manual_seed(0)
agent = dqn.BranchingDQN(OBS_DIM, 7, 5, (64, 64), lr=1e-3, gamma=0.95, target_every=10, seed=0)
g = torch.Generator().manual_seed(1)
for _ in range(20):  # updates on seeded batches of the stage's shape: every product the training makes
    batch = {"obs": torch.randn(64, OBS_DIM, generator=g, dtype=torch.float64),
             "next_obs": torch.randn(64, OBS_DIM, generator=g, dtype=torch.float64),
             "action": torch.randint(0, 5, (64, 7), generator=g), "reward": -torch.rand(64, generator=g,
             dtype=torch.float64), "done": torch.zeros(64, dtype=torch.float64)}
    agent.update(batch)
digest = hashlib.sha256()
for name, value in sorted(agent.online.state_dict().items()):
    digest.update(value.numpy().tobytes())
print(agent.updates, digest.hexdigest())
"""


def _weights_digest(mode: str, mkl_instructions: str | None) -> str:
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k not in ("MKL_CBWR", "ATEN_CPU_CAPABILITY")}
    env.pop("MKL_ENABLE_INSTRUCTIONS", None)
    if mkl_instructions is not None:
        env["MKL_ENABLE_INSTRUCTIONS"] = mkl_instructions  # what a CPU without the wider units gets
    done = subprocess.run(
        [sys.executable, "-c", _HASH_WEIGHTS, mode, str(OBS_DIM)],
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    updates, digest = done.stdout.split()
    assert int(updates) == 20
    return digest


def test_pinned_numerics_train_the_same_weights_whatever_simd_the_cpu_offers():
    # another CPU, simulated: MKL held to AVX2 on this machine. Pinned (pipeline.rl.numerics), the weights
    # are the same bytes
    assert _weights_digest("pinned", None) == _weights_digest("pinned", "AVX2")
    with open("/proc/cpuinfo") as cpuinfo:
        wide = "avx512f" in cpuinfo.read()
    if wide:  # ... and unpinned they are not (so the check above is not vacuous on this machine)
        assert _weights_digest("free", None) != _weights_digest("free", "AVX2")
