"""Delays on the simulated rig (injected, then recovered), the tracker's clock offset, and the per-joint
delays of real recordings (KUKA KR300, TIAGo, SO-101)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline.align import joints, xcorr
from pipeline.lerobot_io import reader
from pipeline.params import AlignParams, ExcitationParams, effective_rig
from pipeline.sim import flexarm, sensors, trajectories
from pipeline.stages import align, ingest
from tests.ingest_helpers import REAL, ingest_params

pytestmark = pytest.mark.slow


def test_injected_fractional_joint_delays_are_recovered_within_half_a_ms(default_params):
    """Delays of 13.7, 6.1 and 21.3 samples at 100 Hz (off the 10 ms sample grid and, for 137 and 213 ms, off
    the 2 ms solver grid), each put on all three joints: the rig's encoders are the undelayed rig's shifted
    by exactly that, recovered within 0.2 ms. A delay held at the solver step would be 1 ms off (0.1
    sample), a whole-sample estimator 3–4 ms off.

    Then the three delays on one joint each, as in the issue: the joints are coupled (joint 3's motion
    loads joint 2), so a different delay per joint is no longer a pure shift of each joint's response; against
    the commands the estimate moves by the injected delay within 1.5 ms (0.9 ms measured, beside a servo lag
    whose own bootstrap interval is ±10 ms)."""
    sim = default_params.simulate
    rig = effective_rig(default_params)
    excitation = ExcitationParams(
        duration_s=20.0, bandwidth_hz=1.0, amplitude_rad=[0.25, 0.2, 0.25], settle_s=1.0
    )
    traj = trajectories.excitation(rig, sim.circle, excitation, 100.0, np.random.default_rng(3), "random")
    fractional = [0.137, 0.061, 0.213]

    def streams(delays):
        result = flexarm.simulate_episode(rig, traj, sim.step_s, np.asarray(delays))
        return sensors.sample_rig(result, rig, sim.sensors, np.random.default_rng(0))

    base = streams([0.0, 0.0, 0.0])
    for delay in fractional:
        moved = streams([delay] * 3)
        for j in range(3):
            pure = xcorr.estimate(
                [(base.encoders.values[:, j], moved.encoders.values[:, j])],
                0.01,
                xcorr.Settings(window_s=(-0.1, 0.4)),
            )
            assert pure.reliable and abs(pure.delay_s - delay) < 0.0002, (
                f"{delay} s, joint {j + 1}: {pure.delay_s}"
            )

    per_joint = streams(fractional)
    for j in range(3):
        found = [
            xcorr.estimate(
                [(run.command.values[:, j], run.encoders.values[:, j])],
                0.01,
                xcorr.Settings(window_s=(-0.1, 1.0)),
            )
            for run in (base, per_joint)
        ]
        assert found[0].reliable and found[1].reliable
        assert abs((found[1].delay_s - found[0].delay_s) - fractional[j]) < 0.0015, f"joint {j + 1}"
        # the servo's own lag: a first-order loop of 1/Kv = 0.29 s on this excitation
        assert 0.1 < found[0].delay_s < 0.35


def _with_tracker_offset(params, offset_s):
    streams = [
        s.model_copy(update={"clock_offset_s": offset_s}) if s.feature == "observation.tip_position" else s
        for s in params.ingest.streams
    ]
    return params.model_copy(update={"ingest": params.ingest.model_copy(update={"streams": streams})})


@pytest.mark.parametrize("assumed_s", [0.0, -0.0137])
def test_tracker_clock_offset_is_recovered_within_a_millisecond(smoke_logs, tmp_path, assumed_s):
    """params.yaml tells ingest nothing about the tracker's clock (assumed 0, as for a real rig); align
    measures the offset and the tip is put on the encoders' clock by the estimate. The effect is 13.7 ms
    (1.6 tracker frames); the bound is 1 ms: a wrong sign, or a lag quantised to a frame (8.3 ms at 120 Hz,
    10 ms at 100 Hz), fails it, and so does an estimator that only finds the peak's integer lag."""
    root, params = smoke_logs
    params = _with_tracker_offset(params, assumed_s)
    ingest.run(params, tmp_path / "ds", tmp_path / "i.json")
    metrics = align.run(
        params, tmp_path / "ds", tmp_path / "aligned", tmp_path / "align.json", tmp_path / "plots"
    )
    clock = metrics["tracker_clock_offset"]
    truth = json.loads((root / "raw" / "circle_00" / "ground_truth.json").read_text())[
        "tracker_clock_offset_s"
    ]
    assert clock["assumed_by_ingest_s"] == assumed_s
    # ingest adds clock_offset_s to tracker time; the true value is minus the tracker's lead
    assert abs(clock["estimated_offset_s"] - (-truth)) < 0.001
    assert abs(clock["residual_lag_s"] - (assumed_s + truth)) < 0.001
    # its interval holds the truth (to the same millisecond) and, when ingest assumed nothing, excludes zero
    assert clock["ci_s"][0] - 0.001 <= assumed_s + truth <= clock["ci_s"][1] + 0.001
    assert clock["ci_s"][0] > 0.005 or assumed_s != 0.0
    # the aligned dataset applies the estimate: the tip's advance is the clock residual plus the tip's delay
    # (on these short smoke episodes the tip's own delay may be refused: then the clock alone is applied)
    advanced = metrics["aligned_dataset"]["advanced_by_s"]["observation.tip_position"][0]
    assert advanced == pytest.approx(clock["residual_lag_s"] + (metrics["tip"]["delay_s"] or 0.0), abs=2e-6)
    # the tip's delay is measured on the encoders' clock: the same whatever ingest assumed
    assert metrics["tip"]["response"].endswith("(advanced by the tracker clock estimate)")


