"""The stages' independent items on Ray (issue 17): simulate's episodes and finetune's evaluation trials give
byte-identical outputs with one (serial) and two workers, the policy and the delay estimator travel to the
tasks as data and come back bit for bit, and bad input met inside a Ray task fails with the error it gives
serially."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from pipeline import parallel
from pipeline.errors import IngestError, ParamsError
from pipeline.params import FinetuneParams, parse_params
from pipeline.rl import dqn, evaluate
from pipeline.rl.env import CONTROLLERS, OBS_DIM
from pipeline.rl.estimator import EstimatorSpec, LastObserved, load_delay_estimator
from pipeline.sim import iiwa, teleop
from pipeline.stages import simulate
from tests.conftest import SHARED, with_updates
from tests.test_finetune import _write_gru

pytestmark = pytest.mark.slow
TRACES = str(SHARED / "data" / "real" / "network_rtt")


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


# ------------------------------------------------------------------------------------------- simulate
@pytest.fixture(scope="module")
def short_sim(smoke_raw):
    """Two short episodes (the circle and one excitation), about 7 s of rig time at 4 ms steps."""
    return with_updates(
        smoke_raw,
        {
            "simulate.circle.period_s": 2.0,
            "simulate.excitation.count": 1,
            "simulate.excitation.duration_s": 2.0,
        },
    )


def test_simulate_writes_the_same_bytes_with_one_and_two_workers(short_sim, ray_two_workers, tmp_path):
    params = parse_params(short_sim)
    runs = {}
    for label, workers in (("serial", parallel.SERIAL), ("ray", ray_two_workers)):
        out = tmp_path / label
        metrics = simulate.run(params, out / "raw", out / "simulate.json", out / "plots", workers)
        runs[label] = (metrics, _files(out / "raw"), (out / "simulate.json").read_bytes())
    (serial_metrics, serial_files, serial_json), (ray_metrics, ray_files, ray_json) = (
        runs["serial"],
        runs["ray"],
    )
    names = {Path(name).parent.name for name in serial_files if "/" in name}
    assert names == {"circle_00", "random_00"}
    assert sorted(serial_files) == sorted(ray_files)
    for name, content in serial_files.items():
        assert ray_files[name] == content, name  # MCAP, Motive CSV, ground truth: bit for bit
    assert ray_json == serial_json and ray_metrics == serial_metrics
    # the episodes differ from each other (each its own seed), so equal files are not a shared constant
    assert serial_files["circle_00/tracker.csv"] != serial_files["random_00/tracker.csv"]
    assert "wall" not in json.dumps(serial_metrics)  # wall times are logged, never in the metrics


def test_a_bad_gauge_position_fails_in_the_ray_task_as_it_does_serially(short_sim, ray_two_workers, tmp_path):
    # 0.5 m from the root of links 0.44 m long: only the episode's arm (built inside the task) can tell
    params = parse_params(with_updates(short_sim, {"simulate.sensors.gauge_position_from_root_m": 0.5}))
    messages = []
    for label, workers in (("serial", parallel.SERIAL), ("ray", ray_two_workers)):
        out = tmp_path / label
        with pytest.raises(ParamsError) as caught:
            simulate.run(params, out / "raw", out / "m.json", out / "plots", workers)
        messages.append(str(caught.value))
        assert not (out / "raw").exists() and not (out / "m.json").exists()  # nothing half-written
    assert messages[0] == messages[1]
    assert "simulate.sensors.gauge_position_from_root_m = 0.5 m" in messages[0] and "0.44 m" in messages[0]


# ------------------------------------------------------------------------------------------- finetune
EVAL = FinetuneParams(tasks=["hold", "contour"], regimes=["constant", "trace"], trials=2, eval_duration_s=1.1)


def _untrained_policy(seed: int = 3) -> dqn.PolicySpec:
    torch.manual_seed(seed)
    net = dqn.BranchingDuelingQNet(OBS_DIM, iiwa.N_JOINTS, len(EVAL.levels_nm), tuple(EVAL.hidden))
    return dqn.PolicySpec.of(net)


def _cases(trace: str = "036") -> list[evaluate.EvalCase]:
    return [
        evaluate.EvalCase(0, "constant", 0, "hold", 0),
        evaluate.EvalCase(0, "constant", 1, "contour", 0),
        evaluate.EvalCase(1, "trace", 0, "hold", 0, trace, 120.0),
        evaluate.EvalCase(1, "trace", 1, "contour", 0, trace, 40.0),
    ]


def test_the_policy_and_the_estimator_rebuilt_from_data_act_bit_for_bit(tmp_path):
    torch.manual_seed(1)
    net = dqn.BranchingDuelingQNet(OBS_DIM, iiwa.N_JOINTS, 5, (16, 8))
    policy = dqn.PolicySpec.of(net).build()
    obs = np.random.default_rng(0).normal(size=(50, OBS_DIM))
    actions = np.array([dqn.greedy_action(net, o) for o in obs])
    assert len({tuple(a) for a in actions}) > 1  # the observations do move the greedy action
    np.testing.assert_array_equal(np.array([policy(o) for o in obs]), actions)

    _write_gru(tmp_path / "delay_rnn")
    world_estimates = []
    for estimator in (
        load_delay_estimator(tmp_path / "delay_rnn"),
        EstimatorSpec.read(tmp_path / "delay_rnn").build(),
    ):
        world = teleop.Teleop(
            teleop.TeleopConfig(task="hold", regime="burst", duration_s=0.3),
            np.random.default_rng(4),
            estimator,
        )
        estimates = []
        for _ in range(world.steps):
            world.step(np.zeros(iiwa.N_JOINTS))
            estimates.append(world.delay_estimate_s)
        world_estimates.append(np.array(estimates))
    assert np.ptp(world_estimates[0]) > 0.01  # the burst regime moves the estimate
    np.testing.assert_array_equal(world_estimates[0], world_estimates[1])


def test_the_evaluation_trials_are_the_same_with_one_and_two_workers(tmp_path, ray_two_workers):
    _write_gru(tmp_path / "delay_rnn")
    setup = evaluate.EvalSetup(
        EVAL,
        0,
        EstimatorSpec.read(tmp_path / "delay_rnn"),
        _untrained_policy(),
        TRACES,
        ("contour", "constant", 0),
    )
    serial = evaluate.evaluate_cases(setup, _cases(), parallel.SERIAL)
    on_ray = evaluate.evaluate_cases(setup, _cases(), ray_two_workers)
    assert json.dumps([r["rows"] for r in serial]) == json.dumps([r["rows"] for r in on_ray])
    assert [r["figure"] is not None for r in on_ray] == [False, True, False, False]
    for controller in CONTROLLERS:
        a, b = serial[1]["figure"][controller], on_ray[1]["figure"][controller]
        assert a.tobytes() == b.tobytes()
    # the untrained policy acts (its corrections change the trial) and the trace case replays a real trace
    rows = serial[0]["rows"]
    assert rows["flexid"]["render_rms_n"] != rows[EVAL.residual_base]["render_rms_n"]
    assert serial[2]["rows"]["no_comp"]["render_rms_n"] != serial[0]["rows"]["no_comp"]["render_rms_n"]


def test_a_missing_trace_fails_in_the_ray_task_as_it_does_serially(tmp_path, ray_two_workers):
    nowhere = tmp_path / "no_traces"
    setup = evaluate.EvalSetup(
        EVAL, 0, LastObserved(), _untrained_policy(), str(nowhere), ("hold", "constant", 0)
    )
    messages = []
    for workers in (parallel.SERIAL, ray_two_workers):
        with pytest.raises(IngestError) as caught:
            evaluate.evaluate_cases(setup, _cases()[2:], workers)  # two trace cases: both go to Ray
        messages.append(str(caught.value))
    assert messages[0] == messages[1]
    assert str(nowhere) in messages[0] and "round-trip trace not found" in messages[0]
