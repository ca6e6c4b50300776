"""The tracked delay estimator on test stretches nobody had scored before it was designed.

The tracked estimator (`pipeline.delay.tracking`) was designed in a session whose exploration read the test
traces' scores of the time: four 120 s stretches each of 003 and 010. Those four are still among the sixteen
the test now reads (`fit_delay.test_sessions_per_trace`: the slots are spread the same way), so the headline
interval mixes stretches that informed the design with fresh ones. This check scores the tracked estimator
against the 120 s sliding median on the twelve fresh stretches of each long test trace alone, with the same
paired block bootstrap as `delay_rnn.json`, the median window and lagged line fit-delay recorded there
(`selection.tracked`), and, where fit-delay chose the tracked estimator with the overdue floor
(`pipeline.delay.gap.overdue`, `selection.chosen.trace`), that one too. Not a speed benchmark: it lives here because it is a one-off audit with its machine, not a stage output.

    python -m pipeline.bench.delay_fresh --write
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from pipeline.delay import baselines, episodes, gap, rtt_traces, scoring, tracking
from pipeline.delay.selection import paired_difference

EXPLORED_SESSIONS = 4  # the test sessions per trace the design's exploration read (the old default)
METRICS = "reports/metrics/delay_rnn.json"  # fit-delay's record: the tracked estimator's window and line


def mae_ms(points: list[np.ndarray], sessions: list) -> float:
    """The MAE (ms) over the sessions' scored ticks, pooled (a missing estimate as bad as zero)."""
    errors = [scoring.errors_of(p, s)[s.scored] for p, s in zip(points, sessions, strict=True)]
    return round(float(np.mean(np.concatenate(errors))) * 1e3, 4)


def main(argv: list[str] | None = None) -> dict:
    from pathlib import Path

    from pipeline.bench.record import write_bench
    from pipeline.params.load import load_params
    from pipeline.stages import fit_delay

    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--params", default="params.yaml")
    parser.add_argument(
        "--metrics", default=METRICS, help="fit-delay's metrics (the tracked estimator's fit)"
    )
    parser.add_argument("--write", action="store_true", help="write reports/bench/delay_fresh.json")
    args = parser.parse_args(argv)
    params = load_params(args.params)
    cfg = params.fit_delay
    period = fit_delay.PERIOD_S
    data = fit_delay.build_sessions(params)
    record = json.loads(Path(args.metrics).read_text())["selection"]
    fitted, chosen = record["tracked"], record["chosen"].get("trace", tracking.NAME)
    window_s = fitted["median_window_s"]
    lagged = tracking.LaggedLine(
        tuple(fitted["lag_fractions_of_median"]), tuple(fitted["lagged_line_weights"])
    )
    rng = np.random.default_rng([params.seed, 13, 1001])
    out = {}
    for name in cfg.test_traces:
        sessions = [s for s in data.test if s.group == f"trace_{name}"]
        count = len(sessions)  # as `episodes.test_sessions_on` planned them
        if count <= EXPLORED_SESSIONS:
            out[f"trace_{name}"] = {"fresh_sessions": 0, "why": "every stretch was read by the exploration"}
            continue
        trace = rtt_traces.load(Path(params.teleop.trace_dir), name)
        starts, _ = episodes.trace_session_starts(trace, cfg.trace_session_s, count, cfg.warmup_s)
        explored, _ = episodes.trace_session_starts(
            trace, cfg.trace_session_s, EXPLORED_SESSIONS, cfg.warmup_s
        )
        fresh = [
            s for s, start in zip(sessions, starts, strict=True) if not np.isclose(explored, start).any()
        ]
        obs = [s.log.observed() for s in fresh]
        median = [baselines.median(o, window_s, period) for o in obs]
        tracked = [tracking.tracked(o, window_s, cfg.tracked_slopes, lagged, period) for o in obs]
        scale = scoring.scale_of(fresh)[f"trace_{name}"]
        scored = {tracking.NAME: tracked}
        if chosen == f"{tracking.NAME}+{gap.OVERDUE}":
            scored[chosen] = [gap.overdue(o, p, window_s, period) for o, p in zip(obs, tracked, strict=True)]
        row = out[f"trace_{name}"] = {
            "fresh_sessions": len(fresh),
            "explored_sessions": len(sessions) - len(fresh),
            "median_mae_ms": mae_ms(median, fresh),
        }
        for label, points in scored.items():
            diff, ci = paired_difference(points, median, fresh, cfg.block_s, rng, cfg.bootstrap)
            row[label] = {
                "mae_ms": mae_ms(points, fresh),
                "minus_median_ms": round(diff * scale * 1e3, 4),
                "ci95_ms": [round(c * scale * 1e3, 4) for c in ci],
                "verdict": scoring.verdict(ci),
            }
            print(
                f"trace {name}: {len(fresh)} fresh stretches, median {row['median_mae_ms']} ms, {label} "
                f"{row[label]['mae_ms']} ms, paired {row[label]['minus_median_ms']} {row[label]['ci95_ms']} "
                f"({row[label]['verdict']})"
            )
    if args.write:
        print(write_bench("delay_fresh", {"median_window_s": window_s, "traces": out}))
    return out


if __name__ == "__main__":
    main()
