"""Tests that fail when the simulated rig's physics is wrong."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline.errors import PhysicsError
from pipeline.params import CircleParams, ExcitationParams, effective_rig, parse_params
from pipeline.sim import analysis, flexarm, sensors, trajectories
from tests.conftest import with_updates

pytestmark = pytest.mark.slow


hand_sag_m = analysis.hand_static_sag_m


def test_static_sag_matches_hand_calculation(default_params):
    rig = effective_rig(default_params)
    arm = flexarm.FlexArm(rig, np.array([0.0, math.pi / 2, -math.pi / 2]))
    displacement = arm.solve_static()
    expected = hand_sag_m(rig)
    assert expected > 0.005  # the check means something only if the sag is well above solver noise
    assert -displacement[2] == pytest.approx(expected, rel=0.02)
    assert abs(displacement[1]) < 1e-9  # nothing pushes the arm out of its plane


def test_softer_link_sags_more(default_params, default_raw):
    soft = effective_rig(parse_params(with_updates(default_raw, {"rig.links.1.radius_m": 0.003})))
    default_rig = effective_rig(default_params)
    q0 = np.array([0.0, math.pi / 2, -math.pi / 2])
    sag_default = -flexarm.FlexArm(default_rig, q0).solve_static()[2]
    sag_soft = -flexarm.FlexArm(soft, q0).solve_static()[2]
    assert sag_soft == pytest.approx(hand_sag_m(soft), rel=0.03)
    # the extra sag is the thinner beam's own bending: compare the difference, not just the totals
    extra = hand_sag_m(soft) - hand_sag_m(default_rig)
    assert extra > 0.002
    assert sag_soft - sag_default == pytest.approx(extra, rel=0.05)


def test_seed_table1_values_are_refused_with_the_reason(default_raw):
    rig = effective_rig(parse_params(with_updates(default_raw, {"simulate.rig_preset": "seed_table1"})))
    with pytest.raises(PhysicsError) as caught:
        flexarm.check_physical(rig)
    message = str(caught.value)
    assert "collapses" in message
    assert "simulate.rig.joints.drive_stiffness_nm_per_rad[1]" in message
    assert "simulate.rig.joints.drive_stiffness_nm_per_rad[2]" in message
    assert "rig.links[0].radius_m" in message
    assert "drive_stiffness_nm_per_rad[0]" not in message  # 23 N·m/rad about the vertical holds (softly)


def test_seed_table1_arm_really_collapses_in_the_solver(default_raw, monkeypatch):
    """Without the up-front check the static solve itself finds the collapse (or fails): same refusal."""
    params = parse_params(with_updates(default_raw, {"simulate.rig_preset": "seed_table1"}))
    sim, rig = params.simulate, effective_rig(params)
    monkeypatch.setattr(flexarm, "check_physical", lambda *args, **kwargs: [])
    q0 = trajectories.centre_pose(rig, sim.circle)
    with pytest.raises((PhysicsError, flexarm.SimulationError)):
        flexarm.FlexArm(rig, q0).solve_static()


def _short_circle(sim, period_s=5.0):
    return CircleParams(
        **{**sim.circle.model_dump(), "period_s": period_s, "revolutions": 1.5, "settle_s": 0.5}
    )


@pytest.mark.parametrize("kv", [3.45, 6.0])
def test_tip_lags_the_target_by_about_one_over_kv(default_raw, kv):
    raw = with_updates(default_raw, {"simulate.rig.joints.position_gain_per_s": [kv, kv, kv]})
    params = parse_params(raw)
    sim, rig = params.simulate, effective_rig(params)
    traj = trajectories.circle(rig, _short_circle(sim), 100.0)
    result = flexarm.simulate_episode(rig, traj, sim.step_s, [0, 0, 0])
    target = np.stack([np.interp(result.time_s, traj.time_s, traj.tip_target_m[:, k]) for k in range(3)], 1)
    lag = analysis.response_lag_s(result.time_s, target[:, 1:], result.tip_position_m[:, 1:])
    # a first-order lag of time constant 1/Kv delays a sine of frequency w by atan(w/Kv)/w (≈ 1/Kv)
    omega = 2 * math.pi / 5.0
    assert lag == pytest.approx(math.atan(omega / kv) / omega, rel=0.06)
    assert lag == pytest.approx(1 / kv, rel=0.12)


def test_joint_delay_shifts_the_measured_response(default_params):
    """Encoders (100 Hz, quantised) of a run with delays d match the undelayed run shifted by d."""
    sim, rig = default_params.simulate, effective_rig(default_params)
    excitation = ExcitationParams(
        duration_s=6.0, bandwidth_hz=1.0, amplitude_rad=[0.2, 0.15, 0.2], settle_s=0.5
    )
    traj = trajectories.excitation(rig, sim.circle, excitation, 100.0, np.random.default_rng(7), "random")
    delays = np.array([0.013, 0.047, 0.1])
    streams = []
    for d in (np.zeros(3), delays):
        result = flexarm.simulate_episode(rig, traj, sim.step_s, d)
        streams.append(sensors.sample_rig(result, rig, sim.sensors, np.random.default_rng(0)).encoders)
    base, delayed = streams
    sample_s = 1 / sim.sensors.encoder_rate_hz
    for j in range(3):
        shift = analysis.response_lag_s(
            base.time_s, base.values[:, j], delayed.values[:, j], max_lag_s=0.3, trim_s=0.5
        )
        assert abs(shift - delays[j]) <= sample_s / 4, (
            f"joint {j + 1}: shift {shift:.4f} s, injected {delays[j]} s"
        )