def test_align_stage_outputs(smoke_logs, tmp_path):
    root, params = smoke_logs
    ingest.run(params, tmp_path / "ds", tmp_path / "i.json")
    metrics = align.run(
        params, tmp_path / "ds", tmp_path / "aligned", tmp_path / "align.json", tmp_path / "plots"
    )
    on_disk = json.loads((tmp_path / "align.json").read_text())
    for name in ("joint1", "joint2", "joint3"):
        entry = on_disk["joints"][name]
        assert {"prior_s", "delay_s", "ci_s", "peak_corr"} <= set(entry)
        if entry["delay_s"] is not None:
            assert entry["ci_s"][0] <= entry["delay_s"] <= entry["ci_s"][1]
        assert entry["prior"]["seed_prior_s"] is not None and entry["prior"]["quasi_static"] is True
    sweep = on_disk["lead_sweep"]
    # the grid does not presuppose the answer: 0 to 0.6 s every 10 ms, with the seed's candidates
    assert sweep["leads_s"][0] == 0.0 and sweep["leads_s"][-1] == 0.6 and len(sweep["leads_s"]) == 61
    assert {0.28, 0.29, 0.30} <= set(sweep["leads_s"]) and len(sweep["val_mse"]) == len(sweep["leads_s"])
    assert sweep["best_lead_s"] in sweep["leads_s"]
    # the servo lags the commands by ~1/Kv = 0.29 s: a lead of 0 or 0.6 s is far worse than the best
    assert min(sweep["val_mse"][0], sweep["val_mse"][-1]) > 2 * min(sweep["val_mse"])
    assert 0.15 < sweep["best_lead_s"] < 0.4
    for neighbour in sweep["best_vs_neighbours"].values():  # paired, on the same rows: never below the best
        assert (
            neighbour["val_mse_minus_best"] >= 0 and neighbour["ci95"][0] <= neighbour["val_mse_minus_best"]
        )
    assert sweep["best_distinguishable"] == all(
        v["ci95"][0] > 0 for v in sweep["best_vs_neighbours"].values()
    )
    # a refused joint carries no delay, and the aligned dataset does not move it
    for name, entry in on_disk["joints"].items():
        assert ("no_reliable_estimate" in entry) == (entry["delay_s"] is None), name
    assert (tmp_path / "plots" / "align_xcorr.png").stat().st_size > 10_000
    assert (tmp_path / "plots" / "align_lead_sweep.png").stat().st_size > 10_000
    # the aligned dataset: each response advanced by its delay
    source, aligned = reader.open_dataset(tmp_path / "ds"), reader.open_dataset(tmp_path / "aligned")
    delays = metrics["aligned_dataset"]["advanced_by_s"]["observation.state"]
    s_cols = reader.columns(source, ["observation.state", "action"])
    a_cols = reader.columns(aligned, ["observation.state", "action"])
    s_part, a_part = reader.episode_slices(source)[0], reader.episode_slices(aligned)[0]
    fps = source.fps
    # what the dataset applies is align.json's estimate, joint by joint (null where refused), and each estimate
    # is the apparent delay of the rig's first-order servo: the group delay of a lag 1/Kv is at most 1/Kv (the
    # ground truth's expected_tip_lag_s; no transport delay here) and, at the circle's low frequencies, above
    # half of it. A constant, the wave prior (55 to 105 ms here) or a zero fails it.
    truth = json.loads((root / "raw" / "circle_00" / "ground_truth.json").read_text())
    assert delays == [on_disk["joints"][n]["delay_s"] for n in ("joint1", "joint2", "joint3")]
    assert any(d is not None for d in delays), "the smoke rig should give at least one joint a delay"
    for j, d in enumerate(delays):
        servo_lag_s = truth["expected_tip_lag_s"][j] + truth["joint_delay_s"][j]
        if d is not None:
            assert 0.5 * servo_lag_s < d < servo_lag_s + 1 / fps, (j, d, servo_lag_s)
    for j in range(3):
        original = s_cols["observation.state"][s_part][:, j]
        advance_frames = 0.0 if delays[j] is None else delays[j] * fps  # null: not moved
        expected = np.interp(
            np.arange(a_part.stop - a_part.start) + advance_frames, np.arange(len(original)), original
        )
        np.testing.assert_allclose(a_cols["observation.state"][a_part][:, j], expected, atol=1e-6)
    np.testing.assert_allclose(
        a_cols["action"][a_part], s_cols["action"][s_part][: a_part.stop - a_part.start]
    )
    # after alignment the commands and the advanced encoders line up, pooled as the delay was: delay ~0.
    # (One episode alone need not: a servo lag is no pure delay, its apparent delay depends on the spectrum.)
    j = next(k for k, d in enumerate(delays) if d is not None)
    pooled = [
        (a_cols["action"][p][:, j], a_cols["observation.state"][p][:, j])
        for p in reader.episode_slices(aligned)
    ]
    again = xcorr.estimate(pooled, 1 / fps, xcorr.Settings(window_s=(-0.2, 0.5)))
    assert abs(again.delay_s) < 0.005


