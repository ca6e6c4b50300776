"""Seed 000's residual DQN (issue 14): the safety gate, the branching network's per-branch double-Q targets,
the Smith predictor's exactness, the delay estimator's adapter, determinism of training, and the stage."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from pipeline.errors import FlexidError
from pipeline.nn import delay_rnn
from pipeline.params import FinetuneParams
from pipeline.rl import dqn, train
from pipeline.rl.env import OBS_DIM, FinetuneEnv
from pipeline.rl.estimator import LastObserved, load_delay_estimator
from pipeline.rl.smith import SmithPredictor
from pipeline.sim import teleop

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


# ----------------------------------------------------------------------------------- the Smith predictor
def _perceived(config: teleop.TeleopConfig, smith_round_trip_s: float | None) -> np.ndarray:
    world = teleop.Teleop(config, np.random.default_rng(1))
    if smith_round_trip_s is not None:
        world.smith = SmithPredictor(world)
        world.smith.round_trip_s = smith_round_trip_s
    out = []
    for _ in range(world.steps):
        world.step(np.zeros(7))
        out.append(world.perceived_force.copy())
    return np.array(out)


def test_smith_predictor_reproduces_the_undelayed_response_with_an_exact_model_and_delay():
    # nominal robot (the model is exact), constant 50 ms each way, no loss (the delay is exact)
    config = teleop.TeleopConfig(task="hold", regime="constant", duration_s=1.2, loss=0.0, randomise=0.0)
    floor = _perceived(replace(config, zero_delay=True), None)
    assert np.max(np.linalg.norm(floor, axis=1)) > 2.0  # the contact happened
    exact = _perceived(config, 0.1)  # the round trip: 50 ms each way
    np.testing.assert_allclose(exact, floor, rtol=0, atol=1e-9)
    # the effect it removes is of newtons: without the predictor, or with a 10 ms wrong delay, it is not exact
    assert np.max(np.abs(_perceived(config, None) - floor)) > 0.5
    assert np.max(np.abs(_perceived(config, 0.09) - floor)) > 0.1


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
        agent, curves = train.train(TINY, seed, LastObserved())
        assert agent.updates > 0 and len(curves) == 3
        return agent.online.state_dict()

    first, again, other = weights(0), weights(0), weights(1)
    assert all(torch.equal(first[k], again[k]) for k in first)
    assert not all(torch.equal(first[k], other[k]) for k in first)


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


# ----------------------------------------------------------------------------------- the stage
def test_stage_writes_the_policy_the_table_and_the_plots(tmp_path, smoke_params):
    from pipeline.stages import finetune

    _write_gru(tmp_path / "delay_rnn")
    params = smoke_params.model_copy(update={"finetune": TINY})
    metrics = finetune.run(
        params, tmp_path / "models", tmp_path / "finetune.json", tmp_path / "plots", tmp_path / "delay_rnn"
    )
    on_disk = json.loads((tmp_path / "finetune.json").read_text())
    assert on_disk["controllers"] == ["no_comp", "smith", "shifted_ff", "flexid", "floor"]
    cell = on_disk["cells"]["constant"]["hold"]
    for name, summary in cell["controllers"].items():
        low, high = summary["force_rms_n"]["ci95"]
        assert low <= summary["force_rms_n"]["mean"] <= high, name
        assert summary["energy_nm2s"]["mean"] > 0
    assert set(cell["gap_closed"]["force_rms_n"]) == {"smith", "shifted_ff", "flexid"}
    assert cell["flexid_vs_smith"]["n"] == TINY.trials
    for metric in ("force_rms_n", "force_rms_contact_n"):
        assert on_disk["flexid_vs_smith"]["constant"][metric]["flexid_beats_smith"] in (True, False)
    assert metrics["training"]["updates"] > 0
    for name in ("model.safetensors", "config.json", "curves.json"):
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
