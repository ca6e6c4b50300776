"""What the estimators' MAE is divided by on the synthetic regimes: the bound where there is one
(constant, variable) and a reference predictor where there is not (burst).

The oracle knows more than the station: the true one-way delays (no clock offset) of the newest echoed
command and of the newest reply, the regime's law and its parameters, and for the burst regime how long
the current spells have lasted. Given that, it predicts the round trip of the command sent now,
d_f(t_k) + d_b(t_m(k)), by the conditional median (optimal for absolute error).

- `variable` (Ornstein–Uhlenbeck, mean μ, spread σ, time scale τ): given d observed Δ before, the delay is
  Gaussian with mean μ + (d − μ)·e^(−Δ/τ) and variance σ²·(1 − e^(−2Δ/τ)); the round trip adds the two
  directions' independent Gaussians, so its MAE has the closed form sqrt(Σ σ²(1 − e^(−2Δ/τ)))·sqrt(2/π).
  For a Gaussian process this conditional median given the newest observations is the best any predictor
  can do (the older ones add nothing: OU is Markov), so it is a bound; a test checks that the station's
  OU one-line predictor reaches it within 2 %, so the bound and the scoring agree.
- `constant`: exact (MAE 0).
- `burst` (alternating two levels, spells of uniform length): the posterior over the levels given the
  spells' ages, by dynamic programming over the renewal process (`level_table`), and for the round trip
  the median over the level pairs. It is NOT a bound: it approximates the censoring (the levels of the
  commands after the first unanswered one are taken as its own) and the age of an unseen backward spell,
  so a predictor that uses everything the station has seen, including how long no newer reply has come,
  can beat it (issue 23: 68.9 ms against its 71.1). It is reported as the "reference" predictor.
"""

from __future__ import annotations

import functools

import numpy as np

from pipeline.delay.link import StationLog
from pipeline.sim.network import RegimeShape

SQRT_2_OVER_PI = float(np.sqrt(2 / np.pi))
# what the oracle's prediction is called in the metrics, per regime: a bound only where it is one
NAME = {"constant": "bound", "variable": "bound", "burst": "reference"}


def ou_conditional_mean(observed_s: np.ndarray, lag_s: np.ndarray, mean_s: float, tau_s: float) -> np.ndarray:
    return mean_s + (observed_s - mean_s) * np.exp(-lag_s / tau_s)


def ou_mae(lag_s: np.ndarray, sigma_s: float, tau_s: float) -> np.ndarray:
    """The closed-form MAE of the conditional mean of one OU delay observed lag_s before."""
    return sigma_s * np.sqrt(1 - np.exp(-2 * np.asarray(lag_s) / tau_s)) * SQRT_2_OVER_PI


@functools.lru_cache(maxsize=4)
def level_table(spell_lo: int, spell_hi: int, horizon: int) -> np.ndarray:
    """P(same level after h ticks | the current spell is a ticks old), shape (spell_hi, horizon + 1), for
    spells of L ticks, L uniform on spell_lo … spell_hi − 1 (as `network.burst_path` draws them)."""
    ages = np.arange(spell_hi)
    lengths = np.arange(spell_lo, spell_hi)
    survive = np.array([(lengths > a).mean() for a in range(spell_hi + 1)])  # P(L > a)
    with np.errstate(invalid="ignore", divide="ignore"):
        cont = np.where(survive[:-1] > 0, survive[1:] / survive[:-1], 0.0)  # P(L > a+1 | L > a)
    # state: probability of (same level, age) and (other level, age) for every starting age at once
    same = np.zeros((spell_hi, spell_hi))
    same[ages, ages] = 1.0
    other = np.zeros_like(same)
    table = np.empty((spell_hi, horizon + 1))
    table[:, 0] = 1.0
    for h in range(1, horizon + 1):
        stay_same, stay_other = same * cont, other * cont
        switch_to_other = (same * (1 - cont)).sum(axis=1)
        switch_to_same = (other * (1 - cont)).sum(axis=1)
        same = np.zeros_like(same)
        other = np.zeros_like(other)
        same[:, 1:] = stay_same[:, :-1]
        other[:, 1:] = stay_other[:, :-1]
        same[:, 0] = switch_to_same
        other[:, 0] = switch_to_other
        table[:, h] = same.sum(axis=1)
    return table


