"""Classical references for the networks: linear ARX models by least squares, NARX rows for the LM
networks, and the usual scores (fit %, NRMSE) for one-step prediction and free-run simulation."""

from __future__ import annotations

import numpy as np
import torch


def lagged(
    u: np.ndarray, y: np.ndarray, na: int, nb: int, delay: int = 1
) -> tuple[np.ndarray, np.ndarray, int]:
    """Rows [y(t-1..t-na), u(t-delay..t-delay-nb+1)] and targets y(t); returns (X, target, first t)."""
    first = max(na, delay + nb - 1)
    rows = [y[first - k : len(y) - k] for k in range(1, na + 1)]
    rows += [u[first - delay - k : len(u) - delay - k] for k in range(nb)]
    return np.column_stack(rows), y[first:], first


def arx_fit(u: np.ndarray, y: np.ndarray, na: int, nb: int, delay: int = 1) -> np.ndarray:
    x, target, _ = lagged(u, y, na, nb, delay)
    theta, *_ = np.linalg.lstsq(np.column_stack([x, np.ones(len(x))]), target, rcond=None)
    return theta


def simulate(step, u: np.ndarray, y_init: np.ndarray, na: int, nb: int, delay: int = 1) -> np.ndarray:
    """Free-run: feed the model its own past outputs; `step(row) -> y` for one lagged row."""
    y_hat = np.array(y_init, dtype=float).copy()
    first = max(na, delay + nb - 1)
    for t in range(first, len(u)):
        row = np.concatenate([y_hat[t - na : t][::-1], u[t - delay - nb + 1 : t - delay + 1][::-1]])
        y_hat[t] = step(row)
    return y_hat


def arx_step(theta: np.ndarray):
    return lambda row: float(row @ theta[:-1] + theta[-1])


def net_step(net):
    def step(row):
        with torch.no_grad():
            return float(net(torch.as_tensor(row[None, :], dtype=torch.float64))[0, 0])

    return step


def fit_percent(y: np.ndarray, y_hat: np.ndarray) -> float:
    """100 (1 − ‖y − ŷ‖ / ‖y − ȳ‖), as MATLAB's compare."""
    return float(100 * (1 - np.linalg.norm(y - y_hat) / np.linalg.norm(y - np.mean(y))))


def nrmse(y: np.ndarray, y_hat: np.ndarray) -> float:
    """RMSE normalised by the standard deviation of the measured output."""
    return float(np.sqrt(np.mean((y - y_hat) ** 2)) / np.std(y))
