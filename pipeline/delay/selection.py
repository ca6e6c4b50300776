"""Every choice the delay estimator makes, made on validation sessions and never on test ones.

Per domain (each synthetic regime; all real traces together, since a station on an unknown network cannot
know which network it is on):
- each classical family's setting (α, window, RLS order and forgetting) is the one best on validation;
  the line predictor's slope and level are fitted on the training sessions (they are parameters, not
  choices), the kind of level (a constant, or the sliding median over which window) on validation;
- the best baseline is the station-only family (last, SRTT, age-aware, median, RLS: what a network engineer
  runs) best on validation: the bar the chosen estimator is measured against;
- the chosen estimator is the best on validation of the best baseline, the fitted OU line and the GRU;
- the GRU's base is one station-only setting for every domain (the GRU, like the station, is not told the
  network), the one best on validation pooled over all domains (mean over groups of relative MAE).

The functions take training and validation sessions only: they cannot read a test session.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeline.delay import baselines
from pipeline.delay.episodes import Session
from pipeline.delay.scoring import domain, relative_mae
from pipeline.params import FitDelayParams


@dataclass
class Selection:
    tuned: dict[str, dict[str, baselines.Choice]]  # domain → family → its setting
    validation: dict[str, dict[str, float]]  # domain → family → validation score (relative MAE)
    best_baseline: dict[str, str]  # domain → family
    base: baselines.Choice  # the GRU's base
    base_validation: float
    chosen: dict[str, str] = field(default_factory=dict)  # domain → best baseline, "line" or the GRU
    chosen_by: dict[str, dict] = field(default_factory=dict)  # domain → the paired validation comparisons

    def as_dict(self) -> dict:
        return {
            "made_on": "validation sessions only (test sessions are scored after every choice is made)",
            "tuned": {d: {n: c.label() for n, c in v.items()} for d, v in self.tuned.items()},
            "validation_relative_mae": {
                d: {n: round(x, 6) for n, x in v.items()} for d, v in self.validation.items()
            },
            "best_baseline": self.best_baseline,
            "gru_base": self.base.label(),
            "chosen": self.chosen,
            "chosen_by": self.chosen_by,
        }


def _by_domain(sessions: list[Session]) -> dict[str, list[Session]]:
    out: dict[str, list[Session]] = {}
    for s in sessions:
        out.setdefault(domain(s), []).append(s)
    return dict(sorted(out.items()))


def line_candidates(
    train: list[Session], dom: str, windows_s: list[float], period_s: float
) -> list[baselines.Choice]:
    """The line predictor fitted on a domain's training sessions: a constant level for a synthetic regime,
    the sliding median's level for each window on the real traces."""
    obs = [s.log.observed() for s in train]
    targets = [s.log.target_rtt_s for s in train]
    masks = [s.scored for s in train]
    groups = [s.group for s in train]
    windows: list[float | None] = list(windows_s) if dom == "trace" else [None]
    return [baselines.fit_line(obs, targets, masks, groups, w, period_s) for w in windows]


def select(
    train: list[Session],
    validation: list[Session],
    candidates: dict[str, list[baselines.Choice]],
    windows_s: list[float],
    period_s: float,
) -> Selection:
    """Tune every family per domain on validation, name the best baseline per domain and the GRU's base."""
    tuned: dict[str, dict[str, baselines.Choice]] = {}
    scores: dict[str, dict[str, float]] = {}
    pooled: dict[str, list[float]] = {}  # station-only candidate → its validation score per domain
    train_by = _by_domain(train)
    for dom, sessions in _by_domain(validation).items():
        observed = [s.log.observed() for s in sessions]
        families = {**candidates, "line": line_candidates(train_by[dom], dom, windows_s, period_s)}
        for family, options in families.items():
            values = [relative_mae([c.run(o, period_s) for o in observed], sessions) for c in options]
            best = int(np.argmin(values))
            tuned.setdefault(dom, {})[family] = options[best]
            scores.setdefault(dom, {})[family] = float(values[best])
            if family != "line":
                for c, v in zip(options, values, strict=True):
                    pooled.setdefault(c.label(), []).append(float(v))
    best_baseline = {d: min(candidates, key=v.get) for d, v in scores.items()}
    labels = {c.label(): c for options in candidates.values() for c in options}
    base_label = min(pooled, key=lambda k: float(np.mean(pooled[k])))
    return Selection(tuned, scores, best_baseline, labels[base_label], float(np.mean(pooled[base_label])))


SCALES = ("absolute", "age")  # the conformal scores' scale (`pipeline.delay.conformal.aci_upper`)


