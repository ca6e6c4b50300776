"""Stage `fit-delay`: the delay estimator at the operator station, measured against the estimators a network
engineer would use and against the best possible predictor.

1. Episodes of the link, packet by packet, as the station sees them (unsynchronised clocks, losses,
   reordering; `pipeline.delay.link`): the synthetic regimes (fresh seeds for test episodes) and windows
   of the real round-trip traces, split by trace (the test traces are networks never seen in training).
   The link does not depend on the robot, so these are simulated without the physics, at the full 500 Hz
   packet rate (the teleop dataset logs at 100 Hz and would hide four packets in five); `teleop-sim` runs
   the same channel, regimes and traces under the robot.
2. Every baseline tuned on the training episodes (per synthetic regime; for the real traces on the
   training traces pooled, by MAE relative to each trace's median round trip).
3. The GRU, correcting the baseline that is best on the training episodes, trained once per seed.
4. On the test episodes: MAE and p95 absolute error per regime and per test trace, with 95 % intervals
   from a bootstrap over episodes; the ratio to the Bayes-optimal predictor where there is one (synthetic
   regimes); on the real traces the best baseline is the bar.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
from tqdm import tqdm

from pipeline import __version__
from pipeline.delay import baselines, oracle
from pipeline.delay.episodes import Episode, LinkSpec, from_trace, synthetic, trace_starts
from pipeline.errors import ParamsError
from pipeline.fsutil import atomic_dir, sha256_file, write_json
from pipeline.nn import delay_rnn
from pipeline.params import FitDelayParams, Params, TeleopParams
from pipeline.sim import network, rtt_traces, teleop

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


def shape_of(section: TeleopParams) -> network.RegimeShape:
    return network.RegimeShape(
        variable_mean_s=section.variable_mean_s,
        variable_sigma_s=section.variable_sigma_s,
        variable_correlation_s=section.variable_correlation_s,
    )


def link_spec(section: TeleopParams, cfg: FitDelayParams) -> LinkSpec:
    return LinkSpec(
        PERIOD_S,
        section.duration_s,
        cfg.warmup_s,
        section.loss,
        section.clock_offset_s,
        section.clock_drift_ppm,
        shape_of(section),
    )


def build_episodes(params: Params) -> tuple[list[Episode], list[Episode], dict]:
    """Training and test episodes, and the traces' descriptions."""
    section, cfg = params.teleop, params.fit_delay
    spec = link_spec(section, cfg)
    train, test = [], []
    for r_index, regime in enumerate(cfg.regimes):
        for k in range(cfg.train_episodes):
            train.append(
                synthetic(
                    regime,
                    spec,
                    np.random.default_rng([params.seed, 13, r_index, 0, k]),
                    f"{regime}_train_{k:03d}",
                )
            )
        for k in range(cfg.test_episodes):
            test.append(
                synthetic(
                    regime,
                    spec,
                    np.random.default_rng([params.seed, 13, r_index, 1, k]),
                    f"{regime}_test_{k:03d}",
                )
            )
    described = {}
    for split, names in (("train", cfg.train_traces), ("test", cfg.test_traces)):
        for name in names:
            trace = rtt_traces.load(Path(section.trace_dir), name)
            described[name] = {
                "split": split,
                **rtt_traces.describe(trace),
                "sha256": sha256_file(Path(section.trace_dir) / f"{rtt_traces.TRACE_FILES[name]}.csv"),
            }
            count = cfg.episodes_per_trace if split == "test" else cfg.train_episodes_per_trace
            starts = trace_starts(trace, spec, count)
            described[name]["episodes"] = len(starts)
            out = train if split == "train" else test
            for k, start in enumerate(starts):
                rng = np.random.default_rng([params.seed, 13, 100 + int(name), k])
                out.append(from_trace(trace, float(start), spec, rng, f"trace_{name}_{k:03d}"))
    return train, test, described


def domain(episode: Episode) -> str:
    """Baselines are tuned per synthetic regime, and once for all real traces."""
    return "trace" if episode.regime == "trace" else episode.regime


