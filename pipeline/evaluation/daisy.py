"""The DaISy robot arm (De Moor et al., DaISy 96-009: reaction torque → arm acceleration, 1024 samples) in
its classical protocol: the first half estimates, the second half validates (`splits.estimation_validation`).

- ARX(n, n) for n = 2..10: the one ARX (`baselines.linear`, least squares on the regressors u(t-1..t-n),
  y(t-1..t-n) and a bias) on the whole first half, one-step and free-run; a free run that leaves the
  output's range by `scoring.DIVERGENCE_MULTIPLE` is reported as diverged, not as a fit %;
- flexid's NARX by the same specification mechanism as `fit`, the last 15 % of the first half stopping its
  Levenberg–Marquardt training, with the anchors (SysIdentPy, N4SID) at the NARX's orders beside it."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.errors import FlexidError
from pipeline.evaluation import baselines, protocol, splits, verdicts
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


def _variant(path: Path, u: np.ndarray, y: np.ndarray, name: str, order: int, network=None, lm=None):
    model = ModelSpecParams(
        name=name,
        inputs=[SignalParams(feature="observation.torque")],
        outputs=[SignalParams(feature="observation.acceleration")],
        input_taps=list(range(1, order + 1)),
        output_taps=list(range(1, order + 1)),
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


def daisy(root: Path, fit: FitParams, seed: int, real: RealParams | None = None) -> dict:
    """real.json's DaISy section: ARX by order, the NARX with its anchors, and the verdict."""
    real = real or RealParams()
    path = root / "daisy_robot_arm" / "robot_arm.dat"
    if not path.is_file():
        raise FlexidError(f"{path}: the DaISy recording is missing")
    table = np.loadtxt(path)  # two whitespace columns: reaction torque (input), arm acceleration (output)
    u, y = table[:, 0], table[:, 1]
    half = len(u) // 2
    arx = arx_orders(path, u, y, half)
    order = real.daisy_order
    network, lm_params = fit.effective()
    variant = _variant(
        path,
        u,
        y,
        "daisy_narx",
        order,
        network.model_copy(update={"hidden": real.daisy_hidden, "activation": "tansig"}),
        lm_params.model_copy(update={"epochs": real.daisy_epochs, "max_fail": real.daisy_max_fail}),
    )
    split = splits.estimation_validation(variant.rows, len(u), half, NARX_TRAIN_SHARE, variant.spec.memory)
    fitted = protocol.train(variant, split, fit, seed, "real: DaISy NARX")
    # the anchors get the NARX's orders: SysIdentPy lags 1..6 (degree 2, 2n terms), N4SID of order 6
    anchors = fit.anchors.model_copy(
        update={
            "sysidentpy_ylag": order,
            "sysidentpy_xlag": order,
            "sysidentpy_terms": 2 * order,
            "n4sid_orders": list(ARX_ORDERS),
        }
    )
    entry = protocol.score_all(variant, split, fitted, anchors, True)
    narx = {mode: entry["network"][mode]["mean_fit_percent"] for mode in verdicts.MODES}
    best_name = verdicts.best({k: v["free_run_fit_percent"] for k, v in arx.items()})
    best = arx[best_name]["free_run_fit_percent"]
    return {
        "protocol": "first half (512 samples) estimation, second half validation; fit % = 100 (1 − ‖y − ŷ‖/‖y − ȳ‖)",
        "units": "DaISy states torque and acceleration without units: the errors are in the file's units",
        "arx": arx,
        "best_arx_free_run": {"model": best_name, "fit_percent": best},
        "narx": {
            "spec": variant.spec.describe(),
            "network": protocol.network_summary(fitted, real.daisy_epochs),
            "fit_percent": narx,
            "test": entry,
        },
        "verdict": verdicts.fit_percent_verdict(
            "flexid's NARX free-run", narx["free_run"], f"the best ARX ({best_name}, {best:.2f} %)", best
        ),
    }
