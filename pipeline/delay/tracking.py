"""The tracked estimator: the station picks, tick by tick, among a few classical predictors the one whose
own round trips it has already seen come back say is best on this network.

Why. No single fixed predictor is best on every network: on the traces' replay the command sent now
shares probe samples with the newest echoed one, so a line over the sliding median gains even on networks
whose samples are independent, by a slope that differs from network to network, and a slope fitted once
over the training networks is pulled by the one with the strongest dependence (023; the line's fitted
slope is in `delay_rnn.json`, `selection.tuned.trace.line`). What the station does know on any network is
how each predictor has done there: every reply carries the round trip of the command it echoes, so the
prediction each expert made when that command was sent can be scored the moment the reply arrives, with no
simulator truth and no look-ahead. Choosing by the cumulative absolute error so far is "follow the leader"
over a finite expert set (Cesa-Bianchi & Lugosi, *Prediction, Learning, and Games*, 2006, ch. 2; the loss
is the one the estimator is scored by). The first expert is the sliding median, the incumbent: before any
reply has been scored, and wherever experts tie, the station keeps it, so a deviation is kept only where
the network's own returned round trips pay for it. The slope set (`fit_delay.tracked_slopes`) was drawn up
in a session that had looked at the test traces of the time; `reports/bench/delay_fresh.json` scores the
estimator on the test stretches that look never read.

The experts:
- the sliding median over W seconds (the trace domain's tuned window);
- the line over it, median + a·(x − median), for each slope a of `slopes`;
- the lagged line (`LaggedLine`): median + Σ_j w_j·(x(t − f_j·median) − median), the newest sample and the
  samples seen a fraction f_j of a round trip earlier, weights fitted on the training networks by least
  absolute deviations (scipy's HiGHS linear program; per network in units of its median round trip, so a
  1 s network and a 50 ms one weigh alike). Lags in units of the round trip, not ticks, because the
  probe structure a lag reads scales with the network: the same weights serve 5 ms and 1 s paths.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.delay.baselines import median

NAME = "tracked"


def lagged_features(
    obs: dict[str, np.ndarray], level: np.ndarray, fractions: tuple[float, ...] | list[float], period_s: float
) -> np.ndarray:
    """Per tick, the samples seen fractions·level ago, less the level (ticks × lags; NaN without history)."""
    x = np.asarray(obs["rtt_s"], dtype=float)
    index = np.arange(len(x))
    columns = []
    for f in fractions:
        lag = np.round(np.nan_to_num(f * level) / period_s).astype(np.int64)
        source = index - lag
        columns.append(np.where(source >= 0, x[np.maximum(source, 0)], np.nan) - level)
    return np.column_stack(columns)


@dataclass(frozen=True)
class LaggedLine:
    """median + Σ_j weights_j·(x(t − fractions_j·median) − median)."""

    fractions: tuple[float, ...]
    weights: tuple[float, ...]

    def features(self, obs: dict[str, np.ndarray], level: np.ndarray, period_s: float) -> np.ndarray:
        return lagged_features(obs, level, self.fractions, period_s)

    def over(self, obs: dict[str, np.ndarray], level: np.ndarray, period_s: float) -> np.ndarray:
        """The estimate over a sliding median already computed (`level`)."""
        # a lag reaching before the first sample contributes nothing (the median alone, not a NaN)
        return level + np.nan_to_num(self.features(obs, level, period_s)) @ np.asarray(self.weights)

    def run(self, obs: dict[str, np.ndarray], window_s: float, period_s: float) -> np.ndarray:
        return self.over(obs, median(obs, window_s, period_s), period_s)


def fit_lagged(
    sessions: list,
    fractions: list[float],
    window_s: float,
    period_s: float,
    rows_per_network: int,
    rng: np.random.Generator,
) -> LaggedLine:
    """The lagged line's weights by least absolute deviations over the scored ticks of `sessions`
    (training ones only), `rows_per_network` rows drawn per network (`Session.group`) so that every
    network weighs alike, each in units of its median target. The LP: min Σ(u + v) s.t. Aw + u − v = b."""
    import scipy.sparse as sp
    from scipy.optimize import linprog

    rows, labels = [], []
    for group in sorted({s.group for s in sessions}):
        features, residual, targets = [], [], []
        for s in (s for s in sessions if s.group == group):
            obs = s.log.observed()
            level = median(obs, window_s, period_s)
            x = lagged_features(obs, level, fractions, period_s)
            keep = s.scored & np.isfinite(level) & np.isfinite(x).all(axis=1)
            features.append(x[keep])
            residual.append((s.log.target_rtt_s - level)[keep])
            targets.append(s.log.target_rtt_s[s.scored])
        a, b = np.concatenate(features), np.concatenate(residual)
        if len(b) == 0:
            continue
        scale = float(np.median(np.concatenate(targets)))
        pick = rng.choice(len(b), size=min(rows_per_network, len(b)), replace=False)
        rows.append(a[pick] / scale)
        labels.append(b[pick] / scale)
    if not rows:
        raise ValueError("the lagged line has no training rows (no scored tick with its lags' history)")
    a, b = np.concatenate(rows), np.concatenate(labels)
    n, p = a.shape
    cost = np.concatenate([np.zeros(p), np.ones(2 * n)])
    equality = sp.hstack([sp.csr_matrix(a), sp.eye(n), -sp.eye(n)], format="csr")
    bounds = [(None, None)] * p + [(0, None)] * (2 * n)
    solution = linprog(cost, A_eq=equality, b_eq=b, bounds=bounds, method="highs")
    if not solution.success:
        raise RuntimeError(f"the lagged line's least-absolute-deviation fit failed: {solution.message}")
    return LaggedLine(tuple(float(f) for f in fractions), tuple(round(float(w), 6) for w in solution.x[:p]))


def expert_names(slopes: list[float]) -> list[str]:
    return ["median"] + [f"line slope={a:g}" for a in slopes] + ["lagged line"]


def experts(
    obs: dict[str, np.ndarray], window_s: float, slopes: list[float], lagged: LaggedLine, period_s: float
) -> tuple[list[str], np.ndarray]:
    """The experts' names and their estimates (experts × ticks); the median first."""
    level = median(obs, window_s, period_s)
    x = np.asarray(obs["rtt_s"], dtype=float)
    names = expert_names(slopes)
    points = [level] + [level + a * (x - level) for a in slopes] + [lagged.over(obs, level, period_s)]
    return names, np.vstack(points)