def scale_of(episode: Episode) -> float:
    """What an error is measured against when traces of different scales are pooled: the median target."""
    return float(np.median(episode.log.target_rtt_s[episode.scored]))


def relative_mae(estimates: list[np.ndarray], episodes: list[Episode]) -> float:
    """Mean over groups of (pooled MAE / median target), so that a 1 s path does not outweigh a 5 ms one."""
    by_group: dict[str, list[float]] = {}
    for est, ep in zip(estimates, episodes, strict=True):
        err = np.abs(est - ep.log.target_rtt_s)[ep.scored]
        by_group.setdefault(ep.group, []).append(float(np.mean(err)) / max(scale_of(ep), 1e-9))
    return float(np.mean([np.mean(v) for v in by_group.values()]))


def tune(train: list[Episode], cfg: FitDelayParams) -> dict[str, dict[str, baselines.Choice]]:
    """The best candidate of each baseline, per domain, on the training episodes."""
    candidates = baselines.grid(cfg.srtt_alphas, cfg.median_windows, cfg.rls_orders, cfg.rls_forgettings)
    tuned: dict[str, dict[str, baselines.Choice]] = {}
    domains = sorted({domain(e) for e in train})
    for dom in tqdm(domains, desc="fit-delay: tune baselines", unit="domain", leave=False):
        episodes = [e for e in train if domain(e) == dom]
        observed = [e.log.observed() for e in episodes]
        for name, options in candidates.items():
            scores = [relative_mae([c.run(o, PERIOD_S) for o in observed], episodes) for c in options]
            tuned.setdefault(dom, {})[name] = options[int(np.argmin(scores))]
    return tuned


def pick_base(train: list[Episode], cfg: FitDelayParams) -> baselines.Choice:
    """The GRU's base: one baseline with one setting for every network (the GRU cannot be told which network
    it is on), the one with the lowest relative MAE over all training episodes."""
    candidates = baselines.grid(cfg.srtt_alphas, cfg.median_windows, cfg.rls_orders, cfg.rls_forgettings)
    observed = [e.log.observed() for e in train]
    best, best_score = None, np.inf
    for options in candidates.values():
        for c in options:
            score = relative_mae([c.run(o, PERIOD_S) for o in observed], train)
            if score < best_score:
                best, best_score = c, score
    return best


