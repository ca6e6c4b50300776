"""Fit one model y = y₀ + Lᵀφ + N(φ) (`models.StructuredNet`) on training rows and measure it on every split,
and its simulation-error refinement over truncated windows.

Series-parallel (`fit`): the regressors hold measured past outputs. The linear term and the offset start at
the least-squares solution on the training rows (in the standardised units the trainer works in), the
network's output layer at zero, so Levenberg–Marquardt starts at the linear fit (MATLAB's nonlinear ARX
with `idSigmoidNetwork` initialises its linear block the same way) and the validation stop returns the
best-validation weights of L, y₀ and N together. A `linear` structure is the least-squares solution itself
(no iteration: it is the optimum); `network` is the seed's structure (no linear term, random start).

Simulation error (`simulation_error_fit`): the NARX's free-run error over truncated windows of
`horizon_frames` frames, each started from the measured outputs of its first `memory` frames (multiple
shooting with the initial states from the data: the windows do not need a state carried across them, and a
short window keeps an unstable early iterate from running away), minimised by the same Levenberg–Marquardt
trainer: each window is one "sample" whose residuals are its simulated outputs, so the Jacobian is exact
(torch.func through the recursion) and the memory O(windows per chunk × horizon × outputs × parameters).
Validation windows stop it. Whether the result replaces the series-parallel fit is decided by the caller
on validation free-run (`pipeline.evaluation.selection`).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import nn

from pipeline.nn import lm, models


@dataclass
class Fitted:
    net: nn.Module
    result: lm.LMResult
    mse: dict[str, list[float]]  # per split, per output, physical units squared
    hidden: list[int]
    activation: str
    free_run: dict | None = field(default=None)  # the simulation-error training's record, where it ran
    structure: str = "linear+network"
    seed: int = 0
    selection: dict | None = field(default=None)  # the validation search that chose it, where one ran
    # the regressor search's choice (pipeline.evaluation.regressor_search.Choice), where one ran: which
    # feature set and taps the model reads, and the validation winner per feature set
    regressors: Any = field(default=None)


def seeded(seed: int) -> None:
    """Seed torch, and make its arithmetic the same wherever it runs: deterministic algorithms, and one
    intra-op thread (a matrix product's summation order depends on how many threads split it, so the
    weights LM reaches would depend on the machine's core count; measured here, two threads on the shared
    2-core machine also cost five times the CPU of one, spinning on each other)."""
    torch.manual_seed(seed)
    torch.use_deterministic_algorithms(True)
    torch.set_num_threads(1)


def _least_squares(z: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """L (n_out, n_in) and y₀ (n_out) minimising ‖y − y₀ − zLᵀ‖ (numpy's lstsq: minimum norm where the
    regressors are collinear, as the linear baseline's)."""
    design = np.column_stack([z.numpy(), np.ones(len(z))])
    theta, *_ = np.linalg.lstsq(design, y.numpy(), rcond=None)
    theta = torch.from_numpy(theta)
    return theta[:-1].T.contiguous(), theta[-1].contiguous()


def _mse_history(core: nn.Module, parts: dict[str, tuple[torch.Tensor, torch.Tensor]]) -> dict:
    with torch.no_grad():
        out = {
            k: [float(torch.mean((core(x) - y) ** 2)) if len(x) else float("nan")]
            for k, (x, y) in parts.items()
        }
    return {**out, "mu": [float("nan")], "gradient": [float("nan")]}


def fit(
    x: np.ndarray,
    y: np.ndarray,
    parts: list[np.ndarray],
    hidden: list[int],
    activation: str,
    config: lm.LMConfig,
    seed: int,
    progress=None,
    structure: str = "linear+network",
    regularisation: float = 0.0,
) -> Fitted:
    """A `structure` model on the rows `parts[0]`, stopped on `parts[1]`; MSE per split and output.

    `regularisation` λ penalises the network term's weights (MSE + λ‖w_N‖², trainer units; L and y₀ are
    free): L and N together can represent a line in many ways (a sigmoid is nearly linear over the
    training range), and without a price on N Levenberg–Marquardt lets N absorb the linear trend, which it
    then cannot extrapolate; with one, the trend stays in L, the term that extrapolates."""
    seeded(seed)
    X, Y = (
        # writable (a copy only where needed): arrays a Ray task receives from the object store are read-only
        torch.from_numpy(np.require(x, np.float64, ["C", "W"])),
        torch.from_numpy(np.require(y, np.float64, ["C", "W"])),
    )
    train, val, test = (torch.from_numpy(p) for p in parts)
    x_scaler = models.Standardiser(X[train].mean(0), X[train].std(0))
    y_scaler = models.Standardiser(Y[train].mean(0), Y[train].std(0))
    core = models.StructuredCore(X.shape[1], Y.shape[1], structure, hidden, activation)
    Xs, Ys = x_scaler(X), y_scaler(Y)
    with torch.no_grad():
        if core.linear is not None:
            weight, bias = _least_squares(Xs[train], Ys[train])
            core.linear.weight.copy_(weight)
            core.linear.bias.copy_(bias)
        if core.linear is not None and core.network is not None:
            core.network[-1].weight.zero_()  # N = 0: the trainer starts at the linear fit
    if core.network is None:
        splits_xy = {"train": (Xs[train], Ys[train]), "val": (Xs[val], Ys[val]), "test": (Xs[test], Ys[test])}
        result = lm.LMResult("least squares (closed form; no iteration)", 0, 0, _mse_history(core, splits_xy))
    else:
        penalty = torch.cat(
            [
                torch.full(
                    (p.numel(),), regularisation if name.startswith("network.") else 0.0, dtype=torch.float64
                )
                for name, p in core.named_parameters()
            ]
        )
        result = lm.train(
            core,
            (Xs[train], Ys[train]),
            (Xs[val], Ys[val]) if len(val) else None,
            config,
            (Xs[test], Ys[test]) if len(test) else None,
            progress,
            penalty,
        )
    net, mse = _net_and_mse(core, x_scaler, y_scaler, X, Y, train, parts)
    return Fitted(
        net, result, mse, list(hidden) if core.network is not None else [], activation, None, structure, seed
    )


def _net_and_mse(
    core: models.StructuredCore,
    x_scaler: models.Standardiser,
    y_scaler: models.Standardiser,
    X: torch.Tensor,
    Y: torch.Tensor,
    train: torch.Tensor,
    parts: list[np.ndarray],
) -> tuple[models.StructuredNet, dict[str, list[float]]]:
    """The raw-unit model around `core` (its training range from the training rows) and its per-output MSE on
    each part: what a fitted and an identity model both report."""
    net = models.StructuredNet(
        core, x_scaler, y_scaler, X[train].min(0).values, X[train].max(0).values
    ).eval()
    with torch.no_grad():
        error = (net(X) - Y).numpy()
    mse = {
        name: (error[p] ** 2).mean(axis=0).tolist() if len(p) else []
        for name, p in zip(("train", "val", "test"), parts, strict=True)
    }
    return net, mse


def identity(x: np.ndarray, y: np.ndarray, parts: list[np.ndarray], columns: list[int], seed: int) -> Fitted:
    """The model y = x[:, columns] ("output = input", or a derived block such as rigid FK) as a linear
    structure whose weights are fixed, not fitted: saved, exported and evaluated like any linear model.
    With the training rows' scalers, W[j, c] = σx[c] / σy[j] and b[j] = (μx[c] − μy[j]) / σy[j] give
    μy + σy (W (x − μx) / σx + b) = x[:, c] (a constant column's σ is 1 in both scalers' convention)."""
    X = torch.from_numpy(np.require(x, np.float64, ["C", "W"]))
    Y = torch.from_numpy(np.require(y, np.float64, ["C", "W"]))
    train = torch.from_numpy(parts[0])
    x_scaler = models.Standardiser(X[train].mean(0), X[train].std(0))
    y_scaler = models.Standardiser(Y[train].mean(0), Y[train].std(0))
    core = models.StructuredCore(X.shape[1], Y.shape[1], "linear", [], "logsig")
    with torch.no_grad():
        core.linear.weight.zero_()
        for j, c in enumerate(columns):
            core.linear.weight[j, c] = x_scaler.std[c] / y_scaler.std[j]
            core.linear.bias[j] = (x_scaler.mean[c] - y_scaler.mean[j]) / y_scaler.std[j]
    net, mse = _net_and_mse(core, x_scaler, y_scaler, X, Y, train, parts)
    scaled = {
        name: (x_scaler(X[torch.from_numpy(p)]), y_scaler(Y[torch.from_numpy(p)]))
        for name, p in zip(("train", "val", "test"), parts, strict=True)
    }
    result = lm.LMResult("identity (no fit: output = input)", 0, 0, _mse_history(core, scaled))
    return Fitted(net, result, mse, [], "logsig", None, "linear", seed)


def windows(spec, episodes, segments, horizon: int) -> torch.Tensor | None:
    """Non-overlapping windows of memory + horizon frames from the segments (episode, lo, hi): a tensor
    (W, memory + horizon, n_inputs + n_outputs), inputs first. Only windows whose frames are all valid."""
    out = []
    length = spec.memory + horizon
    for e, lo, hi in segments:
        ep = episodes[e]
        for start in range(lo, hi - length + 1, horizon):
            stop = start + length
            if ep.u_valid[start:stop].all() and ep.y_valid[start:stop].all():
                out.append(np.column_stack([ep.u[start:stop], ep.y[start:stop]]))
    return torch.from_numpy(np.stack(out)) if out else None


class WindowSimulator(nn.Module):
    """A window (memory + horizon frames of [u, y]) → the model's free-run outputs after the first `memory`
    frames, in the trainer's output units, flattened: the residual function of simulation-error LM."""

    def __init__(self, net: nn.Module, spec, n_inputs: int):
        super().__init__()
        self.net, self.n_inputs = net, n_inputs
        self.input_taps, self.output_taps, self.memory = (
            list(spec.input_taps),
            list(spec.output_taps),
            spec.memory,
        )
        self.register_buffer("scale", models.output_scale(net).clone())

    def forward(self, window: torch.Tensor) -> torch.Tensor:
        u, y = window[..., : self.n_inputs], window[..., self.n_inputs :]
        history = [y[:, t] for t in range(self.memory)]
        for t in range(self.memory, window.shape[1]):
            parts = [u[:, t - k] for k in self.input_taps] + [history[t - k] for k in self.output_taps]
            history.append(self.net(torch.cat(parts, dim=1)))
        simulated = torch.stack(history[self.memory :], dim=1) / self.scale
        return simulated.reshape(len(window), -1)

    def targets(self, window: torch.Tensor) -> torch.Tensor:
        y = window[:, self.memory :, self.n_inputs :] / self.scale
        return y.reshape(len(window), -1)


def simulation_error_fit(
    fitted: Fitted,
    spec,
    episodes,
    train_segments,
    val_segments,
    horizon: int,
    config: lm.LMConfig,
) -> tuple[Fitted | None, dict]:
    """A copy of the series-parallel model refined on its free-run error over windows of `horizon` frames
    (training segments), stopped on the validation segments' windows. Returns (None, why) where there is no
    window or no output tap; the record gives the windows' MSE (trainer units) before and after."""
    if not spec.output_taps:
        return None, {"skipped": "no output taps: free run is the one-step prediction"}
    train_w = windows(spec, episodes, train_segments, horizon)
    val_w = windows(spec, episodes, val_segments, horizon)
    if train_w is None or val_w is None:
        return None, {
            "skipped": f"no valid window of {spec.memory + horizon} frames in the training or validation part"
        }
    seeded(fitted.seed)
    net = copy.deepcopy(fitted.net)
    simulator = WindowSimulator(net, spec, episodes[0].u.shape[1])
    targets_train, targets_val = simulator.targets(train_w), simulator.targets(val_w)
    # a chunk holds windows, each horizon × outputs residuals: keep the chunk's Jacobian near the series-
    # parallel chunk's size
    chunk = max(1, config.chunk_rows // horizon)
    sim_config = lm.LMConfig(**{**config.__dict__, "chunk_rows": chunk})
    with torch.no_grad():
        before = {
            "train": float(torch.mean((simulator(train_w) - targets_train) ** 2)),
            "val": float(torch.mean((simulator(val_w) - targets_val) ** 2)),
        }
    result = lm.train(simulator, (train_w, targets_train), (val_w, targets_val), sim_config)
    net.eval()
    with torch.no_grad():
        after = {
            "train": float(torch.mean((simulator(train_w) - targets_train) ** 2)),
            "val": float(torch.mean((simulator(val_w) - targets_val) ** 2)),
        }
    record = {
        "trainer": "Levenberg–Marquardt on the free-run error of truncated windows (multiple shooting, "
        "initial outputs from the data)",
        "horizon_frames": horizon,
        "windows": {"train": len(train_w), "val": len(val_w)},
        "epochs": result.epochs,
        "stop_reason": result.stop_reason,
        "window_mse_trainer_units": {"before": before, "after": after},
    }
    # the per-row MSE is the series-parallel fit's; the refinement is measured by its windows and in free run
    refined = Fitted(net, result, {}, fitted.hidden, fitted.activation, record, fitted.structure, fitted.seed)
    return refined, record