def _real_delays(default_raw, tmp_path, streams, **section):
    params = ingest_params(default_raw, streams, **section)
    ingest.run(params, tmp_path / "ds", tmp_path / "m.json")
    dataset = reader.open_dataset(tmp_path / "ds")
    cols = reader.columns(dataset, ["action", "observation.state"])
    names = dataset.features["observation.state"]["names"]
    return joints.joint_delays(
        cols,
        reader.episode_slices(dataset),
        names,
        AlignParams(max_lag_s=0.5, tip_response=None),
        dataset.fps,
        0,
    )


def test_kuka_kr300_reference_against_link_side_encoders(default_raw, tmp_path):
    axes = [f"A{i}" for i in range(1, 7)]
    common = {
        "file": "recorded_FF_A_08ms.mat",
        "format": "mat",
        "time": "rec.time_cont",
        "transpose": True,
        "unit": "deg",
        "names": axes,
    }
    delays = _real_delays(
        default_raw,
        tmp_path,
        [
            {"feature": "action", "field": "rec.ref_pos_deg", **common},
            {"feature": "observation.state", "field": "rec.act_pos_se_deg", **common},
        ],
        fps=250,
        episodes_dir=str(REAL),
        episodes=["kuka_kr300"],
    )
    for axis in ("A1", "A2", "A3"):
        entry = delays[axis]
        assert "no_reliable_estimate" not in entry, entry
        assert abs(entry["delay_s"]) < 0.012 and entry["ci_s"][1] - entry["ci_s"][0] < 0.01
        assert entry["peak_corr"] > 0.99
    # the link side's offset drifts over this 10 s run: over the whole record A3 reads −7.7 ms, on each half
    # −2.9 ms, and the block bootstrap's [−10.6, −6.3] ms excludes both halves; the sub-window check flags
    # it and widens the interval to cover them
    a3 = delays["A3"]
    assert a3["consistency"]["windows"] == 2 and a3["consistency"]["non_stationary"]
    halves = a3["consistency"]["window_delay_s"]
    assert all(-0.004 < h < -0.002 for h in halves) and a3["delay_s"] < -0.006
    assert a3["bootstrap_ci_s"][1] < min(halves)  # what the bootstrap alone would have claimed
    assert a3["ci_s"][0] <= min(halves) and max(halves) <= a3["ci_s"][1]
    assert a3["consistency"]["spread_ms"] > 4.0
    assert not delays["A2"]["consistency"]["non_stationary"]  # A2's halves agree (−0.2, −1.4 ms) within it
    for axis in ("A4", "A5", "A6"):  # this recording has no link-side encoder on the wrist axes (all zeros)
        assert "does not move" in delays[axis]["no_reliable_estimate"]


