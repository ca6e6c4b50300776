"""The second round of the teleop step's speed-up (issue 26) against what it replaced, exactly.

tests/test_iiwa_fast_path.py pins whole trajectories (SHA-256 of recorded runs); these check the pieces
whose equality the trajectories might not reach: the channel's heap on ties of arrival (which decide
`packets_reordered`), ndarray.dot for `@` on the Jacobian's shapes, and the vector checks on NaN and signed
zeros.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass, field

import numpy as np
import pytest

from pipeline.delay import network
from pipeline.sim import iiwa, teleop


@dataclass(order=True)
class _OldPacket:
    arrival_s: float
    send_s: float = field(compare=False)
    payload: object = field(compare=False)


class _OldChannel:
    """`network.Channel` as it was before: a heap of the packets themselves, ordered by arrival alone."""

    def __init__(self, delay_s: np.ndarray, dt_s: float, lost: np.ndarray):
        self.delay_s, self.dt_s, self.lost_mask = delay_s, dt_s, lost
        self.in_flight: list[_OldPacket] = []
        self.latest: _OldPacket | None = None
        self.sent = self.lost = self.reordered = 0

    def delay_at(self, t_s: float) -> float:
        return float(self.delay_s[min(int(t_s / self.dt_s + 1e-9), len(self.delay_s) - 1)])

    def send(self, t_s: float, payload: object) -> None:
        index = self.sent
        self.sent += 1
        if bool(self.lost_mask[min(index, len(self.lost_mask) - 1)]):
            self.lost += 1
            return
        heapq.heappush(self.in_flight, _OldPacket(t_s + self.delay_at(t_s), t_s, payload))

    def receive(self, t_s: float) -> _OldPacket | None:
        while self.in_flight and self.in_flight[0].arrival_s <= t_s + 1e-12:
            packet = heapq.heappop(self.in_flight)
            if self.latest is None or packet.send_s > self.latest.send_s:
                self.latest = packet
            else:
                self.reordered += 1
        return self.latest


@pytest.mark.parametrize("seed", range(6))
def test_the_channel_pops_ties_of_arrival_in_the_old_order_and_counts_the_same_reordering(seed):
    """Delays on a binary-exact grid (dt 0.25 s, delays multiples of it) make many packets arrive at the
    same instant, received every few ticks: the pop order among equal arrivals decides which packet is newest
    and how many count as reordered, so both channels must agree packet for packet."""
    rng = np.random.default_rng(seed)
    n, dt = 400, 0.25
    delay = 0.25 * rng.integers(0, 12, n)
    lost = rng.random(n) < 0.1
    new, old = network.Channel(delay, dt, 0.1, rng, lost=lost), _OldChannel(delay, dt, lost)
    ties = 0
    for k in range(n):
        t = k * dt
        new.send(t, k)
        old.send(t, k)
        if k % 3 == 0:
            arrived = [p for p in old.in_flight if p.arrival_s <= t + 1e-12]
            ties += len(arrived) - len({p.arrival_s for p in arrived})
            a, b = new.receive(t), old.receive(t)
            assert (a is None) == (b is None)
            if a is not None:
                assert (a.arrival_s, a.send_s, a.payload) == (b.arrival_s, b.send_s, b.payload)
        assert new.reordered == old.reordered and new.lost == old.lost
    assert ties > 20 and old.reordered > 20  # the case the tuple heap must get right did occur
    assert new.delay_at(7 * dt) == old.delay_at(7 * dt)


def test_ndarray_dot_is_matmul_bit_for_bit_on_the_jacobians_shapes():
    """iiwa's MATMUL_DOT: J·Jᵀ, Jᵀ·x, J·q̇ and the rotational rows' Jᵀ·τ, on Jacobians along random
    configurations and right-hand sides over nine decades."""
    robot = iiwa.Iiwa()
    rng = np.random.default_rng(0)
    for _ in range(2000):
        jac = robot.jacobian(rng.uniform(-2.5, 2.5, iiwa.N_JOINTS))
        x = rng.standard_normal(3) * 10 ** rng.uniform(-6, 3)
        qd = rng.standard_normal(iiwa.N_JOINTS)
        linear = jac[:3]
        np.testing.assert_array_equal(linear.dot(linear.T), linear @ linear.T)
        np.testing.assert_array_equal(linear.T.dot(x), linear.T @ x)
        np.testing.assert_array_equal(linear.dot(qd), linear @ qd)
        np.testing.assert_array_equal(jac[3:].T.dot(x), jac[3:].T @ x)
        np.testing.assert_array_equal(qd.dot(qd), qd @ qd)


def test_the_vector_checks_agree_with_numpys_any_on_nan_inf_and_signed_zeros():
    rng = np.random.default_rng(1)
    specials = np.array([np.nan, np.inf, -np.inf, 0.0, -0.0, 2.0, -2.0, 2.0 + 1e-12, np.nextafter(2.0, 3.0)])
    for _ in range(3000):
        vector = rng.choice(specials, iiwa.N_JOINTS) if rng.random() < 0.7 else rng.normal(0, 2, 7)
        assert teleop._any_beyond(vector, 2.0) == bool(np.any(np.abs(vector) > 2.0)), vector
        tau = vector.copy()
        applied = np.minimum(np.maximum(tau, -1.5), 1.5)
        assert (applied.tolist() != tau.tolist()) == bool(np.any(applied != tau)), vector
        finite = all(map(np.isfinite, vector.tolist()))
        assert finite == bool(np.all(np.isfinite(vector)))


def test_the_robot_reuses_the_predictors_feedforward_only_for_the_command_it_holds():
    """A Smith trial's world keeps the predictor's rnea of each sent command by send tick and drops those
    older than the robot's command; the kept one is the rnea the robot would compute."""
    from pipeline.delay.baselines import LastObserved
    from pipeline.rl import env as env_module

    config = teleop.TeleopConfig(task="hold", regime="variable", operator=teleop.OperatorSettings())
    trial = env_module.FinetuneEnv(config, LastObserved(), controller="smith_echo")
    trial.reset(seed=3)
    world = trial.world
    hold = np.full(iiwa.N_JOINTS, trial.zero_action)
    for _ in range(40):
        trial.step(hold)
    kept = world._sent_feedforward
    assert world.command_tick >= 0 and min(kept) >= world.command_tick and max(kept) == world.k - 1
    q_cmd, qd_cmd, qdd_cmd = teleop.shift_command(world.command, 0.0)
    np.testing.assert_array_equal(kept[world.command_tick], world.feedforward(q_cmd, qd_cmd, qdd_cmd))
    assert len(kept) < 200  # bounded by the commands in flight, not the episode


