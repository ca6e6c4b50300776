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
from pipeline.report.values import NOT_APPLICABLE, NOT_MEASURED, Metrics, refused, rounded_text, show


def stage_graph(lock_path: Path) -> Section:
    section = Section("The stage graph as run", anchor="graph")
    if not lock_path.is_file():
        return section.add(Para(f"{NOT_MEASURED}: {lock_path} is missing (run `dvc repro`)."))
    lock = yaml.safe_load(lock_path.read_text()) or {}
    rows = []
    for name, stage in (lock.get("stages") or {}).items():
        if name == "report":  # its own entry is the previous run's: the report would describe itself
            continue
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


def _holm(test: dict) -> str:
    """A paired test's Holm-corrected p; where there is none, why: every paired difference is zero (the
    two controllers are the same one), so there is nothing to test."""
    if test.get("p_holm") is not None:
        return f"Holm p = {show(test['p_holm'])}"
    if test.get("ci95_bootstrap") == [0.0, 0.0] and test.get("mean_difference") == 0.0:
        return "no p-value (every paired difference is 0)"
    return f"Holm p = {NOT_MEASURED}"


def _ratio(value, bound) -> str:
    """A ratio to a bound; undefined where the bound is 0 (a constant delay, predicted exactly)."""
    if value is None and bound == 0:
        return "undefined: the bound is 0"
    return show(value)


