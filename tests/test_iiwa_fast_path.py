"""The iiwa and teleop fast path (issue 26) against the arithmetic it replaced, bit for bit.

The fast path computes the flange's position and Jacobian in one pinocchio pass, solves the IK's 3×3 system
through LAPACK without np.linalg's wrapper, shares the rnea feedforward between a control period's physics
steps and leaves out terms that add ±0. None of that may change a bit: teleop-sim's metrics, datasets/teleop
and the finetune stage's trials rest on these trajectories.

`tests/fixtures/iiwa_teleop_trajectory.npz` holds the SHA-256 of each of `recorded_trajectories()`'s arrays
(and every 10th row, to say how far a failing run is off) as main@b8dfc43's code (before
the fast path) computed it, on this project's x86-64 machine: two worlds (the recording operator on the
contour under the variable regime; the benchmark operator pressing and turning the block under bursts, the
block's torsion on) and a finetune trial (the learned residual over the echo-aligned Smith predictor with the
robot-side force loop: the predictor's own robot model, the nominal Jacobian, nonzero gated corrections),
450 control periods each, contact from about 0.4 s on. Equality is exact (`assert_array_equal`): pinocchio
and numpy's float64 kernels are deterministic on one machine; a different CPU or library build may need the
fixture re-recorded from the old code, never a tolerance.
"""

from __future__ import annotations

import hashlib
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from pipeline.delay.baselines import LastObserved
from pipeline.rl import env as env_module
from pipeline.sim import iiwa, teleop

FIXTURE = Path(__file__).parent / "fixtures" / "iiwa_teleop_trajectory.npz"
PERIODS = 450  # 0.9 s: the approach and half a second in contact


