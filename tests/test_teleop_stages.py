"""teleop-sim writes a LeRobot dataset that loads offline, with the station's view of the link; fit-delay
makes every choice on validation sessions (a test proves it never reads the test ones), trains the GRU over
several seeds and scores everything on held-out sessions and a held-out real trace, with block-bootstrap
intervals, the bound or reference predictor, and the conformal upper bound's coverage."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline.fsutil import round_significant
from pipeline.lerobot_io import reader
from pipeline.params import parse_params
from pipeline.stages import fit_delay, teleop_sim

from .conftest import SHARED, with_updates

pytestmark = pytest.mark.slow
TRACES = str(SHARED / "data" / "real" / "network_rtt")


@pytest.fixture(scope="module")
def teleop_run(tmp_path_factory, smoke_raw):
    root = tmp_path_factory.mktemp("teleop")
    raw = with_updates(
        smoke_raw,
        {
            "teleop.regimes": ["constant", "burst", "trace"],
            "teleop.tasks": ["hold"],
            "teleop.episodes_per_case": 2,
            "teleop.trace_dir": TRACES,
            "teleop.traces": ["036"],
            "fit_delay.train_traces": ["023"],
            "fit_delay.test_traces": ["036"],
        },
    )
    params = parse_params(raw, "params.smoke.yaml + traces")
    metrics = teleop_sim.run(params, root / "teleop", root / "teleop.json")
    delay = fit_delay.run(params, root / "models", root / "delay_rnn.json")
    return root, params, metrics, delay


def test_teleop_dataset_loads_offline(teleop_run):
    root, params, metrics, _ = teleop_run
    section = params.teleop
    dataset = reader.open_dataset(root / "teleop")
    assert dataset.fps == section.fps
    assert dataset.num_episodes == len(section.tasks) * len(section.regimes) * section.episodes_per_case
    assert dataset.features["observation.state"]["names"][0] == "iiwa_joint_1"
    cols = reader.columns(dataset, ["observation.delay", "observation.delay_observed", "observation.force"])
    parts = reader.episode_slices(dataset)
    names = [e["name"] for e in reader.provenance(root / "teleop")["episodes"]]
    for name, part in zip(names, parts, strict=True):
        delay = cols["observation.delay"][part].astype(float).reshape(-1)
        observed = cols["observation.delay_observed"][part].astype(float).reshape(-1)
        if "constant" in name:
            np.testing.assert_allclose(delay, 0.05, atol=1e-6)
            # the station's round-trip sample: both ways, 100 ms, once the first reply is in
            np.testing.assert_allclose(observed[observed > 0], 0.1, atol=1e-5)
        elif "burst" in name:
            assert set(np.unique(delay.round(4))) <= {0.01, 0.3}
        else:  # the trace regime: half of 036's round trips, a few ms
            assert metrics["episodes"][name]["trace"] == "036"
            assert 0.001 < np.median(delay) < 0.01
    assert np.max(np.linalg.norm(cols["observation.force"], axis=1)) > 2.0  # contact happened
    assert all(not e["unstable"] for e in metrics["episodes"].values())


def test_delay_metrics_cover_every_group_with_intervals_the_bound_and_the_reference(teleop_run):
    root, params, _, _ = teleop_run
    on_disk = json.loads((root / "delay_rnn.json").read_text())
    assert set(on_disk["groups"]) == {"constant", "burst", "trace_036"}
    assert on_disk["seed_mae_ms"] == 7.0
    assert on_disk["traces"]["036"]["split"] == "test" and on_disk["traces"]["023"]["split"] == "train"
    assert on_disk["traces"]["023"]["sessions"] == {"train": 1, "validation": 1}
    expected = {"last", "srtt_rfc6298", "srtt_tuned", "age_aware", "median", "rls", "line"}
    gru = {f"gru_seed{s}" for s in params.fit_delay.seeds}
    for group, entry in on_disk["groups"].items():
        names = set(entry["estimators"])
        assert expected | gru <= names
        # a bound only where one is known (constant), the burst oracle is a reference predictor, not a bound
        assert ("bound" in names) == (group == "constant")
        assert ("reference" in names) == (group == "burst")
        for row in entry["estimators"].values():
            low, high = row["mae_ci95_ms"]
            assert low <= row["mae_ms"] <= high or np.isclose(low, high)
        assert "marginal" in names  # the distributional model beside the recurrent one
        station = {"gap_posterior", "tracked", "tracked+overdue"}  # a real trace's station-side candidates
        assert (station <= names) == group.startswith("trace")
        candidates = expected | gru | {"marginal"} | station
        assert entry["best_baseline"] in expected and entry["chosen"] in candidates
        assert entry["best_baseline"] == on_disk["selection"]["best_baseline"][group.split("_")[0]]
        low, high = entry["chosen_minus_best_baseline"]["ci95_ms"]
        assert low <= entry["chosen_minus_best_baseline"]["mae_ms"] <= high
        assert 0.0 <= entry["upper_bound"]["coverage"] <= 1.0
    # p95 is the 95th percentile of the absolute errors: recomputed from the test sessions themselves
    test = [s for s in fit_delay.build_sessions(params).test if s.group == "trace_036"]
    errors = np.concatenate([np.abs(s.log.rtt_s - s.log.target_rtt_s)[s.scored] for s in test])
    last = on_disk["groups"]["trace_036"]["estimators"]["last"]
    assert last["p95_ms"] == pytest.approx(np.percentile(errors, 95) * 1e3, rel=1e-3)
    assert last["mae_ms"] == pytest.approx(errors.mean() * 1e3, rel=1e-3)
    # a constant delay is observed exactly, the bound is exact, the fitted line matches it
    constant = on_disk["groups"]["constant"]["estimators"]
    assert constant["last"]["mae_ms"] < 0.01 and constant["bound"]["mae_ms"] == 0.0
    assert constant["line"]["mae_ms"] < 0.01 and constant["gru_seed0"]["mae_ms"] < 1.0
    # in the burst regime the packet age is worth a lot
    burst = on_disk["groups"]["burst"]["estimators"]
    assert burst["age_aware"]["mae_ms"] < burst["last"]["mae_ms"]
    config = json.loads((root / "models" / "delay_rnn" / "config.json").read_text())
    assert config["architecture"]["hidden"] == params.fit_delay.hidden
    assert config["architecture"]["base"]["name"] == on_disk["gru"]["base"].split()[0]
    assert (root / "models" / "delay_rnn" / "model.safetensors").is_file()


def test_selection_never_reads_the_test_sessions(teleop_run, tmp_path, monkeypatch):
    # every choice comes from training and validation sessions: scramble the test sessions (the round trips
    # the station sees and the truth, all ×3) and the choices stay, while the test scores move with them
    root, params, _, _ = teleop_run
    first = json.loads((root / "delay_rnn.json").read_text())
    build = fit_delay.build_sessions

    def perturbed(p):
        data = build(p)
        for s in data.test:
            for field in ("rtt_s", "age_s", "fwd_apparent_s", "bwd_apparent_s", "target_rtt_s"):
                setattr(s.log, field, getattr(s.log, field) * 3.0)
        return data

    monkeypatch.setattr(fit_delay, "build_sessions", perturbed)
    again = fit_delay.run(params, tmp_path / "models", tmp_path / "delay_rnn.json")
    # (the file holds 6 significant digits)
    assert round_significant(again["selection"]) == first["selection"]
    assert round_significant(again["gru"]) == first["gru"]
    moved = again["groups"]["trace_036"]["estimators"]["last"]["mae_ms"]
    assert moved == pytest.approx(3 * first["groups"]["trace_036"]["estimators"]["last"]["mae_ms"], rel=1e-3)


def test_fit_delay_is_deterministic(teleop_run, tmp_path):
    root, params, _, _ = teleop_run
    again = fit_delay.run(params, tmp_path / "models", tmp_path / "delay_rnn.json")
    first = json.loads((root / "delay_rnn.json").read_text())
    assert round_significant(again["mae_ms"]) == first["mae_ms"]  # the file holds 6 significant digits


def test_the_trained_estimator_drives_the_environment(teleop_run):
    from pipeline.nn import delay_rnn
    from pipeline.sim import teleop

    root, *_ = teleop_run
    estimator = delay_rnn.load_estimator(root / "models" / "delay_rnn")
    env = teleop.TeleopEnv(
        teleop.TeleopConfig(task="hold", regime="constant", duration_s=1.2), estimator=estimator
    )
    env.reset(seed=0)
    for _ in range(200):
        obs, *_ = env.step(np.full(7, 2))
    # 50 ms each way: the estimated round trip is 100 ms (the GRU adds nothing to a constant delay)
    assert obs[17] == pytest.approx(0.1, abs=1e-3)