def simulated_rig(m: Metrics) -> Section:
    section = Section("The simulated rig", anchor="rig")
    episodes = m.get("simulate.episodes") or {}
    rows = [
        [
            name,
            show(ep.get("kind")),
            show(ep.get("duration_s"), "s"),
            show(ep.get("static_tip_sag_mm"), "mm"),
            show(ep.get("tip_lag_s"), "s") if ep.get("kind") == "circle" else NOT_APPLICABLE,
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


def _stationarity(entry: dict) -> str:
    consistency = entry.get("consistency") or {}
    flag = consistency.get("non_stationary")
    if flag is None:
        return NOT_MEASURED
    return f"yes (sub-windows spread {show(consistency.get('spread_ms'), 'ms')})" if flag else "no"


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
                _stationarity(joint),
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
            f"{show(m.get('align.tip.delay_s'), 'ms', 1e3)}, interval {show(m.get('align.tip.ci_s'), 'ms', 1e3)} "
            f"(non-stationary: {_stationarity(m.get('align.tip') or {})}). "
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
    rows, bound_rows = [], []
    for name, group in groups.items():
        best, chosen = group.get("best_baseline"), group.get("chosen")
        estimators = group.get("estimators") or {}
        base, pick = estimators.get(best) or {}, estimators.get(chosen) or {}
        paired = group.get("chosen_minus_best_baseline") or {}
        if "bound_mae_ms" in group:
            oracle = f"bound {show(group['bound_mae_ms'], 'ms')} (×{_ratio(pick.get('ratio_to_bound'), group['bound_mae_ms'])})"
        elif "reference_mae_ms" in group:
            oracle = (
                f"reference {show(group['reference_mae_ms'], 'ms')} (×{show(pick.get('ratio_to_reference'))})"
            )
        else:
            oracle = "none known"
        rows.append(
            [
                name,
                f"{show(best)} {show(base.get('mae_ms'), 'ms')} {show(base.get('mae_ci95_ms'))}",
                f"{show(chosen)} {show(pick.get('mae_ms'), 'ms')} {show(pick.get('mae_ci95_ms'))}",
                f"{show(paired.get('mae_ms'), 'ms')} {show(paired.get('ci95_ms'))}",
                show(paired.get("verdict")),
                oracle,
            ]
        )
        upper = group.get("upper_bound") or {}
        bound_rows.append(
            [
                name,
                show(upper.get("over")),
                f"{show(upper.get('score_scale'))}, γ = {show(upper.get('aci_gamma'))}",
                f"{show(upper.get('coverage'))} {show(upper.get('coverage_ci95'))}",
                f"{show(upper.get('median_width_ms'), 'ms')} / {show(upper.get('mean_width_ms'), 'ms')}",
            ]
        )
    section.add(
        Para(f"Target: {show(m.get('delay_rnn.target')).rstrip('.')}."),
        Para(
            "Every choice (each baseline's setting, the best baseline, the chosen estimator among the best "
            "baseline, the fitted OU line and the GRU correction, the bound's scale and step size) is made on "
            "validation sessions; the test sessions and test traces are only scored."
        ),
        Table(
            [
                "regime / test trace",
                "best baseline (validation) MAE [95 %]",
                "chosen (validation) MAE [95 %]",
                "chosen − best, paired [95 %]",
                "verdict",
                "bound or reference",
            ],
            rows or [[NOT_MEASURED] * 6],
            "Held-out MAE of the delay estimate, block-bootstrap intervals",
        ),
        Table(
            ["regime / test trace", "over", "scores, step", "coverage [95 %]", "width median / mean"],
            bound_rows or [[NOT_MEASURED] * 5],
            "The 95 % upper bound (adaptive conformal inference), target coverage 0.95",
        ),
        Para(
            f"Seed 000 reports an RNN MAE of {SEED_000['delay_rnn_mae_ms']} ms without saying what it predicts or "
            "on which network; the tables above are on held-out sessions and, for the traces, on networks not "
            "seen in training or validation. The burst regime's oracle is a reference predictor, not a bound."
        ),
    )
    return section


def _mean_ci(node: dict | None, unit: str) -> str:
    node = node or {}
    return f"{show(node.get('mean'), unit)} {show(node.get('ci95'))}" if node else NOT_MEASURED


def fits(m: Metrics) -> Section:
    section = Section("Fits on held-out episodes (seed 001's networks)", anchor="fits")
    models = m.get("fit.models") or {}
    rows, paired, leak = [], [], []
    for name, model in models.items():
        loeo = (model.get("loeo") or {}) if isinstance(model, dict) else {}
        summary = (loeo.get("summary") or {}).get("free_run") or {}
        output_units = {o.get("unit") for o in ((model.get("spec") or {}).get("outputs") or [])}
        unit = next(iter(output_units)) if len(output_units) == 1 else ""
        if unit == "m" and "Euclidean" in str(loeo.get("metric", "")):
            unit = "mm"  # a position's error is reported as the Euclidean distance in mm
        rows.append(
            [
                name,
                show((model.get("spec") or {}).get("structure")),
                show(loeo.get("folds")),
                _mean_ci(summary.get("network"), unit),
                _mean_ci(summary.get("linear"), unit),
                _mean_ci(summary.get("trivial"), unit),
                _mean_ci(summary.get("unaligned"), unit),
            ]
        )
        differences = ((loeo.get("paired_differences") or {}).get("free_run")) or {}
        for other, diff in differences.items():
            paired.append([name, other.replace("_", " "), _mean_ci(diff, unit)])
        held = ((model.get("test") or {}).get("network") or {}).get("one_step") or {}
        leaky = (model.get("random_split") or {}).get("one_step") or {}
        if leaky:
            leak.append(
                [
                    name,
                    show(held.get("mean_fit_percent"), "%"),
                    show(leaky.get("mean_fit_percent"), "%"),
                    show(held.get("rows")),
                    show(leaky.get("rows")),
                ]
            )
        losses = ((model.get("test") or {}).get("network_loses_to")) or []
        for loss in losses:
            section.add(Para(f"{name}: the network loses to a baseline: {loss}."))
    section.add(
        Para(
            f"Metric: {show(m.get('fit.models.forward.loeo.metric'))}. Leave-one-episode-out folds; mean and 95 % "
            "interval over folds. The frame-random split, which leaks neighbouring frames into the test set, is "
            "used for no number but those of the last table, which shows how much it flatters a model."
        ),
        Table(
            [
                "model",
                "structure",
                "folds",
                "network",
                "linear (same regressors)",
                "trivial",
                "network on unaligned data",
            ],
            rows or [[NOT_MEASURED] * 7],
            "Free-run test error by leave-one-episode-out",
        ),
        Table(
            ["model", "paired difference", "mean [95 %] (below zero: the network is better)"],
            paired or [[NOT_MEASURED] * 3],
        ),
        Table(
            [
                "model",
                "one-step fit, held-out episodes",
                "one-step fit, frame-random split (leaks)",
                "test rows (episodes)",
                "test rows (random)",
            ],
            leak or [[NOT_MEASURED] * 5],
            "The same network trained and tested on the seed's frame-random split: fit % = 100·(1 − ‖y − ŷ‖/‖y − ȳ‖)",
        ),
        Para(
            f"Seed 001's Table 3 at its best lead: forward test MSE {SEED_001['forward_test_mse']['0.29']} and "
            f"inverse {SEED_001['inverse_test_mse']['0.29']} (units not stated; on a random 70/15/15 split of one "
            "recording, where test frames neighbour training frames)."
        ),
        Figure(Path("reports/plots/fit_predictions.png"), "Predicted against measured on held-out data"),
        Figure(Path("reports/plots/fit_training.png"), "Training and validation error by epoch"),
    )
    return section


def closed_loop(m: Metrics) -> Section:
    section = Section("The closed loop on the seed's circle (seed 001's Table 4)", anchor="circle")
    rows = []
    for key, label in (
        ("inverse_model", "inverse model (exported ONNX)"),
        ("rigid_ik", "rigid inverse kinematics"),
        ("desired", "desired"),
    ):
        here = m.get(f"export.closed_loop.{key}") or {}
        seed = SEED_001["circle"][
            "network" if key == "inverse_model" else "inverse_kinematics" if key == "rigid_ik" else "desired"
        ]
        rows.append(
            [
                label,
                show(here.get("centre_yz_m"), "m", digits=4),
                show(here.get("radius_m"), "m", digits=4),
                # the desired circle has no error of its own: the cells say so, not "not measured"
                *(
                    NOT_APPLICABLE if key == "desired" else show(here.get(name), "mm")
                    for name in ("radius_error_mm", "centre_error_mm", "rms_path_error_mm")
                ),
                show(seed["centre_yz_m"], "m", digits=4),
                show(seed["radius_m"], "m", digits=4),
            ]
        )
    section.add(
        Table(
            [
                "controller",
                "centre (Y, Z)",
                "radius",
                "radius error",
                "centre error",
                "RMS path error",
                "seed: centre",
                "seed: radius",
            ],
            rows,
            "Circle fitted to the tracked tip path, this run against the seed's Table 4",
        ),
        Para(show(m.get("export.closed_loop.note"))),
    )
    return section


def teleoperation(m: Metrics) -> Section:
    """Seed 000's table in its shape per regime (E_f = rendered against true force, E_q, energy, stability
    after a 10 → 300 ms jump), the seed's claimed rows beside, and the Holm-corrected paired tests."""
    section = Section("Teleoperation under delay (seed 000's table)", anchor="teleop")
    stability = m.get("finetune.stability_after_jump") or {}
    for regime, block in (m.get("finetune.per_regime") or {}).items():
        rows = []
        for name, c in (block.get("controllers") or {}).items():
            rows.append(
                [
                    name,
                    _mean_ci(c.get("render_rms_n"), "N"),
                    _mean_ci(c.get("joint_rms_rad"), "rad"),
                    _mean_ci(c.get("energy_nm2s"), "N²·m²·s"),
                    _mean_ci((stability.get(name) or {}).get("stability_s"), "s"),
                    _mean_ci(c.get("task_force_rms_contact_n"), "N"),
                ]
            )
        seed = SEED_000["dqn"].get(regime)
        if seed:
            rows.append(
                [
                    "seed 000's DQN (claimed)",
                    show(seed["force_rms_n"], "N"),
                    show(seed["joint_rms_rad"], "rad"),
                    show(seed["energy"], "N²·m²·s"),
                    "-",
                    "-",
                ]
            )
        if regime == "variable":
            smith = SEED_000["smith_variable"]
            rows.append(
                [
                    "seed 000's Smith (claimed)",
                    show(smith["force_rms_n"], "N"),
                    show(smith["joint_rms_rad"], "rad"),
                    show(smith["energy"], "N²·m²·s"),
                    "-",
                    "-",
                ]
            )
        tests = [
            f"{t['a']} − {t['b']} ({t['metric']}): {show(t.get('mean_difference'))} "
            f"{show(t.get('ci95_bootstrap'))}, {_holm(t)} ({t.get('verdict')})"
            for t in block.get("tests") or []
        ]
        section.add(
            Table(
                [
                    "controller",
                    "E_f (rendered vs true)",
                    "E_q",
                    "energy",
                    "stability after jump",
                    "task force error",
                ],
                rows,
                f"{regime} delay: mean [95 % bootstrap] over seeded trials on randomised robots never trained on; "
                f"best classical on validation: {show(block.get('best_classical'))}",
            ),
            Para("Paired tests (sign-flip, Holm-corrected over the stage): " + "; ".join(tests) + "."),
        )
    for item in m.get("finetune.seed_inconsistencies") or []:
        section.add(Para("Seed 000: " + str(item)))
    section.add(
        Figure(
            Path("reports/plots/finetune_force_error.png"),
            "Rendered force error |f̂ − f| over time under variable delay (seed 000's Figure 1)",
        )
    )
    return section


def real_data(m: Metrics) -> Section:
    section = Section("Real recordings (../shared/data/real)", anchor="real")
    arx = m.get("real.daisy_robot_arm.arx") or {}
    rows = [
        [name, refused(v, "one_step_fit_percent", "%"), refused(v, "free_run_fit_percent", "%")]
        for name, v in arx.items()
    ]
    # flexid's model: order and structure chosen on the estimation half's validation part (real.json `model`)
    order = show(m.get("real.daisy_robot_arm.model.order"))
    structure = show(m.get("real.daisy_robot_arm.model.network.structure"))
    rows.append(
        [
            f"flexid model (order {order}, {structure}, chosen on validation)",
            show(m.get("real.daisy_robot_arm.model.fit_percent.one_step"), "%"),
            show(m.get("real.daisy_robot_arm.model.fit_percent.free_run"), "%"),
        ]
    )
    section.add(
        Table(
            ["DaISy robot arm model", "one-step fit", "free-run fit"],
            rows,
            "DaISy: first half estimation, second half validation",
        ),
        Para(rounded_text(show(m.get("real.daisy_robot_arm.verdict")))),
    )
    kuka_rows = []
    for axis, motor in (m.get("real.kuka_kr300.motor_to_link") or {}).items():
        command = (m.get("real.kuka_kr300.command_to_link") or {}).get(axis) or {}
        kuka_rows.append(
            [
                axis,
                refused(motor, "delay_s", "ms", 1e3),
                show(motor.get("ci_s"), "ms", 1e3) if motor.get("ci_s") else NOT_APPLICABLE,
                refused(command, "delay_s", "ms", 1e3),
                show(command.get("ci_s"), "ms", 1e3) if command.get("ci_s") else NOT_APPLICABLE,
            ]
        )
    section.add(
        Table(
            ["KUKA KR300 axis", "motor → link", "95 %", "command → link", "95 %"],
            kuka_rows or [[NOT_MEASURED] * 5],
        )
    )
    for key, title in (("tiago", "TIAGo desired → actual"), ("so101", "SO-101 leader → follower")):
        block = m.get(f"real.{key}") or {}
        pairs = next((v for v in block.values() if isinstance(v, dict)), {})
        delay_rows = [
            [
                joint,
                refused(d, "delay_s", "ms", 1e3),
                show(d.get("ci_s"), "ms", 1e3) if d.get("ci_s") else NOT_APPLICABLE,
            ]
            for joint, d in pairs.items()
            if isinstance(d, dict)
        ]
        section.add(Table([title, "delay", "95 %"], delay_rows or [[NOT_MEASURED] * 3]))
    for name, reason in (m.get("real.refusals") or {}).items():
        section.add(Para(f"Refused: {name}: {reason}"))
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


def scale(bench_dir: Path) -> Section:
    """reports/bench/scale.json: ingest against log size, align and fit against episodes, the LM trainer's
    memory against its chunk, and 1 against 2 workers; each section with the machine and day it ran on."""
    import json

    section = Section("Scale (reports/bench/scale.json)", anchor="scale")
    path = Path(bench_dir) / "scale.json"
    sections = json.loads(path.read_text()).get("sections", {}) if path.is_file() else {}
    ingest = (sections.get("ingest") or {}).get("results") or {}
    rows = [
        [
            show(r.get("log_mb"), "MB", digits=4),
            show(r.get("episodes")),
            show(r.get("frames")),
            show(r.get("ingest_s"), "s", digits=4),
            show(r.get("peak_rss_mb"), "MB", digits=4),
        ]
        for r in ingest.get("sizes", [])
    ]
    section.add(
        Table(
            ["MCAP log", "episodes", "frames", "ingest wall time", "peak RSS"],
            rows or [[NOT_MEASURED] * 5],
            f"flexid ingest on synthetic logs (dominant part: {show(ingest.get('dominant_part'))})",
        )
    )
    episodes = (sections.get("episodes") or {}).get("results") or {}
    rows = [
        [
            stage,
            show(r.get("episodes")),
            show(r.get("frames")),
            show(r.get("time_s"), "s", digits=4),
            show(r.get("peak_rss_mb"), "MB", digits=4),
        ]
        for stage in ("align", "fit")
        for r in episodes.get(stage, [])
    ]
    section.add(
        Table(
            ["stage", "episodes", "frames", "wall time", "peak RSS"],
            rows or [[NOT_MEASURED] * 5],
            "align and fit against the number of episodes",
        )
    )
    rows = [
        [
            show(r.get("chunk_rows")),
            show(r.get("params")),
            show(r.get("peak_mb"), "MB"),
            show(r.get("bound_mb"), "MB"),
        ]
        for r in episodes.get("lm_memory", [])
    ]
    section.add(
        Table(
            ["LM chunk (rows)", "parameters P", "peak memory", "bound chunk·outputs·P + P² (float64)"],
            rows or [[NOT_MEASURED] * 4],
            "The Levenberg–Marquardt trainer's memory against its Jacobian chunk",
        )
    )
    workers = (sections.get("workers") or {}).get("results") or {}
    rows = [
        [
            name.replace("_", " "),
            show(w.get("items")) if "items" in w else NOT_APPLICABLE,  # Ray's own overhead: no items
            show(w.get("serial_s"), "s"),
            show(w.get("workers_1_s"), "s"),
            show(w.get("workers_2_s"), "s"),
            show(w.get("speedup_2_vs_serial")) if "speedup_2_vs_serial" in w else NOT_APPLICABLE,
        ]
        for name, w in workers.items()
        if isinstance(w, dict) and "serial_s" in w
    ]
    overhead = workers.get("ray_overhead") or {}
    section.add(
        Table(
            [
                "work",
                "items",
                "serial",
                "1 Ray worker",
                "2 Ray workers",
                "speed-up (2 workers / serial; at most 2)",
            ],
            rows or [[NOT_MEASURED] * 6],
            f"Ray on this machine: start {show(overhead.get('start_s'), 's')}, "
            f"{show(overhead.get('per_task_ms'), 'ms')} per task",
        )
    )
    if (Path(bench_dir) / "scale.png").is_file():
        section.add(Figure(Path(bench_dir) / "scale.png", "Cost against the size of the work"))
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
    sections += [fits(m), closed_loop(m), delay_estimator(m), teleoperation(m), real_data(m)]
    sections += extra or []
    sections += [claims_not_supported(m), scale(bench_dir), benchmarks(bench_dir)]
    sections.append(
        Section("How to reproduce", anchor="repro").add(
            Code("./dev.sh pipeline   # dvc repro of the whole graph")
        )
    )
    return sections
