"""The run report: the whole `dvc repro` told for a reviewer, every number read from the run's files.

Each section is a function of the run's metrics (and `dvc.lock`), so the report of a run is a pure
function of what that run wrote: change a metric and the report changes; remove one and the report says
'not measured'. Seeds' numbers stand beside flexid's, labelled as the seeds' claims.
"""

from __future__ import annotations

from pathlib import Path

import yaml

from pipeline.report.document import Code, Figure, Para, Section, Table
from pipeline.report.seeds import SEED_000, SEED_001, inconsistencies
from pipeline.report.values import NOT_MEASURED, Metrics, show


def stage_graph(lock_path: Path) -> Section:
    section = Section("The stage graph as run", anchor="graph")
    if not lock_path.is_file():
        return section.add(Para(f"{NOT_MEASURED}: {lock_path} is missing (run `dvc repro`)."))
    lock = yaml.safe_load(lock_path.read_text()) or {}
    rows = []
    for name, stage in (lock.get("stages") or {}).items():
        outs = stage.get("outs", [])
        rows.append(
            [
                name,
                f"`{stage.get('cmd', '')}`",
                str(len(stage.get("deps", []))),
                ", ".join(f"{o['path']} ({str(o.get('md5', ''))[:8]})" for o in outs) or "-",
            ]
        )
    section.add(
        Para(
            "Every stage recorded in dvc.lock, with the command it ran and the content hash of each output "
            "(the first 8 hex digits of DVC's md5): a reviewer who reruns `dvc repro` with the same params can "
            "compare them."
        ),
        Table(["stage", "command", "deps", "outputs (hash)"], rows),
    )
    return section


def simulated_rig(m: Metrics) -> Section:
    section = Section("The simulated rig", anchor="rig")
    episodes = m.get("simulate.episodes") or {}
    rows = [
        [
            name,
            show(ep.get("kind")),
            show(ep.get("duration_s"), "s"),
            show(ep.get("static_tip_sag_mm"), "mm"),
            show(ep.get("tip_lag_s"), "s"),
            show(ep.get("tracker_valid_fraction")),
        ]
        for name, ep in episodes.items()
    ]
    section.add(
        Para(
            "An Exudyn model of seed 001's arm (geometrically exact beams, compliant drives, P position loops). "
            f"The seed reports a tip lag of about 0.3 s and a best lead of {SEED_001['best_lead_s']} s."
        ),
        Table(
            ["episode", "kind", "duration", "static tip sag", "tip lag", "tracker valid"],
            rows or [[NOT_MEASURED] * 6],
        ),
        Figure(
            Path("reports/plots/simulate_circle.png"), "The seed's circle: commanded and simulated tip paths"
        ),
    )
    return section


def delays(m: Metrics) -> Section:
    section = Section("Delays: wave prior against measurement", anchor="delays")
    joints = m.get("align.joints") or {}
    rows = []
    for i, (name, joint) in enumerate(joints.items()):
        seed_prior = SEED_001["wave_prior_s"][i] if i < len(SEED_001["wave_prior_s"]) else None
        measured = joint.get("delay_s")
        rows.append(
            [
                name,
                show(joint.get("prior_s"), "ms", 1e3),
                show(seed_prior, "ms", 1e3),
                show(measured, "ms", 1e3)
                if measured is not None
                else f"{NOT_MEASURED} ({joint.get('reason', 'no reliable estimate')})",
                show(joint.get("ci_s"), "ms", 1e3),
                show(joint.get("peak_corr")),
                show(joint.get("non_stationary")),
            ]
        )
    section.add(
        Table(
            [
                "joint",
                "wave prior (flexid)",
                "wave prior (seed 001)",
                "measured delay",
                "95 % interval",
                "peak corr.",
                "non-stationary",
            ],
            rows or [[NOT_MEASURED] * 7],
            "Per-joint delay from command to encoder (cross-correlation), beside the wave-propagation priors",
        ),
        Para(
            f"Tip delay (rigid forward kinematics of the commands against the tracker): "
            f"{show(m.get('align.tip.delay_s'), 'ms', 1e3)}, interval {show(m.get('align.tip.ci_s'), 'ms', 1e3)}. "
            f"Tracker clock offset estimated by align: {show(m.get('align.tracker_clock_offset.estimated_offset_s'), 'ms', 1e3)}."
        ),
    )
    for note in m.get("align.notes") or []:
        section.add(Para(str(note)))
    section.add(
        Figure(Path("reports/plots/align_xcorr.png"), "Cross-correlation curves per joint and for the tip")
    )
    return section


