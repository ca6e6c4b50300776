"""real.json's protocols choose on validation, never on the test record (issue 22).

DaISy: every order (the ARX's, the model's, N4SID's) is chosen inside the estimation half; the RLC circuit:
inside the identification record. Poisoning the test part (DaISy's second half, the RLC test record) with
absurd values must leave every choice and every validation number unchanged, while the test scores move
(so the poison does reach what is scored)."""

from __future__ import annotations

import itertools

import numpy as np

from pipeline.evaluation import daisy, kuka, rlc
from pipeline.params import FitParams, RealParams

REAL_DATA = "../shared/data/real"
SMALL_FIT = FitParams(
    search={"structures": ["linear", "linear+network"], "hidden": [[2]], "initialisations": 1},
    lm={"epochs": 4, "max_fail": 2},
    free_run={"horizon_frames": 10, "epochs": 2, "max_fail": 1},
    anchors={"sysidentpy": False, "n4sid_orders": [2, 4], "n4sid_block_rows": 5},
)


def _daisy_root(tmp_path, poison: float | None):
    table = np.loadtxt(f"{REAL_DATA}/daisy_robot_arm/robot_arm.dat")[:400]
    if poison is not None:
        table = table.copy()
        table[300:, 1] = poison  # the second half's outputs (the test part) only
    folder = tmp_path / "daisy_robot_arm"
    folder.mkdir(parents=True)
    np.savetxt(folder / "robot_arm.dat", table)
    return tmp_path


def test_daisy_choices_never_read_the_second_half(tmp_path):
    real = RealParams(daisy_orders=[2, 4], daisy_hidden=[2], daisy_epochs=4, daisy_max_fail=2)
    clean = daisy.daisy(_daisy_root(tmp_path / "clean", None), SMALL_FIT, 0, real)
    poisoned = daisy.daisy(_daisy_root(tmp_path / "poisoned", 1e3), SMALL_FIT, 0, real)
    for key in ("order", "validation_free_run_rmse"):
        assert clean["arx_order_chosen_on_validation"][key] == poisoned["arx_order_chosen_on_validation"][key]
    assert clean["model"]["orders"] == poisoned["model"]["orders"]
    assert clean["model"]["order"] == poisoned["model"]["order"]
    n4sid = [r["model"]["test"]["anchors"]["n4sid"]["settings"] for r in (clean, poisoned)]
    assert n4sid[0]["order"] == n4sid[1]["order"] and n4sid[0]["validation"] == n4sid[1]["validation"]
    # the poison reaches the test scores (so the comparison above is not vacuous)
    assert clean["model"]["test"]["linear"]["one_step"] != poisoned["model"]["test"]["linear"]["one_step"]


def _rlc_root(tmp_path, poison: float | None):
    folder = tmp_path / "rlc_circuit"
    folder.mkdir(parents=True)
    for name in ("RLC_data_id.csv", "RLC_data_test.csv"):
        table = np.loadtxt(f"{REAL_DATA}/rlc_circuit/{name}", delimiter=",", skiprows=1)[:600]
        if poison is not None and name == "RLC_data_test.csv":
            table = table.copy()
            table[300:, 1:3] = poison
        np.savetxt(folder / name, table, delimiter=",", header="time,V_C,I_L,V_IN,V_C", comments="")
    return tmp_path


def test_rlc_choices_never_read_the_test_record(tmp_path):
    real = RealParams(rlc_orders=[1, 2], rlc_hidden=[2], rlc_epochs=4, rlc_n4sid_orders=[2, 3])
    clean = rlc.rlc(_rlc_root(tmp_path / "clean", None), SMALL_FIT, 0, real)
    poisoned = rlc.rlc(_rlc_root(tmp_path / "poisoned", 1e4), SMALL_FIT, 0, real)
    assert clean["model"]["orders"] == poisoned["model"]["orders"]
    assert clean["model"]["order"] == poisoned["model"]["order"]
    n4sid = [r["model"]["test"]["anchors"]["n4sid"] for r in (clean, poisoned)]
    if "settings" in n4sid[0]:
        assert n4sid[0]["settings"]["validation"] == n4sid[1]["settings"]["validation"]
    assert clean["model"]["free_run_r2"] != poisoned["model"]["free_run_r2"]


def test_rlc_adds_the_papers_noise_to_the_identification_record_only():
    u, y = rlc.read_record(__import__("pathlib").Path(f"{REAL_DATA}/rlc_circuit/RLC_data_test.csv"))
    assert u.shape == (10000,) and y.shape == (10000, 2)
    assert rlc.NOISE_STD == {"V_C": 10.0, "I_L": 1.0}