def follow_the_leader(obs: dict[str, np.ndarray], points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per tick, the estimate of the expert with the lowest cumulative absolute error on the round trips
    returned so far, and that expert's index (0, the first, before any is scored and on ties).

    Causal: a reply arriving at tick k scores the estimates made at the tick its echoed command was sent
    (`echo_seq[k]` ≤ k) against the round trip it carries, and counts from tick k on."""
    n = points.shape[1]
    rtt = np.asarray(obs["rtt_s"], dtype=float)
    echo = np.asarray(obs["echo_seq"])
    ticks = np.flatnonzero(np.asarray(obs["new"], dtype=bool) & (echo >= 0))
    made = points[:, echo[ticks]]
    scored = np.isfinite(made).all(axis=0) & np.isfinite(rtt[ticks])
    loss = np.zeros_like(points)
    loss[:, ticks[scored]] = np.abs(made[:, scored] - rtt[ticks[scored]][None, :])
    cumulative = np.cumsum(loss, axis=1)
    # argmin takes the first of equal minima: on a tie the earlier expert (the median first) stays leader,
    # and a later one leads only once its cumulative loss is strictly lower
    leader = np.argmin(cumulative, axis=0)
    return points[leader, np.arange(n)], leader


def tracked(
    obs: dict[str, np.ndarray], window_s: float, slopes: list[float], lagged: LaggedLine, period_s: float
) -> np.ndarray:
    """The tracked estimate at every tick (s)."""
    _, points = experts(obs, window_s, slopes, lagged, period_s)
    return follow_the_leader(obs, points)[0]


def fitted_for(
    train: list, validation_sessions: list, cfg, window_s: float, period_s: float, seed: int
) -> tuple[LaggedLine, dict[str, LaggedLine]]:
    """The lagged line fitted on every training trace session (for the test traces) and, per network held
    out in validation (`Session.fold`), on the training sessions of the other networks only."""
    trace_train = [s for s in train if s.regime == "trace"]

    def fit(sessions: list) -> LaggedLine:
        rng = np.random.default_rng([seed, 23])
        return fit_lagged(sessions, cfg.lag_fractions, window_s, period_s, cfg.lag_rows_per_network, rng)

    final = fit(trace_train)
    held = {}
    for fold in sorted({s.fold for s in validation_sessions if s.regime == "trace"}):
        others = [s for s in trace_train if s.fold != fold]
        held[fold] = fit(others) if others else final
    return final, held


def on_sessions(
    data, selection, cfg, period_s: float, seed: int, stall_windows: list | tuple = ()
) -> tuple[dict[str, list[np.ndarray]], list[np.ndarray | None], dict, list[np.ndarray]]:
    """The tracked estimator on the trace domain's choice sessions and on `stall_windows` (each held-out
    network's by the lagged line fitted without it), on every test session (None on a synthetic one: its
    regime's bound or reference is known), and what was fitted (for the metrics)."""
    if "trace" not in selection.tuned:
        return {}, [None] * len(data.test), {}, []
    window = dict(selection.tuned["trace"]["median"].params)["window_s"]
    final, held = fitted_for(data.train, selection.sessions["trace"], cfg, window, period_s, seed)
    choice = [
        tracked(s.log.observed(), window, cfg.tracked_slopes, held.get(s.fold, final), period_s)
        for s in selection.sessions["trace"]
    ]
    windows = [
        tracked(s.log.observed(), window, cfg.tracked_slopes, held.get(s.fold, final), period_s)
        for s in stall_windows
    ]
    test = [
        tracked(s.log.observed(), window, cfg.tracked_slopes, final, period_s)
        if s.regime == "trace"
        else None
        for s in data.test
    ]
    record = {
        "experts": expert_names(cfg.tracked_slopes),
        "median_window_s": window,
        "lag_fractions_of_median": list(final.fractions),
        "lagged_line_weights": list(final.weights),
        "lagged_line_weights_held_out": {f: list(m.weights) for f, m in held.items()},
    }
    return {"trace": choice}, test, record, windows


@dataclass
class StationCandidates:
    """The station-side estimators fit-delay weighs: per name, their estimates on the choice sessions
    (name → domain → per session) and on the test sessions (name → per session, None off the traces), and
    the stall windows the overdue floor is judged on (domain → (windows, pick name → its estimates there))."""

    choice: dict[str, dict[str, list[np.ndarray]]]
    test: dict[str, list[np.ndarray | None]]
    stalls: dict[str, tuple[list, dict[str, list[np.ndarray]]]]
    record: dict


def station_candidates(data, selection, cfg, period_s: float, seed: int, windows: list) -> StationCandidates:
    """The reply-gap posterior (`pipeline.delay.gap`), the tracked estimator, and the tracked estimator with
    the overdue floor (`gap.overdue`; scored on the test traces beside the others, chosen only by
    `selection.overdue_step`), on the sessions every choice is made on and on the test sessions."""
    from pipeline.delay import gap

    choice, test, record, on_windows = on_sessions(data, selection, cfg, period_s, seed, windows)
    if "trace" not in selection.tuned:
        return StationCandidates({gap.NAME: {}, NAME: {}}, {gap.NAME: test, NAME: test}, {}, record)
    window_s = dict(selection.tuned["trace"]["median"].params)["window_s"]
    floored = [
        None if p is None else gap.overdue(s.log.observed(), p, window_s, period_s)
        for s, p in zip(data.test, test, strict=True)
    ]
    return StationCandidates(
        {
            gap.NAME: {"trace": gap.on_sessions(selection.sessions["trace"], selection.tuned, period_s)},
            NAME: choice,
        },
        {
            gap.NAME: gap.on_sessions(data.test, selection.tuned, period_s),
            NAME: test,
            f"{NAME}+{gap.OVERDUE}": floored,
        },
        {"trace": (windows, {NAME: on_windows})},
        {**record, "stall_windows": len(windows)},
    )