def choose_bound(
    validation: list[Session],
    points: list[np.ndarray],
    gammas: list[float],
    miss_rate: float,
    window_s: float,
    period_s: float,
) -> tuple[tuple[str, float], dict[str, dict]]:
    """The conformal bound's score scale and step size for a domain, on its validation sessions: among the
    settings whose coverage is within ±0.01 of the target on every validation group, the narrowest (median
    width over the target, averaged over groups); if none is, the one closest to the target in its worst
    group."""
    from pipeline.delay.conformal import aci_upper
    from pipeline.delay.scoring import COVER_TOLERANCE_S

    table: dict[str, dict] = {}
    settings = [(scale, gamma) for scale in SCALES for gamma in gammas]
    for scale, gamma in settings:
        covered: dict[str, list[np.ndarray]] = {}
        width: dict[str, list[np.ndarray]] = {}
        for s, p in zip(validation, points, strict=True):
            upper = aci_upper(s.log.observed(), p, miss_rate, gamma, window_s, period_s, scale)
            ok = s.scored
            covered.setdefault(s.group, []).append((s.log.target_rtt_s <= upper + COVER_TOLERANCE_S)[ok])
            width.setdefault(s.group, []).append(((upper - p) / s.log.target_rtt_s)[ok])
        table[f"{scale} {gamma:g}"] = {
            "coverage": {g: round(float(np.mean(np.concatenate(v))), 4) for g, v in covered.items()},
            "median_relative_width": round(
                float(np.mean([np.nanmedian(np.concatenate(v)) for v in width.values()])), 6
            ),
        }
    target = 1 - miss_rate

    def worst(setting: tuple[str, float]) -> float:
        return max(abs(c - target) for c in table[f"{setting[0]} {setting[1]:g}"]["coverage"].values())

    def width_of(setting: tuple[str, float]) -> float:
        return table[f"{setting[0]} {setting[1]:g}"]["median_relative_width"]

    inside = [x for x in settings if worst(x) <= 0.01]
    return (min(inside, key=width_of) if inside else min(settings, key=worst)), table


def choose_models(
    selection: Selection,
    validation: list[Session],
    gru_points: list[np.ndarray],
    gru_name: str,
    cfg: FitDelayParams,
    period_s: float,
    rng: np.random.Generator,
) -> tuple[dict[str, tuple[str, float]], dict[str, dict], dict[str, float]]:
    """Per domain, on its validation sessions: the best baseline, replaced by the fitted line and then by the
    GRU (`gru_points`, its estimates per validation session) where each wins clearly, into
    `selection.chosen`; then the ACI step size over the
    chosen estimator. Returns the bound's (scale, step size), their validation tables and the GRU's
    validation scores, per domain."""
    gammas, tables, gru_scores = {}, {}, {}
    for dom in selection.best_baseline:
        idx = [i for i, s in enumerate(validation) if domain(s) == dom]
        sessions = [validation[i] for i in idx]
        gru = [gru_points[i] for i in idx]
        gru_scores[dom] = relative_mae(gru, sessions)
        best = selection.best_baseline[dom]
        line = [selection.tuned[dom]["line"].run(s.log.observed(), period_s) for s in sessions]
        base = [selection.tuned[dom][best].run(s.log.observed(), period_s) for s in sessions]
        # simplest first: a more complex estimator replaces the current pick only if its validation win is
        # clear (the paired block-bootstrap interval of the difference below zero; the one-standard-error
        # rule's idea, Breiman et al. 1984): validation networks are the training ones, and on a network
        # never seen a tie in validation is not a win
        pick, pick_points, trail = best, base, {}
        for name, points in (("line", line), (gru_name, gru)):
            diff, ci = paired_difference(points, pick_points, sessions, cfg.block_s, rng, cfg.bootstrap)
            trail[f"{name} - {pick}"] = {"relative_mae": round(diff, 6), "ci95": [round(c, 6) for c in ci]}
            if ci[1] < 0:
                pick, pick_points = name, points
        selection.chosen[dom] = pick
        selection.chosen_by[dom] = trail
        gammas[dom], tables[dom] = choose_bound(
            sessions, pick_points, cfg.aci_gammas, cfg.bound_miss_rate, cfg.aci_window_s, period_s
        )
    return gammas, tables, gru_scores


def paired_difference(
    a: list[np.ndarray],
    b: list[np.ndarray],
    sessions: list[Session],
    block_s: float,
    rng: np.random.Generator,
    resamples: int,
) -> tuple[float, list[float]]:
    """relative_mae(a) − relative_mae(b) and its paired block-bootstrap 95 % interval: each tick's error
    difference weighted so that the mean over all ticks is the difference of the pooled scores."""
    from pipeline.delay.scoring import block_bootstrap, blocks, errors_of, scale_of

    scale = scale_of(sessions)
    ticks: dict[str, int] = {}
    for s in sessions:
        ticks[s.group] = ticks.get(s.group, 0) + int(s.scored.sum())
    total, groups = sum(ticks.values()), len(ticks)
    values = [
        (errors_of(x, s) - errors_of(y, s)) * total / (groups * ticks[s.group] * scale[s.group])
        for x, y, s in zip(a, b, sessions, strict=True)
    ]
    sums, counts = blocks(values, sessions, block_s)
    draws = block_bootstrap(sums[None], counts, rng, resamples)[0]
    return float(sums.sum() / counts.sum()), [float(np.percentile(draws, q)) for q in (2.5, 97.5)]