def test_the_sliding_delay_bound_is_the_windows_maximum_every_tick():
    from pipeline.delay.baselines import LastObserved
    from pipeline.rl import env as env_module

    config = teleop.TeleopConfig(
        task="hold", regime="burst", duration_s=2.0, operator=teleop.OperatorSettings()
    )
    trial = env_module.FinetuneEnv(config, LastObserved(), controller="no_comp", action_every=1)
    trial.reset(seed=5)
    hold = np.full(iiwa.N_JOINTS, trial.zero_action)
    window = env_module.BOUND_WINDOW_TICKS
    bounds = set()
    done = False
    while not done:
        *_, terminated, truncated, _ = trial.step(hold)
        done = terminated or truncated
        assert trial._bound_s() == max(trial.round_trips_s[-window:], default=0.0)
        bounds.add(trial._bound_s())
    assert len(trial.round_trips_s) > 2 * window and len(bounds) > 3  # the window slid past spells


def test_the_world_flags_saturation_exactly_when_a_limit_cuts_a_torque():
    world = teleop.Teleop(teleop.TeleopConfig(duration_s=0.2), np.random.default_rng(0))
    zero = np.zeros(iiwa.N_JOINTS)
    for _ in range(20):
        world.step(zero)
    assert not world.saturated  # the recording operator's approach stays well inside the iiwa's limits
    world.robot.tau_max = np.full(iiwa.N_JOINTS, 1e-3)
    world.robot.tau_min = -world.robot.tau_max
    world.step(zero)
    assert world.saturated
    assert np.all(np.abs(world.applied) <= 1e-3)


def test_the_held_flange_translation_follows_every_kinematic_call():
    robot = iiwa.Iiwa()
    held = robot.pose_and_jacobian(np.zeros(iiwa.N_JOINTS))[0]
    rng = np.random.default_rng(4)
    for _ in range(50):
        q = rng.uniform(-2.5, 2.5, iiwa.N_JOINTS)
        robot.jacobian(q)  # any kinematic pass on the robot's data rewrites the held view in place
        np.testing.assert_array_equal(held, robot.flange_pose(q).translation)
        assert robot.pose_and_jacobian(q)[0] is held