def gru_inputs(
    episodes: list[Episode], base: baselines.Choice
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Stacked features, base estimates, target ratios and score masks (episodes × ticks)."""
    xs, bs, rs, ms = [], [], [], []
    for e in episodes:
        obs = e.log.observed()
        b = base.run(obs, PERIOD_S)
        xs.append(delay_rnn.features(obs, b, PERIOD_S))
        bs.append(b)
        with np.errstate(invalid="ignore", divide="ignore"):
            rs.append(e.log.target_rtt_s / b - 1.0)
        ms.append(e.scored & np.isfinite(b) & (b > 0))
    length = max(len(b) for b in bs)
    if any(len(b) != length for b in bs):
        raise ValueError("episodes of unequal length")
    return np.stack(xs), np.stack(bs), np.stack(rs), np.stack(ms)


def bootstrap(errors: list[np.ndarray], rng: np.random.Generator, resamples: int) -> dict:
    """MAE and p95 absolute error (ms) with 95 % intervals from resampling whole episodes."""
    sums = np.array([e.sum() for e in errors])
    counts = np.array([len(e) for e in errors])
    thin = [e[::5] for e in errors]  # p95 on every 5th tick (10 ms apart) keeps the resampling cheap
    pooled = np.concatenate(errors)
    mae_draws, p95_draws = [], []
    for _ in range(resamples):
        pick = rng.integers(len(errors), size=len(errors))
        mae_draws.append(sums[pick].sum() / counts[pick].sum())
        p95_draws.append(np.percentile(np.concatenate([thin[i] for i in pick]), 95))
    ms = 1e3
    return {
        "mae_ms": round(float(pooled.mean()) * ms, 4),
        "mae_ci95_ms": [round(float(np.percentile(mae_draws, q)) * ms, 4) for q in (2.5, 97.5)],
        "p95_ms": round(float(np.percentile(pooled, 95)) * ms, 4),
        "p95_ci95_ms": [round(float(np.percentile(p95_draws, q)) * ms, 4) for q in (2.5, 97.5)],
    }


def run(params: Params, models_dir: Path, metrics_path: Path) -> dict:
    if params.fit_delay is None:
        raise ParamsError("params: the fit_delay section is missing")
    if params.teleop is None:
        raise ParamsError("params: fit_delay needs the teleop section (it defines the channel)")
    cfg = params.fit_delay
    train, test, described = build_episodes(params)
    log.info(
        "%d training and %d test episodes of %.1f s at %g ms ticks",
        len(train),
        len(test),
        params.teleop.duration_s,
        PERIOD_S * 1e3,
    )
    tuned = tune(train, cfg)
    base = pick_base(train, cfg)
    log.info("GRU base (best baseline on all training episodes): %s", base.label())

    x, _, ratio, mask = gru_inputs(train, base)
    x_test, b_test, _, _ = gru_inputs(test, base)
    models, seed_estimates = [], []
    for seed in cfg.seeds:
        bar = tqdm(total=cfg.epochs, desc=f"fit-delay: GRU seed {seed}", unit="epoch", leave=False)
        model = delay_rnn.train(
            x,
            ratio,
            mask,
            cfg.hidden,
            cfg.epochs,
            cfg.lr,
            cfg.batch_episodes,
            params.seed * 1000 + seed,
            progress=lambda e, loss, bar=bar: (bar.update(1), bar.set_postfix(rel_mae=f"{loss:.4f}")),
        )
        bar.close()
        models.append(model)
        seed_estimates.append(delay_rnn.predict(model, x_test, b_test))

    shape = shape_of(params.teleop)
    groups = sorted({e.group for e in test}, key=lambda g: (g.startswith("trace"), g))
    rng = np.random.default_rng([params.seed, 13, 999])
    metrics: dict = {
        "target": TARGET,
        "units": "ms",
        "seed_mae_ms": SEED_MAE_MS,
        "control_period_ms": PERIOD_S * 1e3,
        "split": {
            "synthetic": f"{cfg.train_episodes} training and {cfg.test_episodes} test episodes per regime, fresh seeds",
            "train_traces": cfg.train_traces,
            "test_traces": cfg.test_traces,
        },
        "traces": described,
        "variable_regime": {
            "mean_ms": shape.variable_mean_s * 1e3,
            "sigma_ms": shape.variable_sigma_s * 1e3,
            "correlation_s": shape.variable_correlation_s,
            "reorder_fraction": round(
                float(
                    np.mean(
                        [
                            network.reorder_fraction(e.log.true_forward_s, PERIOD_S)
                            for e in test
                            if e.regime == "variable"
                        ]
                        or [0.0]
                    )
                ),
                5,
            ),
        },
        "gru": {
            "base": base.label(),
            "hidden": cfg.hidden,
            "seeds": cfg.seeds,
            "parameters": int(sum(p.numel() for p in models[0].parameters())),
        },
        "tuned_baselines": {d: {n: c.label() for n, c in v.items()} for d, v in tuned.items()},
        "mae_ms": {},
        "groups": {},
    }
    for group in groups:
        idx = [i for i, e in enumerate(test) if e.group == group]
        eps = [test[i] for i in idx]
        dom = domain(eps[0])
        estimates: dict[str, list[np.ndarray]] = {}
        for name, choice in tuned[dom].items():
            estimates[name] = [choice.run(e.log.observed(), PERIOD_S) for e in eps]
        for s_index, seed in enumerate(cfg.seeds):
            estimates[f"gru_seed{seed}"] = [seed_estimates[s_index][i] for i in idx]
        bound_mae = closed_form = None
        if eps[0].regime in network.SYNTHETIC_REGIMES:
            preds, forms = [], []
            for e in eps:
                p, form = oracle.predict(
                    e.regime, e.log, shape, e.forward_age, e.backward_age, params.teleop.loss
                )
                preds.append(p)
                if form is not None:
                    forms.append(form[e.scored])
            estimates["bound"] = preds
            if forms:
                closed_form = float(np.mean(np.concatenate(forms)))
        errors = {
            n: [np.abs(est - e.log.target_rtt_s)[e.scored] for est, e in zip(v, eps, strict=True)]
            for n, v in estimates.items()
        }
        table = {n: bootstrap(err, rng, cfg.bootstrap) for n, err in errors.items()}
        if "bound" in table:
            bound_mae = table["bound"]["mae_ms"]
        names_baselines = list(tuned[dom])
        best = min(names_baselines, key=lambda n: table[n]["mae_ms"])
        gru_names = [f"gru_seed{s}" for s in cfg.seeds]
        gru_mae = np.array([table[n]["mae_ms"] for n in gru_names])
        main = gru_names[0]
        for row in table.values():
            if bound_mae:
                row["ratio_to_bound"] = round(row["mae_ms"] / bound_mae, 4)
            row["ratio_to_best_baseline"] = (
                round(row["mae_ms"] / table[best]["mae_ms"], 4) if table[best]["mae_ms"] > 0 else None
            )
        entry = {
            "regime": eps[0].regime,
            "test_episodes": len(eps),
            "test_ticks": int(sum(len(x) for x in errors[main])),
            "median_target_ms": round(
                float(np.median(np.concatenate([e.log.target_rtt_s[e.scored] for e in eps]))) * 1e3, 3
            ),
            "best_baseline": best,
            "best_baseline_setting": tuned[dom][best].label(),
            "estimators": table,
            "gru_over_seeds": {
                "mae_ms_mean": round(float(gru_mae.mean()), 4),
                "mae_ms_min": round(float(gru_mae.min()), 4),
                "mae_ms_max": round(float(gru_mae.max()), 4),
                "mae_ms_std": round(float(gru_mae.std(ddof=1)) if len(gru_mae) > 1 else 0.0, 4),
            },
            "gru_beats_best_baseline": bool(table[main]["mae_ms"] < table[best]["mae_ms"]),
            "gru_beats_best_baseline_every_seed": bool(np.all(gru_mae < table[best]["mae_ms"])),
        }
        if bound_mae is not None:
            entry["bound_mae_ms"] = bound_mae
            if closed_form is not None:
                entry["bound_closed_form_mae_ms"] = round(closed_form * 1e3, 4)
        metrics["groups"][group] = entry
        metrics["mae_ms"][group] = {n: row["mae_ms"] for n, row in table.items()}
        log.info(
            "%s: MAE (ms) best baseline %s %.3f, GRU %.3f (seeds %.3f–%.3f)%s",
            group,
            best,
            table[best]["mae_ms"],
            table[main]["mae_ms"],
            gru_mae.min(),
            gru_mae.max(),
            f", bound {bound_mae:.3f}" if bound_mae is not None else "",
        )
    from safetensors.torch import save_file

    config = {
        "kind": "delay_rnn",
        "created_by": f"flexid {__version__} fit-delay",
        "architecture": {
            "type": "GRU (no bias) + linear head (no bias): a relative correction g, estimate = base·(1 + g)",
            "hidden": cfg.hidden,
            "features": list(delay_rnn.FEATURES),
            "base": {"name": base.name, "params": dict(base.params)},
            "control_period_s": PERIOD_S,
            "output": "round trip of the command sent at this tick, s (see metrics 'target')",
        },
        "trainer": {
            "name": "Adam, mean relative absolute error, float64, one thread",
            "epochs": cfg.epochs,
            "lr": cfg.lr,
            "batch_episodes": cfg.batch_episodes,
            "seed": params.seed * 1000 + cfg.seeds[0],
        },
        "training": {"episodes": len(train), "traces": cfg.train_traces, "regimes": cfg.regimes},
    }
    with atomic_dir(models_dir / "delay_rnn") as tmp:
        save_file(
            {k: v.contiguous() for k, v in models[0].state_dict().items()}, str(tmp / "model.safetensors")
        )
        (tmp / "config.json").write_text(json.dumps(config, indent=2) + "\n")
        (tmp / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    write_json(metrics_path, metrics)
    return metrics
