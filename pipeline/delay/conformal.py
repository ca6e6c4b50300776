"""An upper bound on the round trip with online-calibrated coverage: adaptive conformal inference (ACI;
Gibbs & Candès, "Adaptive conformal inference under distribution shift", NeurIPS 2021) over a point
estimator, run at the station like the estimator itself.

Why ACI: a passivity or robust scheme needs a delay it will not exceed (a bound), not a median, and on a
network it has never seen no offline calibration holds (split conformal calibrated on the training traces
covers 80–99 % on unseen ones, issue 23). ACI keeps the long-run miss rate at α on any sequence by moving
its working level α_t after every observed miss: α_{t+1} = α_t + γ·(α − miss_t).

At the station, per control tick k:
- the score of a labelled command is its residual y − ŷ (s). Each station calibrates on its own recent
  residuals, so absolute scores serve a 5 ms and a 1 s path alike (the step size γ acts on the miss rate,
  which has no unit); relative ones would blow the bound up wherever the point estimate is far below the
  truth (a 20 ms estimate at the start of a 600 ms burst is a residual of 30 estimates). The label y of command e is the first round-trip sample that echoes e (what the
  station measures); ŷ is the point estimate it issued when it sent e. The commands between two echoed
  ones were overtaken (newest-wins) or lost, and their feedback is the echo that came back: they are
  labelled y_e + (e − e')·period. Without that, the commands sent into a stall, which all drain together
  and are answered by the newest one only, would never be labelled, and the bound would never learn that
  it missed them. Labels come about one round trip late, so the update uses the misses as they become
  known (delayed feedback), which keeps the guarantee up to the delay's length;
- the bound issued for the command sent now is ŷ_k + Q_k, Q_k the empirical (1 − α_t) quantile of the
  scores labelled in the last `window_s` seconds. When α_t ≤ 0 Gibbs & Candès issue an infinite bound; a
  controller cannot use one, so this issues the largest score in the window (the bound then covers every
  recent residual), and for α_t ≥ 1 the smallest.

Resolution. A round trip is read to a resolution r (the real traces hold whole milliseconds; a station's
timestamps have one too), so a reading y stands for a round trip somewhere in [y − r/2, y + r/2], placed
uniformly (the randomised probability integral transform for discrete observations; Czado, Gneiting &
Held 2009, Biometrics 65). A bound b covers it with probability clip((b − y)/r + 1/2, 0, 1)
(`covered_fraction`), and the scores are dequantised the same way (y + r·(u − 1/2), u a fixed
low-discrepancy sequence, so one trace gives one bound). Without this a constant delay has residuals all
zero and every bound at or above the point covers 100 %, whatever α asks; with it a constant delay is
covered 95 % by the point plus 0.45 r. Where the spread is many r wide (every regime but the constant
one) the fraction is the plain indicator to within r over the spread. ACI holds the miss rate of the
labels at α; with 1 % loss per direction about 2 % of commands are labelled by a later echo plus the
periods between (above their own round trip), misses among labels that are covers of the target, so the
constant regime's target coverage sits near 0.965, not 0.95.
"""

from __future__ import annotations

import numpy as np

QUANTILE_STEP_S = 0.05  # the station recomputes its quantile every 50 ms (the bound itself moves every tick)
# a bound counts as covering within 10 µs: the station measures round trips on its own clock, whose drift
# (±50 ppm) alone moves a 100 ms round trip by 5 µs; a controller acts on 2 ms ticks
COVER_TOLERANCE_S = 1e-5
GOLDEN = (np.sqrt(5.0) - 1.0) / 2.0  # the additive recurrence u_i = frac(1/2 + i·φ⁻¹): uniform, no seed


def covered_fraction(y_s: np.ndarray, bound_s: np.ndarray, resolution_s: float) -> np.ndarray:
    """The probability that the round trip read as y_s lies at or below the bound (NaN bound: 0). With a
    zero resolution the plain indicator y ≤ b (to COVER_TOLERANCE_S)."""
    bound = np.asarray(bound_s, dtype=float)
    if resolution_s <= 0:
        return np.where(np.isfinite(bound), (y_s <= bound + COVER_TOLERANCE_S).astype(float), 0.0)
    with np.errstate(invalid="ignore"):
        fraction = np.clip((bound - y_s) / resolution_s + 0.5, 0.0, 1.0)
    return np.where(np.isfinite(bound), fraction, 0.0)


def dequantise(y_s: np.ndarray, resolution_s: float) -> np.ndarray:
    """Readings spread uniformly over their resolution cell, deterministically (a low-discrepancy sequence
    over the label index)."""
    u = np.mod(0.5 + np.arange(len(y_s)) * GOLDEN, 1.0)
    return y_s + resolution_s * (u - 0.5)


