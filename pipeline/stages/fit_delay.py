"""Stage `fit-delay`: the delay estimator at the operator station, its 95 % upper bound, and the estimators a
network engineer would use, with every choice made on validation and the test sessions only scored.

1. Sessions of the link, packet by packet, as the station sees them (`pipeline.delay.episodes`): each a
   continuous run of the station, on the synthetic regimes (fresh seeds per split) and on stretches of
   the real round-trip traces (training traces give training and validation sessions, also replayed 10×
   and 100× faster so that the speeds of the test networks are seen; the test traces are networks never
   seen before they are scored, replayed as recorded).
2. `pipeline.delay.selection`: every classical family tuned per domain on validation, the OU line fitted
   on training, the best baseline per domain and the GRU's base chosen on validation; on the real traces
   validation is leave-one-network-out over the training traces (a test trace is a network never seen).
3. `pipeline.nn.delay_correction`: the GRU, a correction over the base starting at zero, trained on the
   absolute error, one per seed, epoch and seed chosen on validation (on the traces, one more per held-out
   training trace, trained without it); then per domain the best baseline, the line or the GRU, a more
   complex one only where it wins clearly on validation (and, on the traces, loses clearly on no held-out
   network), is the chosen estimator; `pipeline.delay.marginal`, a log-normal mixture of the marginal with
   change detection, conditioned on the stall the station sees, and on the traces `pipeline.delay.gap`,
   the sliding median raised by the remaining reply gap, and the tracked estimator compete beside the
   line and the GRU; the overdue floor over the pick is judged on the training traces' stall windows.
4. `pipeline.delay.conformal`: the upper bound, adaptive conformal inference over the chosen estimator or
   over the marginal model's 95 % quantile, the readings' 1 ms resolution accounted for, its scale and
   step size chosen on validation.
5. `pipeline.delay.scoring`: on the test sessions, per regime and per test trace, MAE, p95, the chosen
   estimator against the best baseline with paired block-bootstrap intervals, the bound's coverage and
   width, and on the synthetic regimes the ratio to the bound (OU, constant) or to the reference predictor
   (burst: not a bound; see `pipeline.delay.oracle`); on a test trace the ratio to the best constant in
   hindsight (its sessions' own medians) and the cross-fitted gap reference (`scoring.gap_reference`).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
from tqdm import tqdm

from pipeline.delay import baselines, episodes, marginal, scoring, selection, tracking
from pipeline.errors import ParamsError
from pipeline.fsutil import write_json
from pipeline.nn import delay_correction, delay_rnn
from pipeline.params import FitDelayParams, Params
from pipeline.sim import teleop

log = logging.getLogger("flexid.fit_delay")
PERIOD_S = 1.0 / teleop.CONTROL_HZ
SEED_MAE_MS = 7.0  # seed 000's claimed delay RNN MAE (no regime, no baseline, no bound given)
TARGET = (
    "the network round trip of the command sent at this control tick: its forward delay plus the backward "
    "delay of the reply that echoes it (s; reported in ms). The station's feedback of the command it sends now "
    "returns after exactly this long, which is what a Smith predictor or a predictive display at the station "
    "compensates; it is measurable without synchronised clocks (one-way delays are not: an offset cannot be "
    "told from an asymmetric path); under a symmetric path the forward delay is half of it."
)


def build_sessions(params: Params) -> episodes.Sessions:
    """Training, validation and test sessions at the station's control period (export's delay gate rebuilds
    the same test sessions through `episodes.from_params`)."""
    return episodes.from_params(params, PERIOD_S)


def _marginal(
    sessions: list[episodes.Session], cfg: FitDelayParams
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """The marginal model's conditional median and (1 − α) quantile per session."""
    levels = (0.5, 1.0 - cfg.bound_miss_rate)
    q = [
        marginal.conditional_quantiles(s.log.observed(), levels, cfg.marginal_window_s, PERIOD_S)
        for s in sessions
    ]
    return [x[0] for x in q], [x[1] for x in q]


def outputs(params: Params, models_dir: Path, **_) -> dict[str, Path]:
    """models/delay_rnn, the folder this stage replaces (the CLI locks it before any work)."""
    return {"--models": Path(models_dir) / "delay_rnn"}


