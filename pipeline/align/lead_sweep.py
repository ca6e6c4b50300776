"""The seed's lead sweep (its Table 3): fit a quick forward model with the response advanced by each
candidate lead and compare their errors.

The quick model is a least-squares polynomial (degree 3 by default) from commanded joint angles to the tip:
linear in its parameters, so each lead costs one `numpy.linalg.lstsq`, and it reproduces the shape of the
seed's experiment. The Levenberg–Marquardt networks of the fit stage are the real models.
"""

from __future__ import annotations

from itertools import combinations_with_replacement

import numpy as np


def poly_features(x: np.ndarray, degree: int) -> np.ndarray:
    columns = [np.ones(len(x))]
    for d in range(1, degree + 1):
        for combo in combinations_with_replacement(range(x.shape[1]), d):
            columns.append(np.prod(x[:, combo], axis=1))
    return np.column_stack(columns)


def advance(values: np.ndarray, lead_frames: float) -> np.ndarray:
    """values(t + lead) by linear interpolation between frames; NaN beyond the end."""
    n = len(values)
    at = np.arange(n) + lead_frames
    out = np.full(values.shape, np.nan)
    inside = at <= n - 1
    for k in range(values.shape[1]):
        out[inside, k] = np.interp(at[inside], np.arange(n), values[:, k])
    return out


def sweep(
    episodes: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
    fps: float,
    leads_s: list[float],
    degree: int,
    split: tuple[float, float, float],
    seed: int,
) -> dict:
    """episodes: (commanded angles (n, j), tip (n, 3), valid (n,)). Returns MSE per lead per split (m²)."""
    rows = {"leads_s": [], "train_mse": [], "val_mse": [], "test_mse": []}
    for lead in leads_s:
        xs, ys = [], []
        for command, tip, valid in episodes:
            target = advance(tip, lead * fps)
            # a target is measured only if both frames it is interpolated from are valid
            both_valid = advance(valid[:, None].astype(float), lead * fps)[:, 0] >= 1.0 - 1e-9
            ok = np.all(np.isfinite(target), axis=1) & both_valid
            xs.append(command[ok])
            ys.append(target[ok])
        x, y = np.vstack(xs), np.vstack(ys)
        order = np.random.default_rng(seed).permutation(len(x))  # the same split for every lead
        n_train, n_val = int(split[0] * len(x)), int(split[1] * len(x))
        parts = np.split(order, [n_train, n_train + n_val])
        features = poly_features(x, degree)
        coefficients, *_ = np.linalg.lstsq(features[parts[0]], y[parts[0]], rcond=None)
        residual = features @ coefficients - y
        rows["leads_s"].append(round(float(lead), 6))
        for name, part in zip(("train_mse", "val_mse", "test_mse"), parts, strict=True):
            rows[name].append(float(np.mean(residual[part] ** 2)))
    best = int(np.argmin(rows["val_mse"]))
    rows["best_lead_s"] = rows["leads_s"][best]
    rows["model"] = f"least-squares polynomial of degree {degree} from commanded joint angles to the tip"
    return rows