def labels(observed: dict[str, np.ndarray], period_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The station's labels, in the order it learns them: (tick learnt, command, its round trip s). A first
    echo of command e labels e with the sample, and every unlabelled command before it with the sample plus
    how much earlier it was sent (overtaken or lost: the echo of e is their feedback)."""
    echo, new, rtt = observed["echo_seq"], observed["new"], observed["rtt_s"]
    newest_before = np.concatenate([[-1], np.maximum.accumulate(echo)[:-1]])
    first = np.flatnonzero(new & (echo >= 0) & (echo > newest_before))
    e = echo[first].astype(np.int64)
    previous = np.concatenate([[-1], e[:-1]])
    counts = e - previous  # commands previous+1 … e, settled by this echo
    tick = np.repeat(first, counts)
    command = np.repeat(e, counts) - (np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts))
    y = np.repeat(rtt[first], counts) + (np.repeat(e, counts) - command) * period_s
    return tick, command, y


def aci_upper(
    observed: dict[str, np.ndarray],
    point_s: np.ndarray,
    miss_rate: float,
    gamma: float,
    window_s: float,
    period_s: float,
    scale: str = "absolute",
    resolution_s: float = 0.0,
) -> np.ndarray:
    """The upper bound (s) per tick over `point_s` (NaN until the first labelled score). scale "absolute":
    scores y − ŷ, bound ŷ + Q; "age": scores (y − ŷ)/σ with σ = max(ŷ, age of the newest echo), bound
    ŷ + Q·σ, a bound that grows while no reply comes (a stall's remaining length grows with its age).
    Q and α_t are updated every QUANTILE_STEP_S from the labels learnt by then; the bound moves every tick
    with ŷ and σ. resolution_s: the readings' resolution (module doc); misses count fractionally, the
    expected miss of a reading within its cell (Gibbs & Candès's update needs only err_t in [0, 1])."""
    n = len(point_s)
    sigma = np.fmax(point_s, observed["age_s"]) if scale == "age" else np.ones(n)
    tick, command, y = labels(observed, period_s)
    ok = np.isfinite(point_s[command]) & (sigma[command] > 0)
    tick, command, y = tick[ok], command[ok], y[ok]
    score = (dequantise(y, resolution_s) - point_s[command]) / sigma[command]
    step = max(1, round(QUANTILE_STEP_S / period_s))
    window_ticks = max(1, round(window_s / period_s))
    bound = np.full(n, np.nan)
    alpha_t = miss_rate
    learnt = 0  # labels[:learnt] are known
    for k0 in range(0, n, step):
        upto = int(np.searchsorted(tick, k0, side="right"))
        if upto > learnt:  # the misses learnt since the last step move α_t (Gibbs & Candès, eq. 2)
            issued = bound[command[learnt:upto]]
            known = np.isfinite(issued)
            misses = 1.0 - covered_fraction(y[learnt:upto][known], issued[known], resolution_s)
            alpha_t += gamma * float(np.sum(miss_rate - misses))
            learnt = upto
        first = int(np.searchsorted(tick, k0 - window_ticks, side="right"))
        window = score[first:learnt]
        m = len(window)
        if m == 0:
            continue
        if alpha_t <= 0:
            q = window.max()
        elif alpha_t >= 1:
            q = window.min()
        else:  # the ⌈(1 − α)(m + 1)⌉-th smallest, the conformal quantile
            rank = min(m, int(np.ceil((1 - alpha_t) * (m + 1))))
            q = np.partition(window, rank - 1)[rank - 1]
        end = min(n, k0 + step)
        bound[k0:end] = point_s[k0:end] + q * sigma[k0:end]
    return bound


# a bound over the marginal model's (1 − α) quantile instead of over the chosen point (`pipeline.delay.marginal`)
MARGINAL_BOUND = "marginal_quantile"


def bound_over(
    setting: tuple[str, float],
    observed: dict[str, np.ndarray],
    point_s: np.ndarray,
    marginal_upper_s: np.ndarray | None,
    miss_rate: float,
    window_s: float,
    period_s: float,
    resolution_s: float,
) -> np.ndarray:
    """The bound of one setting (scale, γ): ACI over the chosen point with that score scale, or, for
    MARGINAL_BOUND, ACI over the marginal model's (1 − α) quantile (a conformalised quantile, the idea of
    Romano et al. 2019; absolute scores)."""
    scale, gamma = setting
    if scale == MARGINAL_BOUND:
        return aci_upper(
            observed, marginal_upper_s, miss_rate, gamma, window_s, period_s, "absolute", resolution_s
        )
    return aci_upper(observed, point_s, miss_rate, gamma, window_s, period_s, scale, resolution_s)
