"""Scores of delay estimates on sessions: MAE per group, the domain score choices are made by, and the block
bootstrap every interval comes from.

Intervals resample blocks of `block_s` contiguous seconds of a session (a moving-block bootstrap, Künsch
1989): the errors of neighbouring ticks are strongly dependent (one slow reply shows in hundreds of ticks),
so resampling ticks would give intervals far too narrow, and resampling whole sessions would give none when
a trace has only a few. Paired intervals resample the same blocks for both estimators, so the network's
own variation cancels out of a difference.
"""

from __future__ import annotations

import numpy as np

from pipeline.delay.baselines import Choice
from pipeline.delay.conformal import COVER_TOLERANCE_S, bound_over, covered_fraction
from pipeline.delay.episodes import Session
from pipeline.delay.network import RegimeShape
from pipeline.params import FitDelayParams


def domain(session: Session) -> str:
    """What estimators are tuned per: a synthetic regime, or all real traces together."""
    return "trace" if session.regime == "trace" else session.regime


def scale_of(sessions: list[Session]) -> dict[str, float]:
    """Per group, the median target over the scored ticks: what errors are relative to when groups of
    different scales (a 5 ms and a 1 s path) are pooled into one score."""
    pooled: dict[str, list[np.ndarray]] = {}
    for s in sessions:
        pooled.setdefault(s.group, []).append(s.log.target_rtt_s[s.scored])
    return {g: max(float(np.median(np.concatenate(v))), 1e-9) for g, v in pooled.items()}


def relative_mae(estimates: list[np.ndarray], sessions: list[Session]) -> float:
    """The mean over groups of (the group's MAE / its median target): one score for pooled networks, the plain
    relative MAE for one group (so a choice within one group is the MAE-optimal one)."""
    scale = scale_of(sessions)
    sums: dict[str, float] = {}
    counts: dict[str, int] = {}
    for est, s in zip(estimates, sessions, strict=True):
        err = np.abs(est - s.log.target_rtt_s)[s.scored]
        err = np.where(np.isfinite(err), err, s.log.target_rtt_s[s.scored])  # no estimate: as bad as zero
        sums[s.group] = sums.get(s.group, 0.0) + float(err.sum())
        counts[s.group] = counts.get(s.group, 0) + len(err)
    return float(np.mean([sums[g] / max(counts[g], 1) / scale[g] for g in sums]))