def _validation_predictions(rng: np.random.Generator, n: int = 500):
    """Validation rows y and candidate predictions by term set: the gain removes a large error; the offset
    swaps what is left for another draw 3 % smaller (block by block, better or worse by more than that), the
    lags add error."""
    y = np.cumsum(rng.standard_normal((n, 1)), axis=0) * 1e-3
    left = 2e-4 * rng.standard_normal((n, 1))
    other = 0.97 * 2e-4 * rng.standard_normal((n, 1))
    predicted = {(): y + 5e-3 + left}
    for r in range(1, 4):
        for terms in itertools.combinations(kuka.DEVIATION_TERMS, r):
            error = left if "gain" in terms else 5e-3 + left
            if "offset" in terms:
                error = error - left + other
            if "lag taps" in terms:
                error = error + 5e-4 * rng.standard_normal((n, 1))
            predicted[terms] = y + error
    return y, predicted


def test_kuka_keeps_a_deviation_only_where_the_validation_block_pays_for_it():
    y, predicted = _validation_predictions(np.random.default_rng(1))  # offset: 3.6 % lower RMSE
    # the offset's 3 % is a lower validation RMSE (the plain lowest would take it) but no paid deviation
    rmse = {terms: float(np.sqrt(np.mean((y - p) ** 2))) for terms, p in predicted.items()}
    assert min(rmse, key=rmse.get) == ("gain", "offset")
    chosen, steps = kuka.stepwise(y, predicted, None, seed=0)
    assert chosen == ("gain",)
    assert [s["kept"] for s in steps] == [True, False]
    assert steps[1]["to"] == ["gain", "offset"] and steps[1]["ci95"][0] < 0 < steps[1]["ci95"][1]
    # flexid's model is the last deviation: kept where it beats the stepwise choice on validation ...
    better = y + 0.5 * (predicted[("gain",)] - y)
    assert kuka.stepwise(y, predicted, better, seed=0)[0] == "network"
    # ... and not where it does not
    assert kuka.stepwise(y, predicted, predicted[("gain", "offset")], seed=0)[0] == ("gain",)


def _blockwise(errors_by_block: list[float], rows_per_block: int = 50) -> np.ndarray:
    """A validation error that is constant within each of `kuka.BOOTSTRAP_BLOCKS` blocks of rows."""
    assert len(errors_by_block) == kuka.BOOTSTRAP_BLOCKS
    return np.repeat(np.asarray(errors_by_block, dtype=float), rows_per_block)[:, None]


def test_kuka_stepwise_moves_to_the_fir_at_once_where_validation_pays_for_it_as_a_whole():
    # no single term pays (each is "link = reference" plus a little), the three together do: the FIR is
    # the baseline at full strength and a move of its own, and flexid's model then deviates over it
    rng = np.random.default_rng(2)
    y = np.cumsum(rng.standard_normal((500, 1)), axis=0) * 1e-3
    reference_error = 5e-3 + 2e-4 * rng.standard_normal((500, 1))
    predicted = {(): y + reference_error}
    for r in range(1, 3):
        for terms in itertools.combinations(kuka.DEVIATION_TERMS, r):
            predicted[terms] = y + reference_error + 1e-4 * (1 + rng.standard_normal((500, 1)))
    fir = tuple(kuka.DEVIATION_TERMS)
    predicted[fir] = y + 2e-4 * rng.standard_normal((500, 1))
    chosen, steps = kuka.stepwise(y, predicted, None, seed=0)
    assert chosen == fir
    assert [s["kept"] for s in steps] == [True] and steps[0]["to"] == list(fir)
    # the step's validation table lists every move it weighed, the FIR's the only paid one
    assert [o["to"] for o in steps[0]["options"]] == [["gain"], ["lag taps"], ["offset"], list(fir)]
    assert [o["paid"] for o in steps[0]["options"]] == [False, False, False, True]
    # flexid's model is weighed against the FIR: kept where it beats it, not where it beats only the start
    assert kuka.stepwise(y, predicted, y + 0.5 * (predicted[fir] - y), seed=0)[0] == "network"
    halfway = y + 0.5 * (predicted[()] - y)  # far better than "link = reference", far worse than the FIR
    assert kuka.stepwise(y, predicted, halfway, seed=0)[0] == fir


def test_kuka_stepwise_takes_a_paid_move_past_a_lower_one_whose_interval_straddles_zero():
    # the FIR is exact on nine blocks and far off on one: the lowest validation RMSE (0.79 against the
    # gain's 0.9), but a resample that draws its bad block twice is worse than "link = reference"
    y = np.zeros((500, 1))
    fir = tuple(kuka.DEVIATION_TERMS)
    predicted = {(): y + 1.0, fir: y + _blockwise([0.0] * 9 + [2.5])}
    for r in range(1, 3):
        for terms in itertools.combinations(kuka.DEVIATION_TERMS, r):
            predicted[terms] = y + (0.9 if terms == ("gain",) else 1.05)
    chosen, steps = kuka.stepwise(y, predicted, None, seed=0)
    first = {tuple(o["to"]): o for o in steps[0]["options"]}
    assert first[fir]["validation_rmse"] < first[("gain",)]["validation_rmse"]
    assert first[fir]["ci95"][0] < 0 < first[fir]["ci95"][1] and first[("gain",)]["paid"]
    assert chosen == ("gain",)
    assert [s["kept"] for s in steps] == [True, False]
