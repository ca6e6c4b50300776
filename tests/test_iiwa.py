"""The iiwa 7 R800 model, the network channel and the teleoperation environment."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.delay import network
from pipeline.sim import iiwa, teleop

DRAKE_MASSES_KG = [2.7025, 2.7258, 3.175, 2.73, 1.69, 1.8, 0.4]  # links 1-7 of Drake's iiwa7 description


def test_urdf_masses_lengths_and_limits():
    robot = iiwa.Iiwa()
    model = robot.model
    assert model.nq == 7
    np.testing.assert_allclose([model.inertias[i].mass for i in range(1, 8)], DRAKE_MASSES_KG)
    # at zero angles the arm stands straight up: shoulder (J2) 0.34 m, elbow (J4) 0.74 m, wrist (J6) 1.14 m,
    # flange 1.266 m: the iiwa 7 R800's 0.34 / 0.40 / 0.40 / 0.126 m link lengths
    robot.pin.forwardKinematics(model, robot.data, np.zeros(7))
    heights = [robot.data.oMi[j].translation[2] for j in (2, 4, 6)]
    np.testing.assert_allclose(heights, [0.3405, 0.74, 1.1395], atol=1e-4)
    np.testing.assert_allclose(robot.flange_pose(np.zeros(7)).translation, [0, 0, 1.266], atol=1e-4)
    np.testing.assert_allclose(model.effortLimit, [176, 176, 110, 110, 110, 40, 40])


def test_mass_matrix_positive_definite_and_rnea_inverts_aba():
    robot = iiwa.Iiwa()
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.uniform(-2, 2, 7)
        qd = rng.uniform(-1, 1, 7)
        tau = rng.uniform(-20, 20, 7)
        assert np.all(np.linalg.eigvalsh(robot.mass_matrix(q)) > 0)
        qdd = robot.pin.aba(robot.model, robot.data, q, qd, tau)
        np.testing.assert_allclose(robot.inverse_dynamics(q, qd, qdd), tau, atol=1e-8)


def test_domain_randomisation_is_seeded_and_bounded():
    a = iiwa.Iiwa(np.random.default_rng(3), 0.1)
    b = iiwa.Iiwa(np.random.default_rng(3), 0.1)
    c = iiwa.Iiwa(np.random.default_rng(4), 0.1)
    np.testing.assert_array_equal(a.scale["mass"], b.scale["mass"])
    assert not np.array_equal(a.scale["mass"], c.scale["mass"])
    assert np.all(np.abs(a.scale["mass"] - 1) <= 0.1) and np.all(np.abs(a.scale["friction"] - 1) <= 0.1)
    masses = np.array([a.model.inertias[i].mass for i in range(1, 8)])
    np.testing.assert_allclose(masses / DRAKE_MASSES_KG, a.scale["mass"])


def test_gravity_compensation_holds_still_and_contact_pushes_back():
    robot = iiwa.Iiwa()
    robot.q = teleop.Q_HOME.copy()
    for _ in range(500):  # 0.5 s on gravity compensation alone: friction aside, nothing moves
        robot.step(robot.inverse_dynamics(robot.q, np.zeros(7), np.zeros(7)))
    assert np.max(np.abs(robot.q - teleop.Q_HOME)) < 1e-3
    wall = iiwa.Iiwa(contact=iiwa.WALL)
    wall.q = wall.inverse_kinematics(np.array([0.601, 0.0, 0.55]), teleop.Q_HOME, 300)  # 1 mm into the wall
    force, _ = wall.contact_wrench()
    assert force == pytest.approx(np.array([-5.0, 0.0, 0.0]), abs=0.05)  # k = 5000 N/m, along the normal


@pytest.mark.parametrize("regime", network.SYNTHETIC_REGIMES)
def test_delay_regimes(regime):
    d = network.delay_trace(regime, 600.0, 0.002, np.random.default_rng(1))
    if regime == "constant":
        assert np.all(d == 0.05)
    elif regime == "variable":
        # OU around 110 ms, σ 10 ms, τ 0.7 s: over 600 s (~860 correlation times) the mean is within
        # 3 standard errors (σ·sqrt(2τ/T) ≈ 0.5 ms) and the lag-τ correlation near e^(−1)
        assert np.mean(d) == pytest.approx(0.11, abs=0.0015)
        assert np.std(d) == pytest.approx(0.01, rel=0.1)
        lag = int(0.7 / 0.002)
        assert np.corrcoef(d[:-lag], d[lag:])[0, 1] == pytest.approx(np.exp(-1), abs=0.08)
        # the point of the chosen σ and τ: a FIFO path of 2 ms packets reorders under 1 %
        assert network.reorder_fraction(d, 0.002) < 0.01
    else:
        assert set(np.unique(d)) == {0.01, 0.3}
        switches = np.count_nonzero(np.diff(d))
        assert 200 < switches < 1200  # spells of 0.3-1.5 s over ten minutes


def test_channel_loss_reordering_and_newest_packet():
    rng = np.random.default_rng(2)
    d = np.where(np.arange(1000) < 500, 0.3, 0.01)  # the delay drops: later packets overtake earlier ones
    channel = network.Channel(d, 0.002, loss=0.1, rng=rng)
    received = []
    for k in range(1000):
        channel.send(k * 0.002, k)
        packet = channel.receive(k * 0.002)
        if packet is not None:
            received.append(packet.send_s)
    assert channel.lost == pytest.approx(100, abs=35)
    assert channel.reordered > 0
    assert np.all(np.diff(received) >= 0)  # the receiver only ever moves to newer commands


def test_environment_passes_gymnasium_checks_and_steps():
    from gymnasium.utils.env_checker import check_env

    env = teleop.TeleopEnv(teleop.TeleopConfig(task="hold", regime="variable", duration_s=1.2))
    check_env(env, skip_render_check=True)
    obs, info = env.reset(seed=0)
    assert obs.shape == (25,) and 0.05 <= info["true_delay_s"] <= 0.17
    total, steps = 0.0, 0
    truncated = terminated = False
    while not (truncated or terminated):
        obs, reward, terminated, truncated, info = env.step(np.full(7, 2))  # the zero correction
        total += reward
        steps += 1
    assert steps == int(1.2 * teleop.CONTROL_HZ) and not terminated and total < 0
    # the correction is applied, through the ±2 N·m gate, and shows in the observation
    env.reset(seed=0)
    obs, *_ = env.step(np.full(7, 4))
    np.testing.assert_allclose(obs[-7:], 0.5)


def test_hold_task_reaches_the_desired_force():
    world = teleop.Teleop(
        teleop.TeleopConfig(task="hold", regime="constant", duration_s=5.0), np.random.default_rng(0)
    )
    forces = []
    for _ in range(world.steps):
        world.step(np.zeros(7))
        forces.append(np.linalg.norm(world.robot.force_world))
    assert np.mean(forces[-500:]) == pytest.approx(teleop.DESIRED_FORCE_N, abs=0.6)


def test_contour_is_3_m_at_half_a_metre_per_second():
    t = np.arange(0, 6.6 + 1e-9, 1 / teleop.CONTROL_HZ)
    path, _ = teleop.task_path("contour", 6.6, teleop.CONTROL_HZ, teleop.start_position("contour"))
    length = np.sum(np.linalg.norm(np.diff(path[:, 1:], axis=0), axis=1))
    assert length == pytest.approx(3.0, rel=0.01)
    speed = np.linalg.norm(np.diff(path[:, 1:], axis=0), axis=1) * teleop.CONTROL_HZ
    assert np.median(speed[t[1:] > 1.0]) == pytest.approx(0.5, rel=1e-3)


def test_contact_stiffness_is_the_wall_in_series_with_the_position_loop():
    # the plant of the operator's force loop (pipeline.sim.teleop.operator_gain): a target 2 mm into the
    # wall under rnea + PD settles at k_c·2 mm, k_c the wall in series with the loop's Cartesian stiffness
    robot = iiwa.Iiwa(None, 0.0, iiwa.WALL)
    q_cmd = robot.inverse_kinematics(np.array([0.602, 0.0, 0.55]), teleop.Q_HOME, 300)
    robot.q = robot.inverse_kinematics(np.array([0.59, 0.0, 0.55]), teleop.Q_HOME, 300)
    diag = np.diag(robot.mass_matrix(q_cmd))
    kp, kd = diag * 25.0**2, diag * 2 * 25.0  # the teleop world's PD at its default 25 rad/s
    for _ in range(3000):
        robot.step(
            robot.inverse_dynamics(q_cmd, np.zeros(7), np.zeros(7)) + kp * (q_cmd - robot.q) - kd * robot.qd
        )
    pressing = float(np.dot(robot.force_world, iiwa.WALL.normal))
    stiffness = teleop.contact_stiffness_n_per_m(robot, q_cmd, kp, iiwa.WALL)
    assert pressing == pytest.approx(stiffness * 0.002, rel=0.01)
    # the position loop's compliance matters: the series stiffness is well below the wall's 5 kN/m alone
    assert stiffness < 0.6 * iiwa.WALL.stiffness_n_per_m
