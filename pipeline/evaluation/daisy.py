"""The DaISy robot arm (De Moor et al., DaISy 96-009: reaction torque → arm acceleration, 1024 samples) in
its classical protocol: the first half estimates, the second half validates (here: tests;
`splits.estimation_validation`). Every order is chosen inside the first half: its first
`NARX_TRAIN_SHARE` fits, the rest (after a gap of the model's memory) validates, and nothing chosen reads
the second half.

- ARX(n, n) for n = 2..10 (`baselines.linear`, least squares on u(t-1..t-n), y(t-1..t-n) and a bias) on the
  whole first half, one-step and free-run on the second: the literature's table (its best, ARX(8,8), is
  chosen on the second half, so it is reported as the reference to beat, not as a result);
- the ARX whose order the validation part chooses (free-run), re-estimated on the whole first half;
- flexid's model (`protocol.train`: the structure search of linear, network and linear+network on the
  validation part) at each order, the order chosen on the validation part's free run, with the anchors
  (SysIdentPy at the chosen order's lags, N4SID with its order chosen on the same validation part) beside.
A free run that leaves the output's range by `scoring.DIVERGENCE_MULTIPLE` is reported as diverged."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.errors import FlexidError
from pipeline.evaluation import baselines, protocol, scoring, splits, verdicts
from pipeline.nn import spec as specs
from pipeline.params import FitParams, ModelSpecParams, RealParams, SignalParams

FEATURES = {
    "observation.torque": {"shape": [1], "names": ["reaction_torque"]},
    "observation.acceleration": {"shape": [1], "names": ["arm_acceleration"]},
}
PROVENANCE = {
    "units": {
        "observation.torque": "unknown (DaISy: not stated)",
        "observation.acceleration": "unknown (DaISy: not stated)",
    }
}
ARX_ORDERS = range(2, 11)
NARX_TRAIN_SHARE = 0.85  # of the estimation half; the rest (after the memory's gap) stops LM


def _variant(
    path: Path,
    u: np.ndarray,
    y: np.ndarray,
    name: str,
    order: int,
    network=None,
    lm=None,
    training="series_parallel",
):
    model = ModelSpecParams(
        name=name,
        inputs=[SignalParams(feature="observation.torque")],
        outputs=[SignalParams(feature="observation.acceleration")],
        input_taps=list(range(1, order + 1)),
        output_taps=list(range(1, order + 1)),
        training=training,
    )
    spec = specs.resolve(model, FEATURES, PROVENANCE, path)
    episodes = specs.episodes_for(
        spec, [{"observation.torque": u[:, None], "observation.acceleration": y[:, None]}]
    )
    return protocol.Variant("network", spec, episodes, specs.rows(spec, episodes), network, lm)


def _rounded(value: float | None) -> float | None:
    return None if value is None else round(value, 3)


def arx_orders(path: Path, u: np.ndarray, y: np.ndarray, half: int) -> dict:
    """ARX(n, n) for every order, fitted on the first `half` samples and scored on the rest."""
    arx = {}
    for n in ARX_ORDERS:
        variant = _variant(path, u, y, "daisy_arx", n)
        split = splits.estimation_validation(variant.rows, len(u), half, 1.0, variant.spec.memory)
        linear = baselines.linear(variant.rows, split)
        scored = protocol.assess(variant, split, linear)
        arx[f"ARX({n},{n})"] = {
            "one_step_fit_percent": _rounded(scored["one_step"].get("mean_fit_percent")),
            "free_run_fit_percent": _rounded(scored["free_run"].get("mean_fit_percent")),
            "free_run_diverged": scored["free_run"]["diverged"],
        }
    return arx


def _validation_free_run(variant, split, predict) -> float | None:
    """The free-run headline (mean RMSE) of a predictor on the split's validation rows."""
    view = baselines.validation_view(variant.rows, split, variant.spec.memory)
    return scoring.headline(protocol.assess(variant, view, predict)["free_run"])


