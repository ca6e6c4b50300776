"""Every choice the delay estimator makes, made on validation sessions and never on test ones.

Per domain (each synthetic regime; all real traces together, since a station on an unknown network cannot
know which network it is on):
- each classical family's setting (α, window, RLS order and forgetting) is the one best on validation;
  the line predictor's slope and level are fitted on the training sessions (they are parameters, not
  choices), the kind of level (a constant, or the sliding median over which window) on validation;
- the best baseline is the station-only family (last, SRTT, age-aware, median, RLS: what a network engineer
  runs) best on validation: the bar the chosen estimator is measured against;
- the chosen estimator: the best baseline, replaced in turn by the fitted OU line, on the traces the
  reply-gap posterior (`pipeline.delay.gap`), the marginal model (`pipeline.delay.marginal`) and the GRU
  correction where each wins clearly on validation and, on the
  traces, loses clearly on no held-out network (a deviation from the classical solution only where the
  validation networks pay for it);
- the overdue floor (`pipeline.delay.gap.overdue`) over the chosen point, on the traces where it is the
  tracked estimator: it acts only while replies are overdue, which no validation stretch shows, so it is
  judged on the stall windows of the training traces (`pipeline.delay.episodes.stall_windows`, every slow
  sample of those networks, the point under it out of fold) and kept only with a clear pooled win there
  and a clear loss on no window group and no held-out network (`overdue_step`);
- the bound: ACI over the chosen point or over the marginal model's quantile, its score scale and step
  size, the narrowest calibrated one on validation;
- the GRU's base is one station-only setting for every domain (the GRU, like the station, is not told the
  network), the one best on validation pooled over all domains (mean over groups of relative MAE).

On the real traces the validation networks must be networks the fitted parts never saw: a test trace is
a new network, and stretches of the training networks reward a part that learned those networks (the GRU,
chosen on such stretches, lost on two of three unseen networks). So with two or more training traces the
trace domain is validated leave-one-network-out (cross-validation by group; Roberts et al. 2017, Ecography,
on blocked cross-validation for structured data): every stretch of each training trace, training and
validation ones, is scored by the line fitted and the GRU trained without that trace (`network_folds`);
the classical families have no fitted parts and are scored on the same stretches. The held-out network
is scored at every time scale it is replayed at (`pipeline.delay.episodes.build`): the training networks
all change about once a second, the test ones up to 200 times faster. With one training
trace there is no other network to fit on and the trace domain falls back to its validation stretches
(`Selection.made_on` says which).

The functions take training and validation sessions only: they cannot read a test session.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeline.delay import baselines, conformal, gap
from pipeline.delay.episodes import Session
from pipeline.delay.scoring import domain, relative_mae, reply_gaps
from pipeline.params import FitDelayParams


@dataclass
class Selection:
    tuned: dict[str, dict[str, baselines.Choice]]  # domain → family → its setting
    validation: dict[str, dict[str, float]]  # domain → family → validation score (relative MAE)
    best_baseline: dict[str, str]  # domain → family
    base: baselines.Choice  # the GRU's base
    base_validation: float
    sessions: dict[str, list[Session]]  # domain → the sessions its choices are made on
    line_points: dict[str, list[np.ndarray]]  # domain → the tuned line's estimates on them (out of fold)
    made_on: dict[str, str]  # domain → how its validation sessions were drawn
    chosen: dict[str, str] = field(default_factory=dict)  # domain → best baseline, "line" or the GRU
    chosen_by: dict[str, dict] = field(default_factory=dict)  # domain → the paired validation comparisons

    def as_dict(self) -> dict:
        return {
            "made_on": "validation sessions only (test sessions are scored after every choice is made)",
            "validation_sessions": self.made_on,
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


def network_folds(train: list[Session], validation: list[Session]) -> list[Session] | None:
    """The trace domain's leave-one-network-out validation sessions: every stretch (training and validation)
    of every training trace, each to be scored by parts fitted without its trace; None with fewer than two
    training traces (no other network to fit on)."""
    held = [s for s in train + validation if domain(s) == "trace"]
    return held if len({s.fold for s in held}) >= 2 else None


def _line_out_of_fold(
    train: list[Session], held: list[Session], windows_s: list[float], period_s: float
) -> list[list[np.ndarray]]:
    """Per line option (window), its estimates on each held-out session, the line fitted on the training
    sessions of the other traces."""
    points: list[list[np.ndarray | None]] = [[None] * len(held) for _ in windows_s]
    for fold in sorted({s.fold for s in held}):
        others = [s for s in train if domain(s) == "trace" and s.fold != fold]
        fitted = line_candidates(others, "trace", windows_s, period_s)
        for i, s in enumerate(held):
            if s.fold == fold:
                for j, c in enumerate(fitted):
                    points[j][i] = c.run(s.log.observed(), period_s)
    return points  # type: ignore[return-value]


def select(
    train: list[Session],
    validation: list[Session],
    candidates: dict[str, list[baselines.Choice]],
    windows_s: list[float],
    period_s: float,
) -> Selection:
    """Tune every family per domain on validation (the trace domain leave-one-network-out where it can be),
    name the best baseline per domain and the GRU's base."""
    tuned: dict[str, dict[str, baselines.Choice]] = {}
    scores: dict[str, dict[str, float]] = {}
    pooled: dict[str, list[float]] = {}  # station-only candidate → its validation score per domain
    made_on: dict[str, str] = {}
    on: dict[str, list[Session]] = {}
    line_points: dict[str, list[np.ndarray]] = {}
    train_by = _by_domain(train)
    held = network_folds(train, validation)
    for dom, sessions in _by_domain(validation).items():
        final_line = line_candidates(train_by[dom], dom, windows_s, period_s)
        if dom == "trace" and held is not None:
            sessions = held
            line_options = _line_out_of_fold(train, held, windows_s, period_s)
            made_on[dom] = (
                "leave-one-network-out: every stretch of each training trace, scored by the line fitted and "
                "the GRU trained without that trace"
            )
        else:
            line_options = [[c.run(s.log.observed(), period_s) for s in sessions] for c in final_line]
            made_on[dom] = (
                "stretches of the one training trace interleaved with its training ones"
                if dom == "trace"
                else "fresh seeds of the regime"
            )
        on[dom] = sessions
        observed = [s.log.observed() for s in sessions]
        for family, options in candidates.items():
            values = [relative_mae([c.run(o, period_s) for o in observed], sessions) for c in options]
            best = int(np.argmin(values))
            tuned.setdefault(dom, {})[family] = options[best]
            scores.setdefault(dom, {})[family] = float(values[best])
            for c, v in zip(options, values, strict=True):
                pooled.setdefault(c.label(), []).append(float(v))
        values = [relative_mae(points, sessions) for points in line_options]
        best = int(np.argmin(values))
        tuned[dom]["line"] = final_line[best]  # the test sessions get the line fitted on every training trace
        scores[dom]["line"] = float(values[best])
        line_points[dom] = line_options[best]
    best_baseline = {d: min(candidates, key=v.get) for d, v in scores.items()}
    labels = {c.label(): c for options in candidates.values() for c in options}
    base_label = min(pooled, key=lambda k: float(np.mean(pooled[k])))
    return Selection(
        tuned,
        scores,
        best_baseline,
        labels[base_label],
        float(np.mean(pooled[base_label])),
        on,
        line_points,
        made_on,
    )


