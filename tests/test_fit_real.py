"""Real data: a rig that is not the seed's arm, fitted from params alone (the DaISy flexible robot arm's
acceleration, a non-tip output with its own unit), and the `real` stage's DaISy protocol (first half
estimation, second half validation) against the published ARX figures."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline.evaluation import kuka
from pipeline.params import FitParams, ModelSpecParams, SignalParams, load_params
from pipeline.stages import fit, real
from tests.fit_helpers import assert_anchors_sane, write_dataset
from tests.ingest_helpers import REAL
from tests.ingest_helpers import real as real_file

pytestmark = pytest.mark.slow


def daisy_table() -> np.ndarray:
    """DaISy 96-009: column 0 the reaction torque (input), column 1 the arm's acceleration (output)."""
    return np.loadtxt(real_file("daisy_robot_arm", "robot_arm.dat"))


def _best_arx_free_run(table: np.ndarray) -> tuple[str, float]:
    """ARX(n, n), n = 2..10, y(t) = sum_k a_k y(t-k) + b_k u(t-k) + c, fitted on the first half and simulated
    on the second from its first n measured outputs; a simulation past a thousand times the recording's
    range has diverged. Returns the best free-run fit %."""
    u, y = table[:, 0], table[:, 1]
    half = len(u) // 2
    fits = {}
    for n in range(2, 11):
        t = np.arange(n, half)
        design = np.column_stack([y[t - k] for k in range(1, n + 1)] + [u[t - k] for k in range(1, n + 1)])
        theta = np.linalg.lstsq(np.column_stack([design, np.ones(len(t))]), y[t], rcond=None)[0]
        a, b, c = theta[:n], theta[n : 2 * n], theta[-1]
        uu, sim = u[half:], y[half:].astype(float).copy()
        with np.errstate(all="ignore"):
            for k in range(n, len(sim)):
                sim[k] = a @ sim[k - n : k][::-1] + b @ uu[k - n : k][::-1] + c
        measured, simulated = y[half + n :], sim[n:]
        if np.all(np.isfinite(simulated)) and np.max(np.abs(simulated)) <= 1e3 * np.ptp(y):
            error = np.linalg.norm(measured - simulated) / np.linalg.norm(measured - measured.mean())
            fits[f"ARX({n},{n})"] = 100 * (1 - error)
    best = max(fits, key=fits.get)
    return best, fits[best]


@pytest.fixture(scope="module")
def daisy_fit(tmp_path_factory):
    root = tmp_path_factory.mktemp("daisy")
    table = daisy_table()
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
                search={"initialisations": 1},  # each structure once (test time)
                fractions=[0.45, 0.1, 0.45],
                compare_unaligned=False,
                anchors={
                    "sysidentpy_ylag": 6,
                    "sysidentpy_xlag": 6,
                    "sysidentpy_terms": 12,
                    "n4sid_orders": [6],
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
    # its free run is a simulation on the same rows, not the one-step prediction again: a series-parallel
    # NARX is not promised a stable simulation, so it is either reported as diverged (no numbers) or a
    # finite fit below the one-step fit
    free = entry["test"]["network"]["free_run"]
    assert free["rows"] == entry["test"]["network"]["one_step"]["rows"]
    free_fit = free["channels"]["observation.acceleration[arm]"]["fit_percent"]
    if free["diverged"]:
        assert free_fit is None and free["mean_fit_percent"] is None
    else:
        assert np.isfinite(free_fit) and free_fit < channel["fit_percent"] - 0.1
    assert_anchors_sane(entry["test"]["anchors"], float(np.std(daisy_table()[:, 1])))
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
    model = result["model"]["fit_percent"]
    assert model["one_step"] > 99
    # the best ARX free run, computed here by a least-squares ARX of this test's own
    best_name, best = _best_arx_free_run(daisy_table())
    assert result["best_arx_free_run"]["model"] == best_name
    assert result["best_arx_free_run"]["fit_percent"] == pytest.approx(best, abs=1e-3)
    # the verdict states the comparison with that number, either way
    beats = model["free_run"] is not None and model["free_run"] > best
    assert result["verdict"].startswith("flexid's model (orders chosen on validation) free-run ")
    assert f"({best_name}, {best:.2f} %)" in result["verdict"]
    assert (" does not beat " in result["verdict"]) == (not beats)
    # the order is the validation part's choice, and the model was chosen among the listed orders
    orders = result["model"]["orders"]
    assert str(result["model"]["order"]) in {str(k) for k in orders}
    anchors = result["model"]["test"]["anchors"]
    assert set(anchors) == {"sysidentpy", "n4sid"}
    assert_anchors_sane(anchors, float(np.std(daisy_table()[:, 1])))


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
    assert set(models["axes"]) == {"A1", "A2", "A3"}
    for axis, entry in models["axes"].items():
        assert entry["split"]["scheme"] == "blocks"
        assert entry["spec"]["inputs"][0]["name"] == axis  # one model per axis, of its own reference
        # the range coverage is stated; the choice starts at "link = reference" and keeps a deviation only
        # where the validation block's paired interval lies below zero (the plain lowest is recorded beside)
        assert "rows_outside" in entry["range_coverage"]
        validation = entry["validation_rmse"]
        assert entry["lowest_validation"] == min(validation, key=validation.get)
        steps = entry["selection_steps"]
        assert steps[0]["from"] == [] and all(s["kept"] == (s["ci95"][1] < 0) for s in steps)
        *linear, network = steps  # flexid's model is the last deviation tried
        assert network["to"] == "flexid model"
        kept = [s["kept"] for s in linear]
        assert kept == sorted(kept, reverse=True)  # terms are added until the first refusal ...
        terms = next((s["from"] for s in linear if not s["kept"]), linear[-1]["to"] if linear else [])
        assert network["from"] == terms
        expected = {3: "FIR", 0: "link = reference"}.get(len(terms), "reference + " + " + ".join(terms))
        if network["kept"]:
            expected = next(name for name in validation if name.startswith("flexid model"))
        assert entry["chosen"] == expected  # ... and the chosen model is where it stopped
        # the FIR (the baseline at full strength) is a move of every step, and each step took the lowest
        # validation RMSE among its paid options (or refused where none was paid)
        fir = list(kuka.DEVIATION_TERMS)
        for step in linear:
            assert fir in [o["to"] for o in step["options"]]
            paid = [o for o in step["options"] if o["paid"]]
            assert step["kept"] == bool(paid)
            if paid:
                assert step["to"] == min(paid, key=lambda o: o["validation_rmse"])["to"]
        table = entry["validation_table"]
        assert set(table) == set(validation)
        assert table["FIR"]["minus_fir"]["validation_rmse_difference"] == 0
        # "link = reference" (u(t) itself, no parameter) is scored beside the models
        assert entry["test_rmse"]["link = reference"] > 0
        assert entry["verdict"].startswith(f"the chosen model ({entry['chosen']})")
