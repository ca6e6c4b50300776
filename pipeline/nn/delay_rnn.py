"""The delay estimator: a small GRU that predicts a correction to the best baseline's estimate of the target
(the round trip of the command sent now; see `pipeline.delay.link`), stepping once per 2 ms control tick.

Inputs, all computable at the operator station and all relative to the base estimate b (so one model
serves a 5 ms Wi-Fi path and a 1 s 4G path alike):
1. (x − b)/b, x the newest round-trip sample;
2. max(0, age − x − 2·period)/b: how overdue the next echo is (the packet age that explains bursts);
3. (T2 − T1 − its running minimum)/b: the forward path's apparent one-way delay with the clock offset
   removed by the running minimum (as LEDBAT does); drift remains, ppm × seconds;
4. the same for the backward path, T4 − T3.
Each is compressed by sign·log(1 + |v|) (the real traces' tails reach 2000× the median).

Output: estimate = b·(1 + g). The GRU steps every 5 control ticks (10 ms) and its correction is held in
between; the base estimate updates every tick. The GRU and its head have no bias terms, so when the inputs
are zero (a constant delay observed every tick) the hidden state stays zero and the correction is exactly
zero; and the head starts at zero, so before training the estimator *is* its base, and training can only
move it where the loss says so.

Trained on the loss it is scored by: the absolute error |b(1 + g) − y| in seconds, each session weighted
by 1/(its group's median target) so that a 1 s path does not drown a 5 ms one (within a group that is
exactly the scored MAE, across groups the pooled score the choices are made by). Float64, one thread,
deterministic algorithms, so one seed gives one model. The epoch kept is the one best on validation
(epoch 0, the base itself, included), and the stage keeps the seed best on validation.

In the loop the estimator steps in plain numpy float64 (`NumpyGRU`): the same answer as torch to 1e-12,
without a torch call per tick.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable

import numpy as np
import torch
from torch import nn

from pipeline.delay.baselines import OnlineEstimator, StationTick

FEATURES = ("sample_vs_base", "overdue_age", "forward_apparent_excess", "backward_apparent_excess")


def _compress(v: np.ndarray) -> np.ndarray:
    return np.nan_to_num(np.sign(v) * np.log1p(np.abs(v)), nan=0.0, posinf=0.0, neginf=0.0)


def features(obs: dict[str, np.ndarray], base_s: np.ndarray, period_s: float) -> np.ndarray:
    """(ticks, 4) inputs from the station's observations and the base estimate."""
    x = obs["rtt_s"]
    with np.errstate(invalid="ignore", divide="ignore"):
        f1 = (x - base_s) / base_s
        f2 = np.maximum(0.0, obs["age_s"] - x - 2 * period_s) / base_s
        fwd = obs["fwd_apparent_s"]
        bwd = obs["bwd_apparent_s"]
        f3 = (fwd - np.fmin.accumulate(np.where(np.isnan(fwd), np.inf, fwd))) / base_s
        f4 = (bwd - np.fmin.accumulate(np.where(np.isnan(bwd), np.inf, bwd))) / base_s
    return _compress(np.column_stack([f1, f2, f3, f4]))


