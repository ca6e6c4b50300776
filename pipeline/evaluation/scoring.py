"""Scoring a model on held-out rows: one-step-ahead prediction and free-run simulation, fit % per output
channel, RMSE in the output's own unit, the Euclidean error where the outputs are a position, the
divergence rule, and inputs outside the training range.

A predictor is any function (rows of regressors, raw units) → outputs (raw units): a network, a linear
model, a trivial rule. Free-run feeds the predictor its own past outputs wherever the model has output
taps; without output taps one-step and free-run are the same prediction."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

from pipeline.evaluation.splits import Split
from pipeline.nn.spec import Episode, Rows, Spec, regressors

Predictor = Callable[[np.ndarray], np.ndarray]

# An unstable model's simulation (or a badly conditioned anchor's Kalman filter) may stay finite while it
# grows without bound: DaISy's ARX(5,5) reaches 1e19, N4SID's one-step on the flexarm 1e11 mm. A prediction
# a thousand times the measured output's range away from that range is no estimate of the output, and a fit %
# of -3e38 or an RMS of 1e11 mm would be a number without meaning: such a prediction has diverged.
DIVERGENCE_MULTIPLE = 1e3


def diverged(y: np.ndarray, y_hat: np.ndarray, multiple: float | None = DIVERGENCE_MULTIPLE) -> np.ndarray:
    """Per row: True where any predicted channel is not finite or lies farther than `multiple` times the
    measured channel's range (max − min over `y`) outside that range. A constant channel (range 0) is
    measured against its magnitude (at least 1 in its unit) instead. `multiple=None` keeps only the
    non-finite test (for a comparison in tests; every score uses the rule)."""
    bad = ~np.all(np.isfinite(y_hat), axis=1)
    if multiple is None or len(y) == 0:
        return bad
    low, high = y.min(axis=0), y.max(axis=0)
    span = high - low
    scale = np.where(span > 0, span, np.maximum(np.abs(high), 1.0))
    with np.errstate(invalid="ignore"):
        beyond = (y_hat < low - multiple * scale) | (y_hat > high + multiple * scale)
    return bad | beyond.any(axis=1)


def network_predictor(net: torch.nn.Module) -> Predictor:
    def predict(x: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return net(torch.as_tensor(np.ascontiguousarray(x), dtype=torch.float64)).numpy()

    return predict


def free_run(spec: Spec, predict: Predictor, episodes: list[Episode], split: Split, rows: Rows) -> np.ndarray:
    """Simulated outputs at the split's test rows: each test segment starts from the measured outputs of
    its first `memory` frames, then every output tap reads the model's own earlier output. Inputs are the
    recorded ones (ingest holds the last valid value through a gap); only valid rows are scored."""
    test = split.parts[2]
    if not spec.output_taps:
        return predict(rows.x[test])
    out = np.full((len(test), len(spec.outputs)), np.nan)
    where = {(int(rows.episode[i]), int(rows.t[i])): n for n, i in enumerate(test)}
    for e, lo, hi in split.segments:
        ep = episodes[e]
        y_hat = ep.y.copy()
        start = lo + spec.memory
        with np.errstate(all="ignore"):
            for t in range(start, hi):
                y_hat[t] = predict(regressors(spec, ep.u, y_hat, np.array([t])))[0]
                if not np.all(np.isfinite(y_hat[t])):
                    y_hat[t:] = np.nan  # diverged: the rest of the segment scores as failed
                    break
        for t in range(start, hi):
            n = where.get((e, t))
            if n is not None:
                out[n] = y_hat[t]
    return out


def _finite(value: float) -> float | None:
    return float(value) if np.isfinite(value) else None


def channel_metrics(y: np.ndarray, y_hat: np.ndarray) -> dict:
    """One output channel's errors, in the forms people compare:

    - fit % = 100 (1 − ‖y − ŷ‖ / ‖y − ȳ‖) (MATLAB's `compare`, Ljung's fit);
    - NRMSE = RMSE / std(y) = ‖y − ŷ‖ / ‖y − ȳ‖ (so fit % = 100 (1 − NRMSE)), and R² = 1 − NRMSE²;
    - relative error ‖y − ŷ‖ / ‖y‖ (against zero, not the mean: the norm a force or torque error is quoted in);
    - RMSE in the channel's own unit.

    A constant channel has no spread: its fit %, NRMSE and R² are None; a channel that is zero throughout
    has no relative error."""
    error = y - y_hat
    norm_error = float(np.linalg.norm(error))
    spread = float(np.linalg.norm(y - y.mean()))
    size = float(np.linalg.norm(y))
    nrmse = norm_error / spread if spread > 0 else None
    return {
        "fit_percent": _finite(100 * (1 - nrmse)) if nrmse is not None else None,
        "nrmse": _finite(nrmse) if nrmse is not None else None,
        "r2": _finite(1 - nrmse**2) if nrmse is not None else None,
        "relative_error": _finite(norm_error / size) if size > 0 else None,
        "rmse": _finite(np.sqrt(np.mean(error**2))),
    }


NULL_CHANNEL = {"fit_percent": None, "nrmse": None, "r2": None, "relative_error": None, "rmse": None}


def scores(spec: Spec, y: np.ndarray, y_hat: np.ndarray) -> dict:
    """Per output channel: `channel_metrics` (fit %, NRMSE, R², ‖e‖/‖y‖, RMSE in its unit); per position
    feature (outputs in m): the Euclidean error's mean, RMS and 95th percentile in mm.

    A prediction that diverged on any row (`diverged`: not finite, or beyond `DIVERGENCE_MULTIPLE` times
    the output's range) is scored as diverged (`diverged: true`, every error null), never as a number:
    everywhere, the leave-one-episode-out folds included."""
    if len(y) == 0:
        return {"rows": 0}
    bad = diverged(y, y_hat)
    channels = {}
    for j, c in enumerate(spec.outputs):
        metrics = dict(NULL_CHANNEL) if bad.any() else channel_metrics(y[:, j], y_hat[:, j])
        channels[f"{c.feature}[{c.name}]"] = {**metrics, "unit": c.unit}
    out: dict = {"rows": len(y), "diverged": bool(bad.any()), "channels": channels}
    fits = [v["fit_percent"] for v in channels.values()]
    out["mean_fit_percent"] = None if any(f is None for f in fits) else float(np.mean(fits))
    for feature, cols in spec.position_groups().items():
        if bad.any():
            out.setdefault("euclidean_mm", {})[feature] = None
            continue
        distance_mm = np.linalg.norm(y[:, cols] - y_hat[:, cols], axis=1) * 1e3
        out.setdefault("euclidean_mm", {})[feature] = {
            "mean": float(np.mean(distance_mm)),
            "rms": float(np.sqrt(np.mean(distance_mm**2))),
            "p95": float(np.percentile(distance_mm, 95)),
        }
    return out


def headline(score: dict) -> float | None:
    """The one number per evaluation that folds are compared on: the Euclidean RMS error (mm) where the
    outputs are a position, else the mean RMSE over channels (the outputs' units)."""
    if score.get("rows", 0) == 0:
        return None
    if score.get("euclidean_mm"):
        first = next(iter(score["euclidean_mm"].values()))
        return None if first is None else first["rms"]
    rmse = [c["rmse"] for c in score["channels"].values()]
    return None if any(r is None for r in rmse) else float(np.mean(rmse))


def out_of_range(low: np.ndarray, high: np.ndarray, x: np.ndarray) -> dict:
    """Rows with any regressor outside the training rows' [min, max] (the scaler's range): the model
    extrapolates there, and a sigmoid network's answer is not to be trusted."""
    outside = (x < low) | (x > high)
    rows = outside.any(axis=1)
    return {
        "rows_outside": int(rows.sum()),
        "rows": len(x),
        "fraction": float(rows.mean()) if len(x) else 0.0,
        "regressors_outside": int(outside.any(axis=0).sum()),
    }
