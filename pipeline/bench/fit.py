"""`flexid bench fit`: Levenberg–Marquardt against Adam on the same network and data, side by side:
the training MSE each reaches at equal wall-clock times, and the time each needs to reach a given MSE.

The network is `flexid fit`'s `network` structure (`models.StructuredCore`: the seed's sigmoid MLP, the
same initial weights as `models.mlp` for a seed), so LM runs as the fit stage runs it, with the closed-form
Jacobian for one hidden layer (torch.func for deeper ones); `flexid bench lm` times that epoch alone."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from pipeline.nn import fitting, lm, models


def _data(dataset: Path | None, taps: list[int]):
    if dataset is not None and (dataset / "meta" / "info.json").is_file():
        from pipeline.lerobot_io.dataset import load_dataset
        from pipeline.nn import spec
        from pipeline.params import ModelSpecParams, SignalParams

        model = ModelSpecParams(
            name="forward",
            inputs=[SignalParams(feature="action")],
            outputs=[SignalParams(feature="observation.tip_position")],
            input_taps=taps,
        )
        loaded = load_dataset(dataset, ["action", "observation.tip_position"])
        resolved = spec.resolve(model, loaded.features, loaded.provenance, dataset)
        rows = spec.rows(resolved, spec.episodes_for(resolved, loaded.episodes))
        return rows.x, rows.y, f"forward model of {dataset} (taps {taps})"
    rng = np.random.default_rng(0)
    x = rng.uniform(-1, 1, (4000, 3))
    y = np.column_stack([np.sin(2 * x[:, 0]) * x[:, 1], x[:, 2] ** 2, np.cos(x[:, 0] + x[:, 1])])
    return x, y, "synthetic smooth function of 3 inputs (no dataset found)"


def _scaled(x, y):
    X, Y = (
        torch.from_numpy(np.asarray(x, dtype=np.float64)),
        torch.from_numpy(np.asarray(y, dtype=np.float64)),
    )
    xs = models.Scaler(X.min(0).values, X.max(0).values)
    ys = models.Scaler(Y.min(0).values, Y.max(0).values)
    return xs(X), ys(Y)


def run_lm(X, Y, hidden, seconds, seed):
    fitting.seeded(seed)
    core = models.StructuredCore(X.shape[1], Y.shape[1], "network", hidden, "logsig")
    trace, start = [], time.perf_counter()

    def progress(epoch, perf, val):
        trace.append((time.perf_counter() - start, perf))

    with torch.no_grad():
        trace.append((0.0, float(torch.mean((core(X) - Y) ** 2))))
    lm.train(
        core,
        (X, Y),
        None,
        lm.LMConfig(epochs=100000, time_s=seconds, min_grad=0.0, time_stops=True),
        progress=progress,
    )
    return trace


def run_adam(X, Y, hidden, seconds, seed, lr=1e-2):
    fitting.seeded(seed)
    core = models.StructuredCore(X.shape[1], Y.shape[1], "network", hidden, "logsig")
    optimiser = torch.optim.Adam(core.parameters(), lr=lr)
    with torch.no_grad():
        trace, start = [(0.0, float(torch.mean((core(X) - Y) ** 2)))], time.perf_counter()
    while time.perf_counter() - start < seconds:
        optimiser.zero_grad()
        loss = torch.mean((core(X) - Y) ** 2)
        loss.backward()
        optimiser.step()
        trace.append((time.perf_counter() - start, float(loss)))
    return trace


def at(trace, t):
    best = [m for s, m in trace if s <= t]
    return min(best) if best else float("nan")


def time_to(trace, target):
    for s, m in trace:
        if m <= target:
            return s
    return float("inf")


def main(dataset: Path | None, seconds: float, hidden: list[int], taps: list[int], seed: int = 0) -> dict:
    x, y, what = _data(dataset, taps)
    X, Y = _scaled(x, y)
    lm_trace = run_lm(X, Y, hidden, seconds, seed)
    adam_trace = run_adam(X, Y, hidden, seconds, seed)
    print(
        f"flexid bench fit: {what}; {len(x)} rows, network {hidden}, {seconds:g} s each, training MSE (scaled units)"
    )
    print(f"{'wall s':>8}{'LM MSE':>12}{'Adam MSE':>12}{'Adam / LM':>11}")
    for fraction in (0.1, 0.25, 0.5, 1.0):
        t = fraction * seconds
        a, b = at(lm_trace, t), at(adam_trace, t)
        print(f"{t:>8.2f}{a:>12.3e}{b:>12.3e}{b / a:>11.1f}")
    rows = []
    final_lm = at(lm_trace, seconds)
    for factor in (100.0, 10.0, 2.0):
        target = final_lm * factor
        t_lm, t_adam = time_to(lm_trace, target), time_to(adam_trace, target)
        rows.append((target, t_lm, t_adam))
    print(f"{'target MSE':>12}{'LM s':>9}{'Adam s':>9}{'Adam / LM':>11}")
    for target, t_lm, t_adam in rows:
        ratio = t_adam / t_lm if t_lm > 0 and np.isfinite(t_adam) else float("inf")
        adam_text = f"{t_adam:>9.2f}" if np.isfinite(t_adam) else f"{'never':>9}"
        print(f"{target:>12.3e}{t_lm:>9.2f}{adam_text}{ratio:>11.1f}")
    print(f"LM epochs: {len(lm_trace) - 1}, Adam steps: {len(adam_trace) - 1}")
    return {"lm": lm_trace, "adam": adam_trace, "targets": rows}