def recorded_trajectories(periods: int = PERIODS) -> dict[str, np.ndarray]:
    """Per control period: the robot's q (rad), its contact force (N) and the step's cost; the operator's
    nominal plan; the trial's observations and rewards per decision. Only APIs the old code had, so that
    it can record them."""
    out: dict[str, np.ndarray] = {}
    worlds = {
        "contour_variable_recording": teleop.TeleopConfig(task="contour", regime="variable"),
        "press_turn_burst_benchmark": teleop.TeleopConfig(
            task="press_turn", regime="burst", operator=teleop.OperatorSettings()
        ),
    }
    for name, config in worlds.items():
        world = teleop.Teleop(config, np.random.default_rng([26, len(out)]))
        corrections = np.random.default_rng(1).uniform(-2, 2, (periods, iiwa.N_JOINTS))
        rows = []
        for k in range(periods):
            info = world.step(corrections[k], shift_s=0.02 * (k % 2))
            rows.append(np.concatenate([world.robot.q, world.robot.force_world, [info["cost"]]]))
        out[name] = np.array(rows)
        out[f"{name}_plan"] = world.nominal_q[: periods + 1]
    config = teleop.TeleopConfig(task="hold", regime="variable", operator=teleop.OperatorSettings())
    trial = env_module.FinetuneEnv(
        config,
        LastObserved(),
        controller="flexid",
        base="smith_echo_force",
        force_gains=env_module.ForceGains(8.0, 30.0),
    )
    observation, _ = trial.reset(seed=26)
    actions = np.random.default_rng(2).integers(0, 5, (periods // trial.action_every, iiwa.N_JOINTS))
    rows = [np.concatenate([observation, [0.0]])]
    for action in actions:
        observation, reward, *_ = trial.step(action)
        rows.append(np.concatenate([observation, [reward]]))
    out["hold_variable_flexid_over_smith_echo_force"] = np.array(rows)
    return out


def digest(array: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(array, dtype=np.float64).tobytes()).hexdigest()


def fixture_of(trajectories: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """What the fixture stores of them: each array's digest and its every 10th row."""
    out = {}
    for name, array in trajectories.items():
        out[f"{name}.sha256"] = np.array(digest(array))
        out[f"{name}.rows"] = array[::10]
    return out


def test_the_worlds_and_a_trial_repeat_the_recorded_trajectories_bit_for_bit():
    recorded = np.load(FIXTURE)
    now = recorded_trajectories()
    assert sorted(fixture_of(now)) == sorted(recorded.files)
    for name, array in now.items():
        # the sampled rows first: a failure then says how far off, the digest checks every row
        np.testing.assert_array_equal(array[::10], recorded[f"{name}.rows"], err_msg=name)
        assert digest(array) == str(recorded[f"{name}.sha256"]), name
    # the recording is in contact (else the contact arithmetic would go unchecked)
    force = recorded["press_turn_burst_benchmark.rows"][:, 7:10]
    assert np.abs(force).max() > 1.0


def textbook_inverse_kinematics(robot: iiwa.Iiwa, target_m, q0, iterations: int) -> np.ndarray:
    """The IK as it was written before issue 26: forward kinematics and the Jacobian as two pinocchio
    calls, np.linalg.norm, np.linalg.solve and np.eye per iteration."""
    q = np.array(q0, dtype=float)
    for _ in range(iterations):
        error = target_m - robot.flange_pose(q).translation
        if np.linalg.norm(error) < 1e-6:
            break
        jac = robot.jacobian(q)[:3]
        q = q + jac.T @ np.linalg.solve(jac @ jac.T + 1e-4 * np.eye(3), error)
    return q


def test_one_kinematic_pass_gives_the_pose_and_the_jacobian_of_two():
    robot = iiwa.Iiwa()
    rng = np.random.default_rng(0)
    for _ in range(200):
        q = rng.uniform(-2.5, 2.5, iiwa.N_JOINTS)
        position, jac = robot.pose_and_jacobian(q)
        position = position.copy()  # pinocchio's own vector: the next call overwrites it
        np.testing.assert_array_equal(position, robot.flange_pose(q).translation)
        np.testing.assert_array_equal(jac, robot.jacobian(q))


@pytest.mark.parametrize("task", teleop.TASKS)
def test_the_ik_follows_the_textbook_iteration_bit_for_bit(task):
    robot = iiwa.Iiwa()
    path, _ = teleop.task_path(task, 1.0, teleop.CONTROL_HZ, teleop.start_position(task))
    fast = slow = textbook_inverse_kinematics(robot, path[0], teleop.Q_HOME, 300)
    np.testing.assert_array_equal(robot.inverse_kinematics(path[0], teleop.Q_HOME, 300), fast)
    for target in path[1:] + np.random.default_rng(1).normal(0, 0.01, path[1:].shape):
        fast = robot.inverse_kinematics(target, fast, iterations=4)
        slow = textbook_inverse_kinematics(robot, target, slow, 4)
        np.testing.assert_array_equal(fast, slow)


def test_the_revolute_integration_is_pinocchios_bit_for_bit():
    robot = iiwa.Iiwa()
    rng = np.random.default_rng(2)
    for _ in range(200):
        q, step_rad = rng.uniform(-3, 3, iiwa.N_JOINTS), rng.uniform(-1e-2, 1e-2, iiwa.N_JOINTS)
        np.testing.assert_array_equal(q + step_rad, robot.pin.integrate(robot.model, q, step_rad))


def test_the_world_still_refuses_a_correction_beyond_the_gate_beside_a_nan():
    """The step's checks moved from np.any(|x| > a) to one reduction; a NaN must not hide the joint that is
    beyond the gate (np.maximum.reduce would return NaN and pass it)."""
    world = teleop.Teleop(teleop.TeleopConfig(duration_s=0.2), np.random.default_rng(0))
    correction = np.zeros(iiwa.N_JOINTS)
    correction[:2] = np.nan, 2.5
    with pytest.raises(ValueError, match="beyond"):
        world.step(correction)
    with pytest.raises(ValueError, match="robot-side"):
        world.step(np.zeros(iiwa.N_JOINTS), robot_torque_nm=correction)


def test_episodes_of_a_task_and_length_share_one_read_only_plan_equal_to_a_fresh_one():
    config = teleop.TeleopConfig(task="hold", duration_s=0.4)
    first = teleop.Teleop(config, np.random.default_rng(0))
    second = teleop.Teleop(config, np.random.default_rng(1))  # another robot, the same nominal plan
    assert second.nominal_q is first.nominal_q and not first.nominal_q.flags.writeable
    fresh = teleop.Operator(iiwa.Iiwa(), "hold", 0.4, iiwa.WALL).plan()
    np.testing.assert_array_equal(first.nominal_q, fresh)
    longer = teleop.Teleop(replace(config, duration_s=0.5), np.random.default_rng(0))
    assert len(longer.nominal_q) == len(first.nominal_q) + 50


def test_the_bench_times_every_case_against_aba_and_checks_the_ik_equal(tmp_path):
    from pipeline.bench import teleop as bench_teleop

    results = bench_teleop.main(steps=60, model_dir=None, out_dir=tmp_path, repeat=1)
    cases = results["environment"]["cases"]
    assert set(cases) == {"teleop_sim", "trial_no_comp", "trial_smith_echo", "trial_flexid"}
    for case in cases.values():
        # a period is two physics steps at least: each more than one aba call's worth, never thousands
        assert 2 < case["aba_calls_per_period"] < 2000
        assert case["aba_calls_per_physics_step"] * case["physics_steps_per_period"] == pytest.approx(
            case["aba_calls_per_period"]
        )
    # the Smith predictor runs a second robot: its period costs more than the world's alone
    assert cases["trial_smith_echo"]["aba_calls_per_period"] > cases["trial_no_comp"]["aba_calls_per_period"]
    assert results["ik"]["equal"] is True and results["ik"]["textbook_over_flexid"] > 1.0
    assert (tmp_path / "teleop.json").is_file()