def lead_sweep(m: Metrics) -> Section:
    section = Section("The lead sweep (seed 001's Table 3)", anchor="lead")
    leads = m.get("align.lead_sweep.leads_s") or []
    val = m.get("align.lead_sweep.val_mse") or []
    test = m.get("align.lead_sweep.test_mse") or []
    rows = [
        [show(lead, "s"), show(v), show(t)]
        for lead, v, t in zip(leads, val + [None] * len(leads), test + [None] * len(leads), strict=False)
    ]
    section.add(
        Table(["lead", "validation MSE (m²)", "test MSE (m²)"], rows or [[NOT_MEASURED] * 3]),
        Para(
            f"Best lead by validation: {show(m.get('align.lead_sweep.best_lead_s'), 's')} "
            f"(distinguishable from its neighbours: {show(m.get('align.lead_sweep.best_distinguishable'))}); "
            f"the seed chose {SEED_001['best_lead_s']} s among {SEED_001['lead_candidates_s']} s, with forward test "
            f"MSE {SEED_001['forward_test_mse']['0.29']} at 0.29 s (seed 001, Table 3)."
        ),
        Figure(Path("reports/plots/align_lead_sweep.png"), "Validation error against the lead"),
    )
    return section


def delay_estimator(m: Metrics) -> Section:
    section = Section("The network-delay estimator (seed 000's RNN)", anchor="delay")
    groups = m.get("delay_rnn.groups") or {}
    rows = []
    for name, group in groups.items():
        best = group.get("best_baseline")
        estimators = group.get("estimators") or {}
        base = estimators.get(best) or {}
        gru = estimators.get("gru_seed0") or {}
        rows.append(
            [
                name,
                show(best),
                f"{show(base.get('mae_ms'), 'ms')} {show(base.get('mae_ci95_ms'))}",
                f"{show(gru.get('mae_ms'), 'ms')} {show(gru.get('mae_ci95_ms'))}",
                show((group.get("gru_over_seeds") or {}).get("mae_ms_mean"), "ms"),
                show(group.get("bound_mae_ms"), "ms") if not name.startswith("trace") else "none known",
                show(gru.get("ratio_to_best_baseline")),
                show(gru.get("ratio_to_bound")),
                show(group.get("gru_beats_best_baseline_every_seed")),
            ]
        )
    section.add(
        Para(f"Target: {show(m.get('delay_rnn.target')).rstrip('.')}."),
        Table(
            [
                "regime / test trace",
                "best baseline",
                "its MAE [95 %]",
                "GRU MAE [95 %] (seed 0)",
                "GRU mean over seeds",
                "bound (Bayes)",
                "GRU / best",
                "GRU / bound",
                "GRU beats best, every seed",
            ],
            rows or [[NOT_MEASURED] * 9],
            "Held-out MAE of the delay estimate, bootstrap intervals over episodes",
        ),
        Para(
            f"Seed 000 reports an RNN MAE of {SEED_000['delay_rnn_mae_ms']} ms without saying what it predicts or "
            "on which network; the table above is on held-out episodes and, for the traces, on networks not seen "
            "in training."
        ),
    )
    return section


def claims_not_supported(m: Metrics) -> Section:
    section = Section("What the seeds claim that this run does not support", anchor="claims")
    section.add(Para("The seeds' own inconsistencies, from their printed numbers:"))
    for item in inconsistencies():
        section.add(Para("• " + item))
    rnn = m.get("delay_rnn.seed_mae_ms")
    section.add(
        Para(
            f"Seed 000's delay RNN error of {SEED_000['delay_rnn_mae_ms']} ms is beside this run's measurements "
            f"in the delay-estimator section ({'present' if rnn is not None else NOT_MEASURED})."
        )
    )
    return section


def benchmarks(bench_dir: Path) -> Section:
    import json

    section = Section("Benchmarks (reports/bench)", anchor="bench")
    rows = []
    for path in sorted(Path(bench_dir).glob("*.json")):
        payload = json.loads(path.read_text())
        machine = payload.get("machine", {})
        rows.append(
            [
                path.name,
                show(payload.get("measured_utc")),
                show(machine.get("cpu_model")),
                show(machine.get("cores")),
            ]
        )
    section.add(
        Para(
            "Each benchmark file holds ratios measured side by side in one run, with the machine it ran on."
        ),
        Table(["file", "measured (UTC)", "CPU", "cores"], rows or [[NOT_MEASURED] * 4]),
    )
    return section


def build(
    metrics_dir: Path, lock_path: Path, bench_dir: Path, extra: list[Section] | None = None
) -> list[Section]:
    m = Metrics(metrics_dir)
    sections = [stage_graph(lock_path), simulated_rig(m), delays(m), lead_sweep(m)]
    sections += [delay_estimator(m)]
    sections += extra or []
    sections += [claims_not_supported(m), benchmarks(bench_dir)]
    sections.append(
        Section("How to reproduce", anchor="repro").add(
            Code("./dev.sh pipeline   # dvc repro of the whole graph")
        )
    )
    return sections