def weighted_median(values: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Row-wise weighted median of (n, k) values."""
    order = np.argsort(values, axis=1)
    v = np.take_along_axis(values, order, axis=1)
    w = np.take_along_axis(weights, order, axis=1)
    cumulative = np.cumsum(w, axis=1)
    index = np.argmax(cumulative >= 0.5 * cumulative[:, -1:] - 1e-12, axis=1)
    return v[np.arange(len(v)), index]


def predict(
    regime: str,
    log: StationLog,
    shape: RegimeShape,
    forward_age_ticks: np.ndarray | None = None,
    backward_age_ticks: np.ndarray | None = None,
    loss: float = 0.0,
) -> tuple[np.ndarray, np.ndarray | None]:
    """The oracle's prediction of the target per tick, and (variable only) its closed-form expected absolute
    error per tick. For the burst regime, pass the spells' ages per tick of each direction."""
    dt = log.period_s
    k = np.arange(len(log))
    have = log.echo_seq >= 0
    e = np.maximum(log.echo_seq, 0)
    m = np.maximum(log.reply_seq, 0)
    # true delays of the newest echoed command and of the newest reply (the full truth arrays are longer
    # than the log only by the look-ahead; indices e, m are always inside the log)
    f_obs = log.true_forward_s[e]
    b_obs = log.true_backward_s[m]
    lag_f = (k - e) * dt
    if regime == "constant":
        return np.where(have, 2 * shape.constant_s, np.nan), None
    if regime == "variable":
        mu, sigma, tau = shape.variable_mean_s, shape.variable_sigma_s, shape.variable_correlation_s
        f_hat = ou_conditional_mean(f_obs, lag_f, mu, tau)
        robot_tick = np.ceil(k + f_hat / dt - 1e-9)
        lag_b = (robot_tick - m) * dt
        b_hat = ou_conditional_mean(b_obs, lag_b, mu, tau)
        mae = np.sqrt(ou_mae(lag_f, sigma, tau) ** 2 + ou_mae(lag_b, sigma, tau) ** 2)
        return np.where(have, f_hat + b_hat, np.nan), np.where(have, mae, np.nan)
    if regime == "burst":
        if forward_age_ticks is None or backward_age_ticks is None:
            raise ValueError("the burst oracle needs the spells' ages")
        return burst_predict(log, shape, forward_age_ticks, backward_age_ticks, loss), None
    raise ValueError(f"no oracle for regime {regime!r} (the real traces have no known bound or reference)")


def burst_predict(
    log: StationLog, shape: RegimeShape, forward_age: np.ndarray, backward_age: np.ndarray, loss: float
) -> np.ndarray:
    """The burst regime's posterior median of the round trip of command k, over the levels of: the forward
    path at command e+1 (the first unanswered one) and at k, and the backward path at the robot ticks that
    answer e+1 and k; given the levels and spell ages at the newest echo e and the newest reply m, and the
    fact that e+1 has not come back by now (censoring: the information the packet age carries). A
    combination under which e+1 and the n − 1 commands after it would have been back keeps weight
    (2·loss)^n (each lost one way or the other). Approximations: the levels of e+2 … k are taken as e+1's
    for the censoring, and after an unseen switch of the backward path the new spell's age is taken as
    half the interval it happened in."""
    dt = log.period_s
    k = np.arange(len(log))
    have = log.echo_seq >= 0
    e = np.maximum(log.echo_seq, 0)
    m = np.maximum(log.reply_seq, 0)
    levels = np.asarray(shape.burst_s)
    lo, hi = (max(1, round(s / dt)) for s in shape.spell_s)  # as network.spell_ticks draws them
    horizon = int(np.ceil(2 * levels.max() / dt)) + 8
    table = level_table(lo, hi, horizon)

    def p_same(age: np.ndarray, h: np.ndarray) -> np.ndarray:
        return table[np.clip(age, 0, hi - 1), np.clip(h, 0, horizon)]

    f_e = log.true_forward_s[e]
    b_m = log.true_backward_s[m]
    f_other = np.where(np.isclose(f_e, levels[0]), levels[1], levels[0])
    b_other = np.where(np.isclose(b_m, levels[0]), levels[1], levels[0])
    a_f, a_b = forward_age[e], backward_age[m]
    p1_same = p_same(a_f, np.ones_like(k))
    h_k1 = k - (e + 1)
    values, weights = [], []
    for f1_same in (True, False):
        f1 = f_e if f1_same else f_other
        w_f1 = p1_same if f1_same else 1 - p1_same
        age_f1 = a_f + 1 if f1_same else np.zeros_like(a_f)
        pk_same = p_same(age_f1, h_k1)
        r1 = np.ceil(e + 1 + f1 / dt - 1e-9).astype(np.int64)
        h_b1 = np.maximum(r1 - m, 0)
        pb1_same = p_same(a_b, h_b1)
        for fk_same in (True, False):
            fk = f1 if fk_same else np.where(np.isclose(f1, levels[0]), levels[1], levels[0])
            w_fk = pk_same if fk_same else 1 - pk_same
            rk = np.ceil(k + fk / dt - 1e-9).astype(np.int64)
            for b1_same in (True, False):
                b1 = b_m if b1_same else b_other
                w_b1 = pb1_same if b1_same else 1 - pb1_same
                age_b1 = a_b + h_b1 if b1_same else h_b1 // 2
                # the censoring: e+1's reply, sent at robot tick r1, has not arrived by tick k, nor (under
                # the same levels) have the commands after it that would be back by now: each of those
                # n had to be lost one way or the other, probability (2·loss)^n
                overdue_ticks = np.floor((k * dt - (r1 * dt + b1)) / dt + 1e-9)
                back_by_now = (overdue_ticks >= 0) & (h_k1 >= 0)
                w_c = np.where(back_by_now, (2 * loss) ** np.maximum(overdue_ticks + 1, 1), 1.0)
                h2 = rk - r1
                chained = p_same(age_b1, h2)  # B_k given B1 (r_k after r1)
                direct = p_same(a_b, rk - m)  # B_k given b at m (r_k before r1)
                for bk_same in (True, False):
                    if bk_same:
                        bk_ch, w_ch = b1, chained
                        bk_dir, w_dir = b_m, direct
                    else:
                        bk_ch = np.where(np.isclose(b1, levels[0]), levels[1], levels[0])
                        w_ch = 1 - chained
                        bk_dir, w_dir = b_other, 1 - direct
                    after = h2 >= 0
                    bk = np.where(after, bk_ch, bk_dir)
                    w_bk = np.where(after, w_ch, w_dir)
                    values.append(fk + bk)
                    weights.append(w_f1 * w_fk * w_b1 * w_bk * w_c)
    w = np.column_stack(weights)
    w = np.where(w.sum(axis=1, keepdims=True) > 0, w, 1.0)
    guess = weighted_median(np.column_stack(values), w)
    return np.where(have, guess, np.nan)
