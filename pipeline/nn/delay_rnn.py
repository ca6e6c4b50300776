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
between; the base estimate updates every tick. The GRU and its head have no bias terms, so when the inputs are zero (a
constant delay observed every tick) the hidden state stays zero and the correction is exactly zero: a
constant delay costs it nothing. Trained on relative absolute error |b(1+g) − y|/b, in float64, one
thread, deterministic algorithms, so one seed gives one model; the stage trains several seeds and reports
the spread.
"""

from __future__ import annotations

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
    hidden: int,
    epochs: int,
    lr: float,
    batch_episodes: int,
    seed: int,
    progress=None,
) -> DelayGRU:
    """x: (episodes, ticks, 4); ratio: target / base − 1; mask: the ticks that count (post warm-up, base
    defined). Minimises the mean of |g − ratio| over the masked ticks, g held over the ticks between GRU
    steps. Truncated back-propagation: 1 s chunks from a zero state, the first 0.25 s unscored (the GRU's
    memory is short; at inference it runs over the whole episode)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        torch.manual_seed(seed)
        torch.use_deterministic_algorithms(True)
        model = DelayGRU(hidden).double()
        optimiser = torch.optim.Adam(model.parameters(), lr=lr)
        xd, rd, md = _decimate(x, ratio, mask)
        starts = _chunks(xd.shape[1])
        length = min(CHUNK_STEPS, xd.shape[1])
        X = torch.from_numpy(np.concatenate([xd[:, s : s + length] for s in starts]).astype(np.float64))
        R = torch.from_numpy(np.concatenate([rd[:, s : s + length] for s in starts]))
        M = np.concatenate([md[:, s : s + length] for s in starts])
        if len(starts) > 1:
            M[len(x) :, :BURN_IN_STEPS] = 0.0  # every chunk but the episodes' first: burn-in unscored
        M = torch.from_numpy(M)
        batch = batch_episodes * len(starts)
        generator = torch.Generator().manual_seed(seed)
        for epoch in range(epochs):
            order = torch.randperm(len(X), generator=generator)
            total = 0.0
            for start in range(0, len(X), batch):
                index = order[start : start + batch]
                optimiser.zero_grad()
                g, _ = model(X[index])
                weight = M[index]
                loss = torch.sum(torch.abs(g[..., None] - R[index]) * weight) / torch.clamp(
                    torch.sum(weight), min=1
                )
                loss.backward()
                optimiser.step()
                total += float(loss.detach()) * len(index)
            if progress is not None:
                progress(epoch, total / len(X))
    finally:
        torch.set_num_threads(threads)
    return model.eval()


def predict(model: DelayGRU, x: np.ndarray, base_s: np.ndarray) -> np.ndarray:
    """Estimates (s) for (episodes, ticks, 4) features and (episodes, ticks) base estimates: the GRU runs
    over each whole episode at its step rate, its correction held until its next step."""
    with torch.no_grad():
        g, _ = model(torch.from_numpy(x[:, ::STEP_TICKS].astype(np.float64)))
    held = np.repeat(g.numpy(), STEP_TICKS, axis=1)[:, : x.shape[1]]
    return base_s * (1.0 + held)


class GRUDelayEstimator(OnlineEstimator):
    """The GRU online: reset() at an episode's start, then update(tick) once per control tick returns the
    estimated round trip (s) of the command sent at that tick. `base` is the best baseline's online form."""

    def __init__(self, model: DelayGRU, base: OnlineEstimator, period_s: float):
        self.model, self.base, self.period_s = model, base, period_s
        self.reset()

    def reset(self) -> None:
        self.base.reset()
        self.h: torch.Tensor | None = None
        self.fwd_min = self.bwd_min = np.inf
        self.g = 0.0
        self.k = 0

    def update(self, tick: StationTick) -> float:
        b = self.base.update(tick)
        if not np.isnan(tick.fwd_apparent_s):
            self.fwd_min = min(self.fwd_min, tick.fwd_apparent_s)
            self.bwd_min = min(self.bwd_min, tick.bwd_apparent_s)
        with np.errstate(invalid="ignore", divide="ignore"):
            f = np.array(
                [
                    (tick.rtt_s - b) / b,
                    max(0.0, tick.age_s - tick.rtt_s - 2 * self.period_s) / b,
                    (tick.fwd_apparent_s - self.fwd_min) / b,
                    (tick.bwd_apparent_s - self.bwd_min) / b,
                ]
            )
        if self.k % STEP_TICKS == 0:
            x = torch.from_numpy(_compress(f)[None, None, :])
            with torch.no_grad():
                g, self.h = self.model(x, self.h)
            self.g = float(g[0, 0])
        self.k += 1
        return float(b * (1.0 + self.g))


def load(model_dir) -> tuple[DelayGRU, dict]:
    """The trained GRU and its config (which names its base baseline) from models/delay_rnn."""
    import json
    from pathlib import Path

    from safetensors.torch import load_file

    config = json.loads((Path(model_dir) / "config.json").read_text())
    model = DelayGRU(config["architecture"]["hidden"]).double()
    model.load_state_dict(load_file(str(Path(model_dir) / "model.safetensors")))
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