SCALES = ("absolute", "age")  # the conformal scores' scale (`pipeline.delay.conformal.aci_upper`)
MARGINAL_BOUND = conformal.MARGINAL_BOUND


CALIBRATION_TOLERANCE = 0.01  # coverage within this of the target is calibrated; shortfalls are read to it


def pick_bound(table: dict[str, dict], settings: list[tuple[str, float]], target: float) -> tuple[str, float]:
    """The setting `choose_bound` takes from its validation table (setting label → per-group coverage and
    median relative width): among those within CALIBRATION_TOLERANCE of the target on every group, the
    narrowest; if none is, the least under-coverage of the worst group, read to CALIBRATION_TOLERANCE (two
    settings whose worst groups differ by 0.0007 are not told apart by a few validation sessions; reading
    them to four decimals let that noise pick the score scale), then the narrowest."""

    def row(setting: tuple[str, float]) -> dict:
        return table[f"{setting[0]} {setting[1]:g}"]

    def worst(setting: tuple[str, float]) -> float:
        return max(abs(c - target) for c in row(setting)["coverage"].values())

    def short_of(setting: tuple[str, float]) -> int:  # how far its worst group falls below, in tolerances
        return round(max(0.0, target - min(row(setting)["coverage"].values())) / CALIBRATION_TOLERANCE)

    inside = [x for x in settings if worst(x) <= CALIBRATION_TOLERANCE]
    if inside:
        return min(inside, key=lambda x: row(x)["median_relative_width"])
    # none calibrated everywhere: a bound that misses more than it says is what a robust scheme cannot
    # take, one that covers more only costs width, so the least under-coverage first, then the narrowest
    return min(settings, key=lambda x: (short_of(x), row(x)["median_relative_width"]))