def run(params: Params, models_dir: Path, metrics_path: Path) -> dict:
    if params.fit_delay is None:
        raise ParamsError("params: the fit_delay section is missing")
    if params.teleop is None:
        raise ParamsError("params: fit_delay needs the teleop section (it defines the channel)")
    cfg = params.fit_delay
    data = build_sessions(params)
    log.info(
        "%d training, %d validation, %d test sessions", len(data.train), len(data.validation), len(data.test)
    )
    candidates = baselines.grid(cfg.srtt_alphas, cfg.median_windows_s, cfg.rls_orders, cfg.rls_forgettings)
    chosen = selection.select(data.train, data.validation, candidates, cfg.median_windows_s, PERIOD_S)
    log.info("GRU base (best station-only estimator on validation): %s", chosen.base.label())

    settings = {"hidden": cfg.hidden, "epochs": cfg.epochs, "lr": cfg.lr, "batch_chunks": cfg.batch_chunks}

    def progress(seed: int):
        bar = tqdm(total=cfg.epochs, desc=f"fit-delay: GRU seed {seed}", unit="epoch", leave=False)
        return lambda epoch, loss, score: (
            bar.update(1),
            bar.set_postfix(loss=f"{loss:.4f}", val=f"{score:.4f}"),
        )

    models, records = delay_correction.train_seeds(
        data.train, data.validation, chosen.base, cfg.seeds, params.seed * 1000, settings, progress
    )
    best_seed = int(np.argmin([r["validation"] for r in records]))
    gru_name = f"gru_seed{cfg.seeds[best_seed]}"
    # the GRU's estimates on each domain's choice sessions: the model's own on fresh seeds of a regime (or
    # a lone training trace's validation stretches); on the traces, leave-one-network-out, a GRU per
    # held-out training trace trained without it
    gru_choice_points = {}
    for dom, sessions in chosen.sessions.items():
        if dom == "trace" and selection.network_folds(data.train, data.validation) is not None:
            log.info("GRU leave-one-network-out over %d training traces", len({s.fold for s in sessions}))
            gru_choice_points[dom] = delay_correction.network_held_out(
                data.train,
                data.validation,
                sessions,
                chosen.base,
                cfg.seeds[best_seed],
                params.seed * 1000,
                settings,
            )
        else:
            inputs = delay_correction.gru_inputs(sessions, chosen.base)
            gru_choice_points[dom] = delay_correction.estimates(models[best_seed], inputs, sessions)
    # the marginal model has no fitted parts (the station fits it as it goes): on every domain's choice
    # sessions as they are
    marginal_choice = {d: _marginal(sessions, cfg) for d, sessions in chosen.sessions.items()}
    station = tracking.station_candidates(
        data, chosen, cfg, PERIOD_S, params.seed, episodes.stall_windows_from_params(params, PERIOD_S)
    )
    bounds, bound_tables, gru_validation = selection.choose_models(
        chosen,
        gru_choice_points,
        gru_name,
        cfg,
        PERIOD_S,
        np.random.default_rng([params.seed, 13, 998]),
        marginal_choice,
        station.choice,
        station.stalls,
    )
    # only now, every choice made, the test sessions
    test_inputs = delay_correction.gru_inputs(data.test, chosen.base)
    gru_points = {
        f"gru_seed{s}": delay_correction.estimates(m, test_inputs, data.test)
        for s, m in zip(cfg.seeds, models, strict=True)
    }
    rng = np.random.default_rng([params.seed, 13, 999])
    results = scoring.score_test(
        data.test,
        chosen.tuned,
        chosen.best_baseline,
        chosen.chosen,
        gru_points,
        bounds,
        cfg,
        episodes.shape_of(params.teleop),
        params.teleop.loss,
        rng,
        _marginal(data.test, cfg),
        station.test,
    )
    for group, entry in results.items():
        log.info(
            "%s: best baseline %s %.4f ms, chosen %s %.4f ms (%s), bound coverage %.3f",
            group,
            entry["best_baseline"],
            entry["estimators"][entry["best_baseline"]]["mae_ms"],
            entry["chosen"],
            entry["estimators"][entry["chosen"]]["mae_ms"],
            entry["chosen_minus_best_baseline"]["verdict"],
            entry["upper_bound"]["coverage"],
        )
    metrics = {
        "target": TARGET,
        "units": "ms",
        "seed_mae_ms": SEED_MAE_MS,
        "control_period_ms": PERIOD_S * 1e3,
        "split": {
            "synthetic": f"per regime {cfg.train_sessions} training, {cfg.validation_sessions} validation and "
            f"{cfg.test_sessions} test sessions of {cfg.session_s:g} s, fresh seeds per split",
            "train_traces": cfg.train_traces,
            "test_traces": cfg.test_traces,
            "validation": chosen.made_on,
        },
        "traces": data.traces,
        "selection": {
            **chosen.as_dict(),
            "gru_validation_relative_mae": {d: round(v, 6) for d, v in gru_validation.items()},
            "upper_bound": {d: {"score_scale": b[0], "aci_gamma": b[1]} for d, b in bounds.items()},
            "upper_bound_validation": bound_tables,
            "tracked": station.record,
            # the stalls a validation network shows (issue 23: none does; 036's are most of its error)
            "reply_gaps_over_2_medians": selection.validation_reply_gaps(chosen, PERIOD_S),
        },
        "gru": {
            "base": chosen.base.label(),
            "hidden": cfg.hidden,
            "seeds": cfg.seeds,
            "model_seed": cfg.seeds[best_seed],
            "training": [{k: v for k, v in r.items() if k != "history"} for r in records],
            "parameters": int(sum(p.numel() for p in models[0].parameters())),
        },
        "mae_ms": {g: {n: row["mae_ms"] for n, row in e["estimators"].items()} for g, e in results.items()},
        "groups": results,
    }
    delay_rnn.save(
        models_dir / "delay_rnn",
        models[best_seed],
        chosen.base,
        cfg,
        params.seed * 1000 + cfg.seeds[best_seed],
        metrics,
    )
    write_json(metrics_path, metrics)
    return metrics