def arx_chosen(path: Path, u: np.ndarray, y: np.ndarray, half: int) -> dict:
    """ARX(n, n) with n chosen on the estimation half's validation part (least squares on its first
    `NARX_TRAIN_SHARE`, free run on the rest), then re-estimated on the whole first half and scored on the
    second."""
    table = {}
    for n in ARX_ORDERS:
        variant = _variant(path, u, y, "daisy_arx", n)
        split = splits.estimation_validation(
            variant.rows, len(u), half, NARX_TRAIN_SHARE, variant.spec.memory
        )
        table[n] = _validation_free_run(variant, split, baselines.linear(variant.rows, split))
    chosen = verdicts.lowest(table)
    variant = _variant(path, u, y, "daisy_arx", chosen)
    split = splits.estimation_validation(variant.rows, len(u), half, 1.0, variant.spec.memory)
    scored = protocol.assess(variant, split, baselines.linear(variant.rows, split))
    return {
        "order": chosen,
        "validation_free_run_rmse": {f"ARX({n},{n})": _rounded(v) for n, v in table.items()},
        "one_step_fit_percent": _rounded(scored["one_step"].get("mean_fit_percent")),
        "free_run_fit_percent": _rounded(scored["free_run"].get("mean_fit_percent")),
        "free_run_diverged": scored["free_run"]["diverged"],
        "test": scored,
    }


def daisy(root: Path, fit: FitParams, seed: int, real: RealParams | None = None) -> dict:
    """real.json's DaISy section: ARX by order, the ARX and the model with orders chosen on validation,
    the anchors, and the verdict against ARX(8,8)."""
    real = real or RealParams()
    path = root / "daisy_robot_arm" / "robot_arm.dat"
    if not path.is_file():
        raise FlexidError(f"{path}: the DaISy recording is missing")
    table = np.loadtxt(path)  # two whitespace columns: reaction torque (input), arm acceleration (output)
    u, y = table[:, 0], table[:, 1]
    half = len(u) // 2
    arx = arx_orders(path, u, y, half)
    arx_by_validation = arx_chosen(path, u, y, half)
    network, lm_params = fit.effective()
    # the model at each order: the structure search (linear, network, linear+network) on the validation part
    search_fit = real.searched(fit, real.daisy_hidden)
    by_order, fitted_by_order = {}, {}
    for n in real.daisy_orders:
        variant = _variant(
            path,
            u,
            y,
            "daisy_narx",
            n,
            network.model_copy(update={"hidden": real.daisy_hidden, "activation": "tansig"}),
            lm_params.model_copy(update={"epochs": real.daisy_epochs, "max_fail": real.daisy_max_fail}),
            real.daisy_training,
        )
        split = splits.estimation_validation(
            variant.rows, len(u), half, NARX_TRAIN_SHARE, variant.spec.memory
        )
        fitted = protocol.train(variant, split, search_fit, seed, f"real: DaISy order {n}")
        predict = scoring.network_predictor(fitted.net)
        by_order[n] = {
            "structure": fitted.structure,
            "validation_free_run_rmse": _rounded(_validation_free_run(variant, split, predict)),
        }
        fitted_by_order[n] = (variant, split, fitted)
    order = verdicts.lowest({n: entry["validation_free_run_rmse"] for n, entry in by_order.items()})
    variant, split, fitted = fitted_by_order[order]
    anchors = fit.anchors.model_copy(update={"sysidentpy_terms": 2 * order, "n4sid_orders": list(ARX_ORDERS)})
    entry = protocol.score_all(variant, split, fitted, anchors, True)
    model = {mode: entry["network"][mode]["mean_fit_percent"] for mode in verdicts.MODES}
    best_name = verdicts.best({k: v["free_run_fit_percent"] for k, v in arx.items()})
    best = arx[best_name]["free_run_fit_percent"]
    return {
        "protocol": "first half (512 samples) estimation, second half validation (the test); orders and "
        f"structures chosen on the first half's last {1 - NARX_TRAIN_SHARE:.0%} (after a gap of the memory); "
        "fit % = 100 (1 − ‖y − ŷ‖/‖y − ȳ‖)",
        "units": "DaISy states torque and acceleration without units: the errors are in the file's units",
        "arx": arx,
        "best_arx_free_run": {
            "model": best_name,
            "fit_percent": best,
            "note": "the best of the table on the second half itself: a reference to beat, not a result",
        },
        "arx_order_chosen_on_validation": arx_by_validation,
        "model": {
            "orders": by_order,
            "order": order,
            "order_criterion": "lowest free-run RMSE on the estimation half's validation part",
            "spec": variant.spec.describe(),
            "network": protocol.network_summary(fitted, real.daisy_epochs),
            "fit_percent": {k: _rounded(v) for k, v in model.items()},
            "test": entry,
        },
        "verdict": verdicts.fit_percent_verdict(
            "flexid's model (orders chosen on validation) free-run",
            _rounded(model["free_run"]),
            f"the best ARX of the table ({best_name}, {best:.2f} %)",
            best,
        ),
    }