def choose_bound(
    validation: list[Session],
    points: list[np.ndarray],
    gammas: list[float],
    miss_rate: float,
    window_s: float,
    period_s: float,
    resolution_s: float = 0.0,
    marginal_upper: list[np.ndarray] | None = None,
) -> tuple[tuple[str, float], dict[str, dict]]:
    """The conformal bound's score scale and step size for a domain, on its validation sessions: among the
    settings whose coverage is within ±0.01 of the target on every validation group, the narrowest (median
    width over the target, averaged over groups); if none is, the one whose worst group falls least below
    the target, read to 0.01, then the narrowest (`pick_bound`). With `marginal_upper` (the marginal model's quantile per session) the bound over it competes
    too."""
    table: dict[str, dict] = {}
    scales = SCALES + ((MARGINAL_BOUND,) if marginal_upper is not None else ())
    settings = [(scale, gamma) for scale in scales for gamma in gammas]
    extra = marginal_upper if marginal_upper is not None else [None] * len(points)
    for scale, gamma in settings:
        covered: dict[str, list[np.ndarray]] = {}
        width: dict[str, list[np.ndarray]] = {}
        for s, p, q in zip(validation, points, extra, strict=True):
            upper = conformal.bound_over(
                (scale, gamma), s.log.observed(), p, q, miss_rate, window_s, period_s, resolution_s
            )
            ok = s.scored
            covered.setdefault(s.group, []).append(
                conformal.covered_fraction(s.log.target_rtt_s, upper, resolution_s)[ok]
            )
            width.setdefault(s.group, []).append(((upper - p) / s.log.target_rtt_s)[ok])
        table[f"{scale} {gamma:g}"] = {
            "coverage": {g: round(float(np.mean(np.concatenate(v))), 4) for g, v in covered.items()},
            "median_relative_width": round(
                float(np.mean([np.nanmedian(np.concatenate(v)) for v in width.values()])), 6
            ),
        }
    return pick_bound(table, settings, 1 - miss_rate), table


def choose_models(
    selection: Selection,
    gru_points: dict[str, list[np.ndarray]],
    gru_name: str,
    cfg: FitDelayParams,
    period_s: float,
    rng: np.random.Generator,
    marginal: dict[str, tuple[list[np.ndarray], list[np.ndarray]]] | None = None,
    station_points: dict[str, dict[str, list[np.ndarray]]] | None = None,
    stalls: dict[str, tuple[list[Session], dict[str, list[np.ndarray]]]] | None = None,
) -> tuple[dict[str, tuple[str, float]], dict[str, dict], dict[str, float]]:
    """Per domain, on the sessions its choices are made on (`selection.sessions`): the best baseline,
    replaced by the fitted line, the marginal model (`marginal[domain]`: its median and (1 − α) quantile
    per session), the station-side estimators of `station_points` (name → domain → estimates per session,
    in order, where given: the reply-gap posterior, `pipeline.delay.gap`; the tracked estimator,
    `pipeline.delay.tracking`) and then the GRU (`gru_points[domain]`, its estimates on those sessions, out of fold where
    the domain is validated leave-one-network-out) where each wins clearly, into `selection.chosen`; then,
    where `stalls[domain]` gives stall windows and the pick's estimates on them, the overdue floor over the
    pick (`overdue_step`); then the bound (over the chosen point, or over the marginal's quantile) and its ACI step size. Returns the
    bound's (scale, step size), their validation tables and the GRU's validation scores, per domain."""
    gammas, tables, gru_scores = {}, {}, {}
    for dom in selection.best_baseline:
        sessions = selection.sessions[dom]
        gru = gru_points[dom]
        gru_scores[dom] = relative_mae(gru, sessions)
        best = selection.best_baseline[dom]
        line = selection.line_points[dom]
        base = [selection.tuned[dom][best].run(s.log.observed(), period_s) for s in sessions]
        # simplest first: a more complex estimator replaces the current pick only if its validation win is
        # clear (the paired block-bootstrap interval of the difference below zero; the one-standard-error
        # rule's idea, Breiman et al. 1984) and, where validation holds out several networks, it loses
        # clearly on none of them: on a network never seen a tie in validation is not a win
        pick, pick_points, trail = best, base, {}
        marginal_median, marginal_upper = marginal[dom] if marginal is not None else (None, None)
        station = [
            (n, by_domain[dom]) for n, by_domain in (station_points or {}).items() if by_domain.get(dom)
        ]
        steps = (
            [("line", line)]
            + station
            + ([("marginal", marginal_median)] if marginal_median else [])
            + [(gru_name, gru)]
        )
        for name, points in steps:
            diff, ci = paired_difference(points, pick_points, sessions, cfg.block_s, rng, cfg.bootstrap)
            trail[f"{name} - {pick}"] = {"relative_mae": round(diff, 6), "ci95": [round(c, 6) for c in ci]}
            networks = sorted({s.group for s in sessions})
            if len(networks) > 1:
                trail[f"{name} - {pick}"]["per_network"] = _per_group(points, pick_points, sessions, cfg, rng)
            # and never a clear loss on one held-out network for a pooled win elsewhere: a test trace is one
            # network, and the bar it is held to is a paired interval against the best baseline on it
            losing = [
                g for g, d in trail[f"{name} - {pick}"].get("per_network", {}).items() if d["ci95"][0] > 0
            ]
            trail[f"{name} - {pick}"]["clear_loss_on"] = losing
            if ci[1] < 0 and not losing:
                pick, pick_points = name, points
        if stalls and dom in stalls and pick in stalls[dom][1]:
            window_s = dict(selection.tuned[dom]["median"].params)["window_s"]
            windows, under = stalls[dom]
            floored, trail[f"{pick}+{gap.OVERDUE} - {pick}"] = overdue_step(
                sessions, pick_points, windows, under[pick], window_s, cfg, period_s, rng
            )
            if floored is not None:
                pick, pick_points = f"{pick}+{gap.OVERDUE}", floored
        selection.chosen[dom] = pick
        selection.chosen_by[dom] = trail
        gammas[dom], tables[dom] = choose_bound(
            sessions,
            pick_points,
            cfg.aci_gammas,
            cfg.bound_miss_rate,
            cfg.aci_window_s,
            period_s,
            cfg.bound_resolution_s,
            marginal_upper,
        )
    return gammas, tables, gru_scores