def test_tiago_desired_against_actual(default_raw, tmp_path):
    bag = {
        "file": "arm_jointstate.bag",
        "format": "ros",
        "topic": "/arm_right_controller/state",
        "unit": "rad",
    }
    delays = _real_delays(
        default_raw,
        tmp_path,
        [
            {"feature": "action", "field": "desired.positions", **bag},
            {"feature": "observation.state", "field": "actual.positions", **bag},
        ],
        fps=50,
        episodes_dir=str(REAL),
        episodes=["ros1_tiago"],
    )
    for joint, expected in [(1, 0.045), (2, 0.048), (3, 0.045), (4, 0.045), (5, 0.118), (6, 0.119)]:
        entry = delays[f"arm_right_{joint}_joint"]
        assert "no_reliable_estimate" not in entry, {k: v for k, v in entry.items() if k != "_estimate"}
        assert entry["delay_s"] == pytest.approx(expected, abs=0.006)
        assert entry["ci_s"][0] <= entry["delay_s"] <= entry["ci_s"][1]
    assert "peak correlation" in delays["arm_right_7_joint"]["no_reliable_estimate"]  # the wrist barely moves


def test_so101_leader_to_follower(default_raw, tmp_path):
    root = str(REAL / "lerobot_v30_so101")
    delays = _real_delays(
        default_raw,
        tmp_path,
        [
            {"feature": "action", "file": root, "format": "lerobot", "field": "action"},
            {"feature": "observation.state", "file": root, "format": "lerobot", "field": "observation.state"},
        ],
        fps=30,
    )
    reliable = {k: v for k, v in delays.items() if "no_reliable_estimate" not in v}
    assert {"shoulder_pan.pos", "shoulder_lift.pos", "wrist_roll.pos"} <= set(reliable)
    for entry in reliable.values():
        assert 0.1 < entry["delay_s"] < 0.2  # the follower trails the leader by ~4 frames at 30 fps
    assert "wider than" in delays["wrist_flex.pos"]["no_reliable_estimate"]


def test_ingest_and_align_need_no_ground_truth(smoke_logs, tmp_path):
    """The default stages after simulate, on the smoke rig's logs with every ground-truth file removed: they
    succeed, and give the same numbers as with the files there (so nothing read them)."""
    import shutil

    root, params = smoke_logs
    bare = tmp_path / "raw"
    shutil.copytree(root / "raw", bare, ignore=shutil.ignore_patterns("ground_truth.*"))
    assert not list(bare.glob("*/ground_truth.*")) and list(bare.glob("*/rig.mcap"))
    without = params.model_copy(
        update={"ingest": params.ingest.model_copy(update={"episodes_dir": str(bare)})}
    )
    results = []
    for label, p in (("with", params), ("without", without)):
        ingest.run(p, tmp_path / label / "ds", tmp_path / label / "i.json")
        results.append(
            align.run(
                p,
                tmp_path / label / "ds",
                tmp_path / label / "aligned",
                tmp_path / label / "align.json",
                tmp_path / label / "plots",
            )
        )
    keep = ("joints", "tip", "tracker_clock_offset", "lead_sweep")
    assert {k: results[0][k] for k in keep} == {k: results[1][k] for k in keep}
    # and what they measure is the truth they were not given: the tracker's 13.7 ms lead within 1 ms
    truth = json.loads((root / "raw" / "circle_00" / "ground_truth.json").read_text())
    assert (
        abs(results[1]["tracker_clock_offset"]["estimated_offset_s"] + truth["tracker_clock_offset_s"]) < 1e-3
    )
