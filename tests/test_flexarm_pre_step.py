"""The arm's pre-step set-point table (issue 26) gives the tip of the set-point interpolating pre-step bit
for bit, and the simulate section's two Newton tolerances act on the solves they name."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.bench import simulate as bench_simulate
from pipeline.params import ExcitationParams, effective_rig
from pipeline.sim import flexarm, raw_episode, trajectories

pytestmark = pytest.mark.slow

# every array of a SimResult that the solve produces (wall and CPU times aside): the bench's list, and the
# command as given
SOLVED = ("command_rad", *bench_simulate.SOLVED_ARRAYS)
# delays that fall between two 2 ms solver steps and between two 10 ms command samples, so every set-point
# is an interpolation with a weight other than 0 or 1
DELAYS_S = np.array([0.003, 0.0105, 0.047])


@pytest.fixture(scope="module")
def short_episode(default_params):
    """0.6 s of a smooth random excitation (300 steps of 2 ms): the command moves from the first step."""
    sim, rig = default_params.simulate, effective_rig(default_params)
    excitation = ExcitationParams(
        duration_s=0.6, bandwidth_hz=2.0, amplitude_rad=[0.2, 0.15, 0.2], settle_s=0.1
    )
    trajectory = trajectories.excitation(
        rig, sim.circle, excitation, sim.sensors.command_rate_hz, np.random.default_rng(3), "short"
    )
    return rig, sim, trajectory


def _run(short_episode, monkeypatch, path: str) -> tuple[flexarm.SimResult, int]:
    """One solve by `path`, and how many times the set-point interpolation ran during it."""
    rig, sim, trajectory = short_episode
    calls = [0]
    interpolate = flexarm.held_command

    def counted(*args):
        calls[0] += 1
        return interpolate(*args)

    monkeypatch.setattr(flexarm, "held_command", counted)
    result = flexarm.simulate_episode(rig, trajectory, sim.step_s, DELAYS_S, pre_step_path=path)
    monkeypatch.setattr(flexarm, "held_command", interpolate)
    return result, calls[0]


def _assert_identical(a: flexarm.SimResult, b: flexarm.SimResult) -> None:
    for name in SOLVED:
        assert np.array_equal(getattr(a, name), getattr(b, name)), f"{name} differs"


def test_the_table_gives_the_interpolating_pre_steps_tip_bit_for_bit(short_episode, monkeypatch):
    interpolated, interpolations = _run(short_episode, monkeypatch, "interpolate")
    tabled, table_interpolations = _run(short_episode, monkeypatch, "table")
    _assert_identical(interpolated, tabled)
    steps = tabled.steps
    assert steps == 300
    assert interpolations == steps + 2  # one per step, then the two recorded command columns
    # the table is built once and every step finds its row: no step fell back to interpolating
    assert table_interpolations == 3
    # the delays really moved the servos' set-points (else the comparison would prove little)
    assert np.max(np.abs(tabled.command_applied_rad - tabled.command_rad)) > 1e-4


def test_the_table_predicts_the_times_exudyn_passes(short_episode):
    _, sim, trajectory = short_episode
    times = flexarm.solver_step_times_s(sim.step_s, trajectory.duration_s)
    accumulated, t = [], 0.0
    for _ in range(len(times)):
        t += sim.step_s
        accumulated.append(t)
    accumulated[-1] = trajectory.duration_s
    assert times.tolist() == accumulated  # t += h, to the last bit, and the end time exactly
    assert not np.array_equal(times, np.arange(1, len(times) + 1) * sim.step_s)  # which k·h is not


def test_a_table_for_other_times_is_never_used(short_episode, monkeypatch):
    """Rows computed for times the integrator does not pass (here 0.3 steps late) are skipped: each step
    interpolates its own set-point, so the tip stays the interpolating pre-step's."""
    interpolated, _ = _run(short_episode, monkeypatch, "interpolate")
    exact_times = flexarm.solver_step_times_s
    monkeypatch.setattr(flexarm, "solver_step_times_s", lambda h, end: exact_times(h, end) + 0.3 * h)
    tabled, table_interpolations = _run(short_episode, monkeypatch, "table")
    _assert_identical(interpolated, tabled)
    assert table_interpolations == 3 + tabled.steps


def test_the_static_and_dynamic_tolerances_act_on_their_own_solves(short_episode):
    rig, sim, trajectory = short_episode
    reference = flexarm.simulate_episode(rig, trajectory, sim.step_s, DELAYS_S)
    loose_dynamic = flexarm.simulate_episode(rig, trajectory, sim.step_s, DELAYS_S, tolerance=1e-3)
    # the gravity equilibrium is untouched by the dynamic tolerance; the tip moves, by far less than a mm
    assert np.array_equal(loose_dynamic.static_tip_displacement_m, reference.static_tip_displacement_m)
    tip_difference_m = np.max(np.linalg.norm(loose_dynamic.tip_position_m - reference.tip_position_m, axis=1))
    assert 1e-9 < tip_difference_m < 1e-5
    # and the stage's path (raw_episode.run_rig) reads the static tolerance from simulate.static_newton_tolerance
    loose_static = sim.model_copy(
        update={"static_newton_tolerance": 1e-3, "joint_delay_s": DELAYS_S.tolist()}
    )
    result, _ = raw_episode.run_rig(rig, loose_static, trajectory, np.random.default_rng(0))
    static_difference_m = np.max(
        np.abs(result.static_tip_displacement_m - reference.static_tip_displacement_m)
    )
    assert static_difference_m > 1e-7
    assert np.max(np.linalg.norm(result.tip_position_m - reference.tip_position_m, axis=1)) > 1e-7
