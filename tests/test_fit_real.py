"""Real data: a rig that is not the seed's arm, fitted from params alone (the DaISy flexible robot arm's
acceleration, a non-tip output with its own unit), and the `real` stage's DaISy protocol (first half
estimation, second half validation) against the published ARX figures."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline.params import FitParams, ModelSpecParams, SignalParams, load_params
from pipeline.stages import fit, real
from tests.fit_helpers import write_dataset
from tests.ingest_helpers import REAL
from tests.ingest_helpers import real as real_file

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def daisy_fit(tmp_path_factory):
    root = tmp_path_factory.mktemp("daisy")
    table = np.loadtxt(real_file("daisy_robot_arm", "robot_arm.dat"))
    dataset = write_dataset(
        root / "ds",
        [{"observation.torque": table[:, 0], "observation.acceleration": table[:, 1]}],
        {"observation.torque": ["reaction"], "observation.acceleration": ["arm"]},
        {"observation.torque": "N·m", "observation.acceleration": "m/s²"},
    )
    order = list(range(1, 7))
    params = load_params("params.smoke.yaml").model_copy(
        update={
            "fit": FitParams(
                models=[
                    ModelSpecParams(
                        name="daisy",
                        inputs=[SignalParams(feature="observation.torque")],
                        outputs=[SignalParams(feature="observation.acceleration", channels=["arm"])],
                        input_taps=order,
                        output_taps=order,
                    )
                ],
                network={"hidden": [4], "activation": "tansig"},
                lm={"epochs": 300, "max_fail": 30},
                fractions=[0.45, 0.1, 0.45],
                compare_unaligned=False,
                anchors={
                    "sysidentpy_ylag": 6,
                    "sysidentpy_xlag": 6,
                    "sysidentpy_terms": 12,
                    "n4sid_order": 6,
                },
            )
        }
    )
    metrics = fit.run(params, dataset, dataset, root / "models", root / "fit.json", root / "plots")
    return root, metrics["models"]["daisy"]


def test_a_non_tip_output_with_its_own_unit_from_params_alone(daisy_fit):
    root, entry = daisy_fit
    assert entry["split"]["scheme"] == "blocks"  # one episode: contiguous blocks, a gap of the memory
    assert entry["loeo"]["refused"].startswith("1 episode")
    config = json.loads((root / "models" / "daisy" / "config.json").read_text())
    assert config["units"] == {
        "inputs": {"observation.torque": "N·m"},
        "outputs": {"observation.acceleration": "m/s²"},
    }
    channel = entry["test"]["network"]["one_step"]["channels"]["observation.acceleration[arm]"]
    assert channel["unit"] == "m/s²" and "euclidean_mm" not in entry["test"]["network"]["one_step"]
    # one step ahead an order-6 model explains the arm to well under 1 % (ARX(6): 99.7 % on the halves)
    assert channel["fit_percent"] > 98
    # (its free-run is not asserted: a series-parallel NARX is not promised a stable simulation, and on this
    # split it is not; the real stage's DaISy protocol below reports it against ARX)
    assert set(entry["test"]["network"]["free_run"]) >= {"rows", "channels", "mean_fit_percent"}
    assert entry["test"]["linear"]["one_step"]["mean_fit_percent"] > 98
    assert entry["test"]["trivial"]["rule"] == "last output y(t-1)"
    # the trivial predictor of an acceleration (the last sample) is far worse than a model
    assert entry["test"]["trivial"]["one_step"]["mean_fit_percent"] < channel["fit_percent"] - 20


def test_real_stage_daisy_protocol_reproduces_the_published_arx_figures():
    params = load_params("params.yaml")
    result = real.daisy(REAL, params.fit, params.seed)
    arx = result["arx"]
    # the reference: free-run ARX about 94.7 % at n = 6 and 97.1 % at n = 8
    assert arx["ARX(6,6)"]["free_run_fit_percent"] == pytest.approx(94.7, abs=0.1)
    assert arx["ARX(8,8)"]["free_run_fit_percent"] == pytest.approx(97.1, abs=0.1)
    assert result["best_arx_free_run"]["model"] in {"ARX(8,8)", "ARX(9,9)"}
    # ARX(5,5) is unstable on the validation half: its simulation is reported as diverged, not as a number
    assert arx["ARX(5,5)"]["free_run_diverged"] and arx["ARX(5,5)"]["free_run_fit_percent"] is None
    assert not arx["ARX(8,8)"]["free_run_diverged"]
    narx = result["narx"]["fit_percent"]
    assert narx["one_step"] > 99
    # the verdict states the comparison either way, with the margin
    best = result["best_arx_free_run"]["fit_percent"]
    assert ("beats" in result["verdict"]) == (narx["free_run"] > best)
    assert set(result["narx"]["test"]["anchors"]) == {"sysidentpy", "n4sid"}


def test_real_stage_kuka_delays_per_axis_refusals_and_the_reference_baseline(tmp_path):
    params = load_params("params.yaml")
    result = real.kuka(REAL, params, tmp_path, params.real)
    assert result["axes_with_link_encoder"] == ["A1", "A2", "A3"]
    for axis in ("A4", "A5", "A6"):
        assert result["command_to_link"][axis]["delay_s"] is None
        assert "no link-side encoder" in result["refused_axes"][axis]
    # the transmission's lag (motor side to link side) is a few ms and agrees across axes within 0.5 ms
    lag = result["transmission_lag_ms"]
    assert all(2.0 < v < 4.5 for v in lag["per_axis"].values()) and lag["spread_ms"] < 0.5
    models = result["reference_to_link"]
    assert models["split"]["scheme"] == "blocks"
    assert models["test"]["trivial"]["rule"] == "output = input u(t-0)"  # "link = reference"
    # the range coverage is stated: the last block of this trajectory leaves the first blocks' range
    assert models["range_coverage"]["rows_outside"] > 0
    # the network's losses to the baselines are listed, not hidden
    losses = models["test"]["network_loses_to"]
    assert all(("trivial" in n or "linear" in n) for n in losses)
