"""The GRU as a correction over the base estimator (`pipeline.nn.delay_rnn`): its inputs from sessions,
one model per seed trained on the training sessions with the epoch chosen on validation, and the seed best
on validation as the model."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from pipeline.delay import baselines
from pipeline.delay.episodes import Session
from pipeline.delay.scoring import relative_mae, scale_of
from pipeline.nn import delay_rnn


def gru_inputs(
    sessions: list[Session], base: baselines.Choice
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Stacked features, base estimates, target ratios (target / base − 1) and score masks, (sessions ×
    ticks), shorter sessions padded at the end (features 0, base NaN, mask False)."""
    xs, bs, rs, ms = [], [], [], []
    for s in sessions:
        obs = s.log.observed()
        b = base.run(obs, s.log.period_s)
        xs.append(delay_rnn.features(obs, b, s.log.period_s))
        bs.append(b)
        with np.errstate(invalid="ignore", divide="ignore"):
            rs.append(s.log.target_rtt_s / b - 1.0)
        ms.append(s.scored & np.isfinite(b) & (b > 0))
    length = max(len(b) for b in bs)

    def pad(v: np.ndarray, fill: float) -> np.ndarray:
        width = [(0, length - len(v))] + [(0, 0)] * (v.ndim - 1)
        return np.pad(v, width, constant_values=fill)

    return (
        np.stack([pad(v, 0.0) for v in xs]),
        np.stack([pad(v, np.nan) for v in bs]),
        np.stack([pad(v, np.nan) for v in rs]),
        np.stack([pad(v, False) for v in ms]),
    )


def estimates(
    model: delay_rnn.DelayGRU, inputs: tuple[np.ndarray, ...], sessions: list[Session]
) -> list[np.ndarray]:
    x, b, _, _ = inputs
    out = delay_rnn.predict(model, x, b)
    return [out[i, : len(s.log)] for i, s in enumerate(sessions)]


def train_seeds(
    train: list[Session],
    validation: list[Session],
    base: baselines.Choice,
    seeds: list[int],
    seed_offset: int,
    settings: dict,
    progress: Callable[[int], Callable[[int, float, float], None]] | None = None,
) -> tuple[list[delay_rnn.DelayGRU], list[dict]]:
    """One GRU per seed (settings: hidden, epochs, lr, batch_chunks), each with its epoch chosen on the
    validation sessions by the pooled relative MAE (the score every choice is made by)."""
    x, b, ratio, mask = gru_inputs(train, base)
    scale = scale_of(train)
    weight = b / np.array([scale[s.group] for s in train])[:, None]
    val_inputs = gru_inputs(validation, base)

    def validate(model: delay_rnn.DelayGRU) -> float:
        return relative_mae(estimates(model, val_inputs, validation), validation)

    models, records = [], []
    for seed in seeds:
        model, record = delay_rnn.train(
            x,
            ratio,
            mask,
            weight,
            settings["hidden"],
            settings["epochs"],
            settings["lr"],
            settings["batch_chunks"],
            seed_offset + seed,
            validate=validate,
            progress=progress(seed) if progress else None,
        )
        models.append(model)
        records.append({"seed": seed, **record})
    return models, records


def network_held_out(
    train: list[Session],
    validation: list[Session],
    held: list[Session],
    base: baselines.Choice,
    seed: int,
    seed_offset: int,
    settings: dict,
) -> list[np.ndarray]:
    """The GRU's estimates on each held-out session (`pipeline.delay.selection.network_folds`) from a GRU
    trained, and its epoch chosen, without any session of that session's trace: what the GRU does on a
    network it never saw, the question a test trace asks. One model per held-out trace, on the model's
    seed (the seed is chosen among full models; a fold re-asks only whether the GRU transfers)."""
    out: list[np.ndarray | None] = [None] * len(held)
    for fold in sorted({s.fold for s in held}):
        fold_train = [s for s in train if s.fold != fold]
        fold_validation = [s for s in validation if s.fold != fold]
        models, _ = train_seeds(fold_train, fold_validation, base, [seed], seed_offset, settings)
        idx = [i for i, s in enumerate(held) if s.fold == fold]
        sessions = [held[i] for i in idx]
        for i, points in zip(idx, estimates(models[0], gru_inputs(sessions, base), sessions), strict=True):
            out[i] = points
    return out  # type: ignore[return-value]
