"""Rigid kinematics and the commanded trajectories."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.errors import FlexidError
from pipeline.params import effective_rig
from pipeline.sim import kinematics, trajectories

LENGTHS = (0.44, 0.44)
HEIGHT = 0.5


def test_inverse_undoes_forward():
    rng = np.random.default_rng(3)
    q = np.column_stack([rng.uniform(-1, 1, 200), rng.uniform(0.2, 1.4, 200), rng.uniform(-2.5, -0.2, 200)])
    tip = kinematics.forward(q, LENGTHS, HEIGHT)
    np.testing.assert_allclose(kinematics.inverse(tip, LENGTHS, HEIGHT), q, atol=1e-9)


def test_known_pose():
    # link 1 straight up, link 2 horizontal: tip at (0.44, 0, 0.5 + 0.44)
    tip = kinematics.forward(np.array([0.0, np.pi / 2, -np.pi / 2]), LENGTHS, HEIGHT)
    np.testing.assert_allclose(tip, [0.44, 0.0, 0.94], atol=1e-12)


def test_unreachable_target_is_refused():
    with pytest.raises(FlexidError, match="out of reach"):
        kinematics.inverse(np.array([1.2, 0.0, 0.5]), LENGTHS, HEIGHT)


def test_circle_command_traces_the_seed_circle(default_params):
    sim, rig = default_params.simulate, effective_rig(default_params)
    traj = trajectories.circle(rig, sim.circle, 100.0)
    tip = kinematics.forward(traj.command_rad, LENGTHS, rig.shoulder_height_m)
    np.testing.assert_allclose(tip, traj.tip_target_m, atol=1e-9)
    yz = tip[:, 1:] - np.array(sim.circle.centre_yz_m)
    np.testing.assert_allclose(np.hypot(yz[:, 0], yz[:, 1]), 0.15, atol=1e-9)
    # every joint moves along the circle, and the phase covers exactly the revolutions asked for
    assert np.all(np.ptp(traj.command_rad, axis=0) > 0.1)
    phase = trajectories.circle_phase(traj.time_s, sim.circle)
    assert phase[-1] == pytest.approx(2 * np.pi * sim.circle.revolutions)
    assert np.all(np.diff(phase) >= -1e-12)


def test_excitation_is_band_limited_and_bounded(default_params):
    sim, rig = default_params.simulate, effective_rig(default_params)
    rng = np.random.default_rng(0)
    traj = trajectories.excitation(rig, sim.circle, sim.excitation, 100.0, rng, "random_00")
    centre = trajectories.centre_pose(rig, sim.circle)
    excursion = np.max(np.abs(traj.command_rad - centre), axis=0)
    np.testing.assert_allclose(excursion, sim.excitation.amplitude_rad, rtol=1e-9)
    np.testing.assert_allclose(traj.command_rad[0], centre, atol=1e-12)
    spectrum = np.abs(np.fft.rfft(traj.command_rad - traj.command_rad.mean(axis=0), axis=0)) ** 2
    freqs = np.fft.rfftfreq(len(traj.time_s), 0.01)
    above = spectrum[freqs > 3 * sim.excitation.bandwidth_hz].sum() / spectrum.sum()
    assert above < 1e-3
    again = trajectories.excitation(rig, sim.circle, sim.excitation, 100.0, np.random.default_rng(0), "x")
    np.testing.assert_array_equal(again.command_rad, traj.command_rad)