def blocks(
    values: list[np.ndarray], sessions: list[Session], block_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """Per block of block_s seconds of each session (from its warm-up on), the sum of `values` over the
    block's scored ticks and their count; empty blocks dropped."""
    sums, counts = [], []
    for v, s in zip(values, sessions, strict=True):
        block_ticks = max(1, round(block_s / s.log.period_s))
        mask = s.scored & np.isfinite(v)
        index = (np.arange(len(v)) - s.warmup_ticks) // block_ticks
        n = int(index.max()) + 1
        sums.append(np.bincount(index[mask], weights=v[mask], minlength=n))
        counts.append(np.bincount(index[mask], minlength=n))
    total, count = np.concatenate(sums), np.concatenate(counts)
    return total[count > 0], count[count > 0]


def block_bootstrap(
    sums: np.ndarray, counts: np.ndarray, rng: np.random.Generator, resamples: int
) -> np.ndarray:
    """Bootstrap draws of Σ sums / Σ counts over resampled blocks, for several quantities at once.

    sums: (quantities, blocks), counts: (blocks,); every quantity is resampled with the same blocks, so
    draws of two estimators' MAE are paired. Returns (quantities, resamples)."""
    sums = np.atleast_2d(sums)
    picks = rng.integers(sums.shape[1], size=(resamples, sums.shape[1]))
    return sums[:, picks].sum(axis=2) / counts[picks].sum(axis=1)


def interval(draws: np.ndarray, scale: float = 1.0, digits: int = 4) -> list[float]:
    return [round(float(np.percentile(draws, q)) * scale, digits) for q in (2.5, 97.5)]


def errors_of(estimate: np.ndarray, session: Session) -> np.ndarray:
    """|estimate − target| per tick; a tick without an estimate counts as an estimate of zero."""
    err = np.abs(estimate - session.log.target_rtt_s)
    return np.where(np.isfinite(err), err, session.log.target_rtt_s)


HINDSIGHT_CONSTANT = "hindsight_constant"
NETWORK_CONSTANT = "hindsight_network_constant"
GAP_REFERENCE = "gap_reference"
# the gap bins of `gap_reference`, in units of the base estimate: the time since the newest reply arrived
# runs from a tick (a path that delivers every tick) to thousands of medians (036's stalls)
GAP_EDGES = np.concatenate([[-np.inf, 0.5], np.geomspace(1.0, 4096.0, 25)])


def hindsight_constant(session: Session) -> np.ndarray:
    """The best constant in hindsight: the session's own median target over its scored ticks, at every tick
    (the MAE-optimal constant for that session, chosen after seeing it). On a stationary stretch whose round
    trips are independent, the MAE-optimal causal predictor is the marginal's median, and the session's own
    sample median scores at least as well on the session as the true median does, so no causal estimator
    is expected to beat it by more than its sampling error (a 1/n effect); an estimator that does beats it
    by following what a constant cannot (a level shift, a stall: dependence between ticks)."""
    target = session.log.target_rtt_s
    return np.full(len(target), float(np.median(target[session.scored])))


STALL_GAP_MEDIANS = 2.0  # a reply gap this many times the base estimate: the network has stalled


def reply_gaps(sessions: list[Session], base: list[np.ndarray]) -> dict[str, dict[str, float]]:
    """Per group, the share of scored ticks at which no reply has come for over STALL_GAP_MEDIANS times the
    base estimate (a stall: the one thing the gap posterior and the gap reference can use), and that share
    of the base's absolute error: where a network's error lies, and whether a validation network shows any
    of it."""
    ticks: dict[str, list[np.ndarray]] = {}
    errors: dict[str, list[np.ndarray]] = {}
    for s, b in zip(sessions, base, strict=True):
        obs = s.log.observed()
        with np.errstate(divide="ignore", invalid="ignore"):
            stalled = ((obs["age_s"] - obs["rtt_s"]) > STALL_GAP_MEDIANS * b)[s.scored]
        ticks.setdefault(s.group, []).append(stalled)
        errors.setdefault(s.group, []).append(errors_of(b, s)[s.scored])
    out = {}
    for g in sorted(ticks):
        stalled, err = np.concatenate(ticks[g]), np.concatenate(errors[g])
        out[g] = {
            "tick_share": round(float(stalled.mean()), 4),
            "error_share": round(float(err[stalled].sum() / max(err.sum(), 1e-300)), 4),
        }
    return out


def network_constant(sessions: list[Session]) -> list[np.ndarray]:
    """The median target over all of a network's test sessions, at every tick: a station that knew the
    network's marginal before its first reply (what a longer window, or one carried across sessions, can
    at best approach). It is above the sessions' own medians by what the sessions differ."""
    pooled = np.concatenate([s.log.target_rtt_s[s.scored] for s in sessions])
    return [np.full(len(s.log), float(np.median(pooled))) for s in sessions]


def gap_reference(sessions: list[Session], base: list[np.ndarray]) -> list[np.ndarray]:
    """A reference, not a bound: the base estimate plus, per bin of the time since the newest reply arrived
    (age − round trip of the newest echo, in units of the base), the median of target − base in that bin
    over the group's OTHER sessions (cross-fitted, leave one session out; with one session, its own). It
    is what a station that had learnt this network's gap function on other stretches of it could do with
    the one thing it learns during a stall: how long it has heard nothing. No causal estimator here has
    that function (no training network stalls), so a gap between it and the chosen estimator is the
    worth of stall data the validation networks do not have, not a shortfall of the fitting."""
    gap_bins, residual, scored = [], [], []
    for s, b in zip(sessions, base, strict=True):
        obs = s.log.observed()
        with np.errstate(divide="ignore", invalid="ignore"):
            gap = (obs["age_s"] - obs["rtt_s"]) / b
        gap_bins.append(np.digitize(np.nan_to_num(gap, nan=-1.0), GAP_EDGES))
        residual.append(s.log.target_rtt_s - b)
        scored.append(s.scored & np.isfinite(b))
    out = []
    for i, b in enumerate(base):
        fit_on = [j for j in range(len(sessions)) if j != i] or [i]
        bins = np.concatenate([gap_bins[j] for j in fit_on])
        res = np.concatenate([residual[j] for j in fit_on])
        ok = np.concatenate([scored[j] for j in fit_on])
        correction = np.zeros(len(GAP_EDGES) + 1)
        for k in np.unique(bins[ok]):
            correction[k] = np.median(res[ok & (bins == k)])
        out.append(b + correction[gap_bins[i]])
    return out


def verdict(ci: list[float]) -> str:
    return "win" if ci[1] < 0 else "loss" if ci[0] > 0 else "tie"


def score_group(
    sessions: list[Session],
    estimates: dict[str, list[np.ndarray]],
    best: str,
    chosen: str,
    upper: list[np.ndarray],
    block_s: float,
    rng: np.random.Generator,
    resamples: int,
    resolution_s: float = 0.0,
) -> dict:
    """One test group's table: MAE with block-bootstrap intervals and p95 per estimator, the chosen
    estimator against the best baseline with a paired interval (both chosen on validation; every other
    estimator's paired difference too, `minus_best_baseline`, on the same resampled blocks), and the upper
    bound's coverage and width (`upper`: the bound over the chosen estimator per session). Coverage is the
    probability the round trip lies under the bound given its reading to `resolution_s`
    (`conformal.covered_fraction`); `coverage_of_the_reading` is the plain share of readings at or under it."""
    names = list(estimates)
    errors = {n: [errors_of(e, s) for e, s in zip(estimates[n], sessions, strict=True)] for n in names}
    diff = [a - b for a, b in zip(errors[chosen], errors[best], strict=True)]
    covered = [
        covered_fraction(s.log.target_rtt_s, u, resolution_s) for s, u in zip(sessions, upper, strict=True)
    ]
    reading_covered = [
        (s.log.target_rtt_s <= u + COVER_TOLERANCE_S)[s.scored] for s, u in zip(sessions, upper, strict=True)
    ]
    width = [np.where(np.isfinite(u), u - e, np.nan) for u, e in zip(upper, estimates[chosen], strict=True)]
    # every estimator paired with the best baseline on the same blocks (the chosen one's is `diff`)
    paired = [[a - b for a, b in zip(errors[n], errors[best], strict=True)] for n in names]
    quantities = [errors[n] for n in names] + [diff, covered] + paired
    sums, counts = zip(*(blocks(q, sessions, block_s) for q in quantities), strict=True)
    draws = block_bootstrap(np.stack(sums), counts[0], rng, resamples)
    ms = 1e3
    table = {}
    for i, n in enumerate(names):
        pooled = np.concatenate([e[s.scored] for e, s in zip(errors[n], sessions, strict=True)])
        table[n] = {
            "mae_ms": round(float(pooled.mean()) * ms, 4),
            "mae_ci95_ms": interval(draws[i], ms),
            "p95_ms": round(float(np.percentile(pooled, 95)) * ms, 4),
        }
    for i, (n, row) in enumerate(table.items()):
        row["ratio_to_best_baseline"] = (
            round(row["mae_ms"] / table[best]["mae_ms"], 4) if table[best]["mae_ms"] > 0 else None
        )
        if n != best:
            ci = interval(draws[len(names) + 2 + i], ms)
            row["minus_best_baseline"] = {
                "mae_ms": round(row["mae_ms"] - table[best]["mae_ms"], 4),
                "ci95_ms": ci,
            }
    diff_ci = interval(draws[len(names)], ms)
    mean_diff = float(np.concatenate([d[s.scored] for d, s in zip(diff, sessions, strict=True)]).mean())
    scored_cover = np.concatenate([c[s.scored] for c, s in zip(covered, sessions, strict=True)])
    widths = np.concatenate([w[s.scored] for w, s in zip(width, sessions, strict=True)])
    target = np.concatenate([s.log.target_rtt_s[s.scored] for s in sessions])
    return {
        "regime": sessions[0].regime,
        "test_sessions": len(sessions),
        "test_ticks": len(target),
        "test_seconds": round(len(target) * sessions[0].log.period_s, 1),
        "median_target_ms": round(float(np.median(target)) * ms, 4),
        "estimators": table,
        "best_baseline": best,
        "chosen": chosen,
        "chosen_minus_best_baseline": {
            "mae_ms": round(mean_diff * ms, 4),
            "ci95_ms": diff_ci,
            "relative": round(mean_diff / (table[best]["mae_ms"] / ms), 4)
            if table[best]["mae_ms"] > 0
            else None,
            "verdict": verdict(diff_ci) if chosen != best else "same estimator",
        },
        "upper_bound": {
            "over": chosen,
            "coverage": round(float(scored_cover.mean()), 4),
            "coverage_ci95": interval(draws[len(names) + 1]),
            "coverage_of_the_reading": round(float(np.concatenate(reading_covered).mean()), 4),
            "resolution_ms": resolution_s * ms,
            "mean_width_ms": round(float(np.nanmean(widths)) * ms, 4),
            "median_width_ms": round(float(np.nanmedian(widths)) * ms, 4),
            "ticks_without_bound": int(np.sum(~np.isfinite(widths))),
        },
    }


def score_test(
    test: list[Session],
    tuned: dict[str, dict[str, Choice]],
    best_baseline: dict[str, str],
    chosen: dict[str, str],
    gru_points: dict[str, list[np.ndarray]],
    bounds: dict[str, tuple[str, float]],
    cfg: FitDelayParams,
    shape: RegimeShape,
    loss: float,
    rng: np.random.Generator,
    marginal: tuple[list[np.ndarray], list[np.ndarray]] | None = None,
    station_points: dict[str, list[np.ndarray | None]] | None = None,
) -> dict[str, dict]:
    """Every test group (regime or test trace) scored with the choices made on validation: the domain's tuned
    baselines, each GRU seed (`gru_points`: name → estimates per test session), the bound or reference
    predictor of a synthetic regime, and the conformal upper bound over the chosen estimator (`bounds`: its
    score scale and step size per domain; `marginal`: the marginal model's median and (1 − α) quantile
    per test session, the first scored as the estimator "marginal", the second what a bound over the
    marginal's quantile is built on; `station_points`: name → estimates per test session of the
    station-side estimators, None where its domain has none: the reply-gap posterior, the tracked one). A test trace also gets its hindsight references (`hindsight_constant`,
    `hindsight_network_constant`, `gap_reference`), scored beside the estimators but chosen by nothing."""
    from pipeline.delay import oracle
    from pipeline.delay.network import SYNTHETIC_REGIMES

    groups = sorted({s.group for s in test}, key=lambda g: (g.startswith("trace"), g))
    results = {}
    for group in groups:
        idx = [i for i, s in enumerate(test) if s.group == group]
        sessions = [test[i] for i in idx]
        dom = domain(sessions[0])
        period = sessions[0].log.period_s
        estimates = {n: [c.run(s.log.observed(), period) for s in sessions] for n, c in tuned[dom].items()}
        if marginal is not None:
            estimates["marginal"] = [marginal[0][i] for i in idx]
        for name, points in (station_points or {}).items():
            if points[idx[0]] is not None:
                estimates[name] = [points[i] for i in idx]
        for name, points in gru_points.items():
            estimates[name] = [points[i] for i in idx]
        reference = None
        if sessions[0].regime == "trace":  # the bounds a real trace has: hindsight references, not causal
            estimates[HINDSIGHT_CONSTANT] = [hindsight_constant(s) for s in sessions]
            estimates[NETWORK_CONSTANT] = network_constant(sessions)
            estimates[GAP_REFERENCE] = gap_reference(sessions, estimates[best_baseline[dom]])
        if sessions[0].regime in SYNTHETIC_REGIMES:
            reference = oracle.NAME[sessions[0].regime]
            estimates[reference] = [
                oracle.predict(s.regime, s.log, shape, s.forward_age, s.backward_age, loss)[0]
                for s in sessions
            ]
        quantiles = [marginal[1][i] for i in idx] if marginal is not None else [None] * len(idx)
        upper = [
            bound_over(
                bounds[dom],
                s.log.observed(),
                p,
                q,
                cfg.bound_miss_rate,
                cfg.aci_window_s,
                period,
                cfg.bound_resolution_s,
            )
            for s, p, q in zip(sessions, estimates[chosen[dom]], quantiles, strict=True)
        ]
        entry = score_group(
            sessions,
            estimates,
            best_baseline[dom],
            chosen[dom],
            upper,
            cfg.block_s,
            rng,
            cfg.bootstrap,
            cfg.bound_resolution_s,
        )
        entry["best_baseline_setting"] = tuned[dom][best_baseline[dom]].label()
        entry["upper_bound"]["score_scale"], entry["upper_bound"]["aci_gamma"] = bounds[dom]
        if reference is not None:
            ref_mae = entry["estimators"][reference]["mae_ms"]
            entry[f"{reference}_mae_ms"] = ref_mae
            for row in entry["estimators"].values():
                row[f"ratio_to_{reference}"] = round(row["mae_ms"] / ref_mae, 4) if ref_mae > 0 else None
        if HINDSIGHT_CONSTANT in estimates:
            hind = entry["estimators"][HINDSIGHT_CONSTANT]["mae_ms"]
            entry["hindsight_constant_mae_ms"] = hind
            entry["network_constant_mae_ms"] = entry["estimators"][NETWORK_CONSTANT]["mae_ms"]
            entry["gap_reference_mae_ms"] = entry["estimators"][GAP_REFERENCE]["mae_ms"]
            entry["reply_gaps_over_2_medians"] = reply_gaps(sessions, estimates[best_baseline[dom]])[group]
            for row in entry["estimators"].values():
                row["ratio_to_hindsight_constant"] = round(row["mae_ms"] / hind, 4) if hind > 0 else None
            entry["chosen_ratio_to_hindsight_constant"] = entry["estimators"][chosen[dom]][
                "ratio_to_hindsight_constant"
            ]
        gru_mae = np.array([entry["estimators"][n]["mae_ms"] for n in gru_points])
        entry["gru_over_seeds"] = {
            "mae_ms_mean": round(float(gru_mae.mean()), 4),
            "mae_ms_min": round(float(gru_mae.min()), 4),
            "mae_ms_max": round(float(gru_mae.max()), 4),
        }
        results[group] = entry
    return results