def overdue_step(
    sessions: list[Session],
    points: list[np.ndarray],
    windows: list[Session],
    window_points: list[np.ndarray],
    window_s: float,
    cfg: FitDelayParams,
    period_s: float,
    rng: np.random.Generator,
) -> tuple[list[np.ndarray] | None, dict]:
    """The overdue floor over the pick (`pipeline.delay.gap.overdue`), judged where it acts: on the stall
    windows of the held-out networks (`pipeline.delay.episodes.stall_windows`, the pick's estimates there
    out of fold like everywhere else) a clear pooled win and a clear loss on no window group, and on the
    choice sessions a clear loss on no network. Returns the floored choice points if kept (None if not)
    and the comparison's record."""
    if not windows:
        return None, {"judged_on": "no stall window: nothing pays for the floor"}
    floored = [
        gap.overdue(s.log.observed(), p, window_s, period_s) for s, p in zip(sessions, points, strict=True)
    ]
    on_windows = [
        gap.overdue(s.log.observed(), p, window_s, period_s)
        for s, p in zip(windows, window_points, strict=True)
    ]
    record: dict = {
        "judged_on": f"{len(windows)} stall windows of the held-out networks, then the choice sessions"
    }
    losing = []
    for name, (a, b, on) in {
        "stall_windows": (on_windows, window_points, windows),
        "choice_sessions": (floored, points, sessions),
    }.items():
        diff, ci = paired_difference(a, b, on, cfg.block_s, rng, cfg.bootstrap)
        per = _per_group(a, b, on, cfg, rng)
        record[name] = {**_rounded(diff, ci), "per_group": per}
        losing += [g for g, d in per.items() if d["ci95"][0] > 0]
    record["clear_loss_on"] = losing
    kept = record["stall_windows"]["ci95"][1] < 0 and not losing
    return (floored if kept else None), record


def _per_group(
    a: list[np.ndarray],
    b: list[np.ndarray],
    sessions: list[Session],
    cfg: FitDelayParams,
    rng: np.random.Generator,
) -> dict[str, dict]:
    """Per group of `sessions`, the paired difference of a and b and its interval, drawn on a jumped copy of
    `rng` (the pooled draws made with `rng` stay as they were)."""
    side = np.random.Generator(rng.bit_generator.jumped())
    return {
        g: _rounded(*paired_difference(*_of_group(g, a, b, sessions), cfg.block_s, side, cfg.bootstrap))
        for g in sorted({s.group for s in sessions})
    }


def _of_group(
    group: str, a: list[np.ndarray], b: list[np.ndarray], sessions: list[Session]
) -> tuple[list[np.ndarray], list[np.ndarray], list[Session]]:
    idx = [i for i, s in enumerate(sessions) if s.group == group]
    return [a[i] for i in idx], [b[i] for i in idx], [sessions[i] for i in idx]


def _rounded(diff: float, ci: list[float]) -> dict:
    return {"relative_mae": round(diff, 6), "ci95": [round(c, 6) for c in ci]}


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


def validation_reply_gaps(selection: Selection, period_s: float) -> dict[str, dict[str, dict[str, float]]]:
    """Per held-out trace network, how often it stalls (`pipeline.delay.scoring.reply_gaps` over the trace
    domain's best baseline): what a stall-aware part could be validated on."""
    return {
        d: reply_gaps(
            on, [selection.tuned[d][selection.best_baseline[d]].run(s.log.observed(), period_s) for s in on]
        )
        for d, on in selection.sessions.items()
        if d == "trace"
    }