class DelayGRU(nn.Module):
    """A bias-free GRU and linear head: features (batch, time, 4) → relative correction g (batch, time)."""

    def __init__(self, hidden: int = 16):
        super().__init__()
        self.gru = nn.GRU(len(FEATURES), hidden, batch_first=True, bias=False)
        self.head = nn.Linear(hidden, 1, bias=False)
        nn.init.zeros_(self.head.weight)  # a correction that starts at zero: the base estimator itself

    def forward(self, x: torch.Tensor, h: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        out, h = self.gru(x, h)
        return self.head(out).squeeze(-1), h


STEP_TICKS = 5  # the GRU steps every 5 control ticks (10 ms, the seed's encoder rate); the base every tick
CHUNK_STEPS = 100  # training sequences: 1 s of GRU steps ...
BURN_IN_STEPS = 25  # ... of which the first 0.25 s only warm the state up (not scored)


def _decimate(
    x: np.ndarray, ratio: np.ndarray, mask: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """GRU-rate inputs (every STEP_TICKS-th tick) and per-step groups of the ticks its output is held over."""
    e, t, _ = x.shape
    steps = -(-t // STEP_TICKS)
    pad = steps * STEP_TICKS - t
    r = np.pad(np.nan_to_num(ratio), ((0, 0), (0, pad))).reshape(e, steps, STEP_TICKS)
    m = np.pad(mask.astype(float), ((0, 0), (0, pad))).reshape(e, steps, STEP_TICKS)
    return x[:, ::STEP_TICKS], r, m


def _chunks(steps: int) -> list[int]:
    """Chunk starts so that every step after the first burn-in is scored exactly once."""
    if steps <= CHUNK_STEPS:
        return [0]
    starts = list(range(0, steps - CHUNK_STEPS + 1, CHUNK_STEPS - BURN_IN_STEPS))
    if starts[-1] + CHUNK_STEPS < steps:
        starts.append(steps - CHUNK_STEPS)
    return starts


def train(
    x: np.ndarray,
    ratio: np.ndarray,
    mask: np.ndarray,
    weight: np.ndarray,
    hidden: int,
    epochs: int,
    lr: float,
    batch_chunks: int,
    seed: int,
    validate: Callable[[DelayGRU], float] | None = None,
    progress: Callable[[int, float, float], None] | None = None,
) -> tuple[DelayGRU, dict]:
    """x: (sessions, ticks, 4); ratio: target / base − 1; mask: the ticks that count (post warm-up, base
    defined); weight: per tick, base / (its group's median target), so that weight·|g − ratio| is the
    absolute error |b(1 + g) − y| over the group's scale. Truncated back-propagation: 1 s chunks from a zero
    state, the first 0.25 s unscored (at inference it runs over the whole session). `validate(model)` scores
    a model on validation (lower is better); the epoch kept is the best one, epoch 0 (the base) included.
    Returns the model and its training record."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        torch.manual_seed(seed)
        torch.use_deterministic_algorithms(True)
        model = DelayGRU(hidden).double()
        optimiser = torch.optim.Adam(model.parameters(), lr=lr)
        w = np.where(mask, np.nan_to_num(weight), 0.0)
        xd, rd, md = _decimate(x, ratio, w)
        starts = _chunks(xd.shape[1])
        length = min(CHUNK_STEPS, xd.shape[1])
        X = torch.from_numpy(np.concatenate([xd[:, s : s + length] for s in starts]).astype(np.float64))
        R = torch.from_numpy(np.concatenate([rd[:, s : s + length] for s in starts]))
        M = np.concatenate([md[:, s : s + length] for s in starts])
        if len(starts) > 1:
            M[len(x) :, :BURN_IN_STEPS] = 0.0  # every chunk but the sessions' first: burn-in unscored
        keep = M.sum(axis=(1, 2)) > 0  # chunks of padding or of warm-up only teach nothing
        X, R, M = X[keep], R[keep], torch.from_numpy(M[keep])
        total_weight = torch.clamp(torch.sum(M), min=1e-12)
        generator = torch.Generator().manual_seed(seed)
        history = []
        best_score = validate(model) if validate is not None else np.inf
        best_epoch, best_state = 0, copy.deepcopy(model.state_dict())
        for epoch in range(1, epochs + 1):
            order = torch.randperm(len(X), generator=generator)
            total = 0.0
            for start in range(0, len(X), batch_chunks):
                index = order[start : start + batch_chunks]
                optimiser.zero_grad()
                g, _ = model(X[index])
                weights = M[index]
                # the batch's share of the training loss, so that the step size does not depend on the batch
                loss = (
                    torch.sum(torch.abs(g[..., None] - R[index]) * weights)
                    / total_weight
                    * len(X)
                    / len(index)
                )
                loss.backward()
                optimiser.step()
                total += float(loss.detach()) * len(index) / len(X)
            score = validate(model) if validate is not None else -epoch
            history.append(
                {"epoch": epoch, "train_loss": round(total, 6), "validation": round(float(score), 6)}
            )
            if score < best_score:
                best_score, best_epoch, best_state = score, epoch, copy.deepcopy(model.state_dict())
            if progress is not None:
                progress(epoch, total, float(score))
        model.load_state_dict(best_state)
    finally:
        torch.set_num_threads(threads)
    return model.eval(), {"best_epoch": best_epoch, "validation": float(best_score), "history": history}


def predict(model: DelayGRU, x: np.ndarray, base_s: np.ndarray) -> np.ndarray:
    """Estimates (s) for (episodes, ticks, 4) features and (episodes, ticks) base estimates: the GRU runs
    over each whole episode at its step rate, its correction held until its next step."""
    with torch.no_grad():
        g, _ = model(torch.from_numpy(x[:, ::STEP_TICKS].astype(np.float64)))
    held = np.repeat(g.numpy(), STEP_TICKS, axis=1)[:, : x.shape[1]]
    return base_s * (1.0 + held)


class NumpyGRU:
    """One step of the trained bias-free GRU and its head in numpy float64 (torch's equations, gates r, z, n
    stacked in that order): r = σ(W_ir x + W_hr h), z = σ(W_iz x + W_hz h), n = tanh(W_in x + r ⊙ W_hn h),
    h' = (1 − z) ⊙ n + z ⊙ h, g = w·h'."""

    def __init__(self, model: DelayGRU):
        with torch.no_grad():
            self.w_ih = model.gru.weight_ih_l0.detach().double().numpy().copy()
            self.w_hh = model.gru.weight_hh_l0.detach().double().numpy().copy()
            self.head = model.head.weight.detach().double().numpy()[0].copy()
        self.hidden = self.w_hh.shape[1]

    def step(self, x: np.ndarray, h: np.ndarray) -> tuple[float, np.ndarray]:
        n = self.hidden
        gi = self.w_ih @ x
        gh = self.w_hh @ h
        r = 1.0 / (1.0 + np.exp(-(gi[:n] + gh[:n])))
        z = 1.0 / (1.0 + np.exp(-(gi[n : 2 * n] + gh[n : 2 * n])))
        cand = np.tanh(gi[2 * n :] + r * gh[2 * n :])
        h_next = (1.0 - z) * cand + z * h
        return float(self.head @ h_next), h_next


class GRUDelayEstimator(OnlineEstimator):
    """The GRU online: reset() at a session's start, then update(tick) once per control tick returns the
    estimated round trip (s) of the command sent at that tick. `base` is the base estimator's online form.

    `update` is the loop's per-tick cost (`Teleop` calls it through `pipeline.rl.estimator`), so on a GRU
    tick it adds as little as it can to the bare `NumpyGRU.step` (`flexid bench delay-step` measures the
    ratio): the four features in Python float arithmetic (IEEE, the same bits as numpy's), a non-finite
    feature set to zero before the compression (where `_compress` would have mapped its NaN/inf to zero),
    and the compression by the same numpy ufuncs `features` uses, so the estimates are bit for bit those of
    the vectorised features (tests/test_delay.py)."""

    def __init__(self, model: DelayGRU, base: OnlineEstimator, period_s: float):
        self.model, self.base, self.period_s = model, base, period_s
        self.step = NumpyGRU(model)
        self.reset()

    def reset(self) -> None:
        self.base.reset()
        self.h = np.zeros(self.step.hidden)
        self.fwd_min = self.bwd_min = math.inf
        self.g = 0.0
        self.k = 0

    def _inputs(self, tick: StationTick, b: float) -> np.ndarray:
        """The compressed features of this tick (what `_compress(features(...))` gives for it)."""
        if b == 0.0:  # numpy's division by zero (inf/nan, then zero) where Python's would raise
            with np.errstate(invalid="ignore", divide="ignore"):
                raw = np.array(
                    [
                        (tick.rtt_s - b) / np.float64(b),
                        max(0.0, tick.age_s - tick.rtt_s - 2 * self.period_s) / np.float64(b),
                        (tick.fwd_apparent_s - self.fwd_min) / np.float64(b),
                        (tick.bwd_apparent_s - self.bwd_min) / np.float64(b),
                    ]
                )
            return _compress(raw)
        raw = [
            (tick.rtt_s - b) / b,
            max(0.0, tick.age_s - tick.rtt_s - 2 * self.period_s) / b,
            (tick.fwd_apparent_s - self.fwd_min) / b,
            (tick.bwd_apparent_s - self.bwd_min) / b,
        ]
        f = np.array([v if math.isfinite(v) else 0.0 for v in raw])
        magnitude = np.abs(f)
        np.log1p(magnitude, out=magnitude)
        magnitude *= np.sign(f)
        return magnitude

    def update(self, tick: StationTick) -> float:
        b = float(self.base.update(tick))
        if tick.fwd_apparent_s == tick.fwd_apparent_s:  # not NaN (a reply has arrived)
            self.fwd_min = min(self.fwd_min, tick.fwd_apparent_s)
            self.bwd_min = min(self.bwd_min, tick.bwd_apparent_s)
        if self.k % STEP_TICKS == 0:
            self.g, self.h = self.step.step(self._inputs(tick, b), self.h)
        self.k += 1
        return b * (1.0 + self.g)


def save(folder, model: DelayGRU, base, cfg, seed: int, metrics: dict) -> None:
    """models/delay_rnn: the weights (safetensors), config.json (architecture with its base, trainer) and the
    stage's metrics, written to a temporary folder and renamed."""
    import json
    from pathlib import Path

    from safetensors.torch import save_file

    from pipeline import __version__
    from pipeline.fsutil import atomic_dir

    config = {
        "kind": "delay_rnn",
        "created_by": f"flexid {__version__} fit-delay",
        "architecture": {
            "type": "GRU (no bias) + linear head (no bias, initialised at zero): a relative correction g, "
            "estimate = base·(1 + g)",
            "hidden": cfg.hidden,
            "features": list(FEATURES),
            "base": {"name": base.name, "params": dict(base.params)},
            "control_period_s": base_period(metrics),
            "output": "round trip of the command sent at this tick, s (see metrics 'target')",
        },
        "trainer": {
            "name": "Adam, absolute error over each group's median target, float64, one thread; epoch and seed "
            "chosen on validation",
            "epochs": cfg.epochs,
            "lr": cfg.lr,
            "batch_chunks": cfg.batch_chunks,
            "seed": seed,
        },
        "training": {"traces": cfg.train_traces, "regimes": cfg.regimes},
    }
    with atomic_dir(Path(folder)) as tmp:
        save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(tmp / "model.safetensors"))
        (tmp / "config.json").write_text(json.dumps(config, indent=2) + "\n")
        (tmp / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")


def base_period(metrics: dict) -> float:
    return float(metrics["control_period_ms"]) * 1e-3


def load(model_dir) -> tuple[DelayGRU, dict]:
    """The trained GRU and its config (which names its base baseline) from models/delay_rnn."""
    from pipeline.nn.export import read_model_files

    config, state = read_model_files(model_dir)  # verified against its manifest, a damaged file one line
    model = DelayGRU(config["architecture"]["hidden"]).double()
    model.load_state_dict(state)
    return model.eval(), config


def load_estimator(model_dir) -> GRUDelayEstimator:
    """The trained estimator, ready for a controller: `TeleopEnv(config, estimator=load_estimator(path))`,
    or `est.reset()` then `est.update(tick)` once per 2 ms tick → round trip of the command sent now (s)."""
    from pipeline.delay.baselines import Choice

    model, config = load(model_dir)
    arch = config["architecture"]
    base = Choice(arch["base"]["name"], tuple(arch["base"]["params"].items())).online(
        arch["control_period_s"]
    )
    return GRUDelayEstimator(model, base, arch["control_period_s"])
