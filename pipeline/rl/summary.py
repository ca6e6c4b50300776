"""finetune.json's comparison: per regime, every controller's means with bootstrap intervals; the paired
tests (floor against no compensation first, then the echo alignment against the estimate's, and flexid
against its base, the regime's best classical controller by the validation rule of `pipeline.rl.tune`),
Holm-corrected together; the stability after the delay jump; and seed 000's table as printed, beside ours."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from pipeline.params import FinetuneParams
from pipeline.rl import evaluate, stats, train
from pipeline.sim import teleop

# Seed 000's Section 6 as printed (its flexid rows per regime; the Smith baseline only under variable delay)
SEED_TABLE = {
    "flexid": {
        "constant": {"render_rms_n": 0.32, "joint_rms_rad": 0.005, "energy_nm2s": 1.24, "stability_s": 12},
        "variable": {"render_rms_n": 0.48, "joint_rms_rad": 0.008, "energy_nm2s": 1.39, "stability_s": 11},
        "burst": {"render_rms_n": 0.60, "joint_rms_rad": 0.011, "energy_nm2s": 1.58, "stability_s": 10},
    },
    "smith": {"variable": {"render_rms_n": 0.68, "joint_rms_rad": 0.015, "energy_nm2s": 1.70}},
}
SEED_INCONSISTENCIES = [
    "force error: the text claims 42 % less than the Smith predictor; its table gives (0.68 − 0.48) / 0.68 = 29 % "
    "(42 % is 0.20 / 0.48, the difference over the smaller number)",
    "trajectory error: the text claims 56 % better; the table gives (0.015 − 0.008) / 0.015 = 47 %",
    "energy: the text says it rose by 10 %; the table shows 1.39 against 1.70 N·m²·s, 18 % less",
    "'across all delay regimes': the Smith baseline is given only for the variable regime",
    "trials: six per condition in Section 5.2, five in the commentary",
    "stability: 'time until divergence' of 10-12 s while 'no divergence observed in any trial'",
]
DEFINITIONS = {
    "render_rms_n": "E_f, the seed's: RMS over the episode of |f̂ − f|, the force rendered to the operator "
    "against the true contact force now (N)",
    "joint_rms_rad": "E_q: RMS of |q − q_des|, q_des the nominal trajectory (rad)",
    "energy_nm2s": "∫|τ|² dt of the applied joint torques (N²·m²·s)",
    "stability_s": "jump trials: time from a 10 → 300 ms one-way delay jump (at 1.5 s) to divergence, torque "
    "saturation, the operator's command at its limit or the pressing force leaving (0, 20 N]; the time left "
    "when none (s)",
    "task_force_rms_n": "second metric, the task's: RMS of |contact force − desired force| at the robot (N)",
    "task_force_rms_contact_n": "the same from 1 s on (N)",
    "tests": "paired over the same seeds: a − b; mean with a percentile-bootstrap 95 % interval, Wilcoxon "
    "signed-rank and sign-flip permutation p-values, p_holm = sign-flip p Holm-corrected over every test here",
}


def regime_tests(trials: dict[str, list[dict]], regime: str, base: str, seed: int) -> list[dict]:
    wanted = [
        ("floor", "no_comp", "render_rms_n"),
        ("floor", "no_comp", "task_force_rms_contact_n"),
        ("smith_echo", "smith", "render_rms_n"),
        ("flexid", base, "render_rms_n"),
    ]
    return [{"regime": regime, **evaluate.paired_test(trials, a, b, m, seed)} for a, b, m in wanted]


def compare(
    rows: dict[str, dict[str, list[dict]]],
    jump_rows: dict[str, list[dict]],
    bases: dict[str, str],
    seed: int,
) -> dict:
    """rows[regime][controller] = trials (every task, seed order); jump_rows[controller] = the jump trials;
    bases[regime] = flexid's base there (the best classical controller by the validation rule)."""
    per_regime: dict = {}
    tests: list[dict] = []
    for regime, trials in rows.items():
        base = bases[regime]
        per_regime[regime] = {"controllers": evaluate.summarise(trials, seed), "best_classical": base}
        tests += regime_tests(trials, regime, base, seed)
    if jump_rows:
        jump_base = bases.get(evaluate.JUMP, bases.get("all"))
        tests.append(
            {
                "regime": evaluate.JUMP,
                **evaluate.paired_test(jump_rows, "flexid", jump_base, "stability_s", seed),
            }
        )
    for test, p in zip(tests, stats.holm([t["p_sign_flip"] for t in tests]), strict=True):
        test["p_holm"] = p
        test["verdict"] = stats.verdict(test)
    for regime, trials in rows.items():
        per_regime[regime]["tests"] = [t for t in tests if t["regime"] == regime]
        if "smith_exact_model" in trials and "smith_echo" in trials:
            # what an exact model would remove from smith_echo's E_f (not a test: a diagnostic, uncorrected)
            per_regime[regime]["model_mismatch_share"] = evaluate.paired_test(
                trials, "smith_echo", "smith_exact_model", "render_rms_n", seed
            )

    def first(regime: str, a: str, b: str, metric: str = "render_rms_n") -> dict:
        return next(t for t in tests if (t["regime"], t["a"], t["b"], t["metric"]) == (regime, a, b, metric))

    findings = {
        "floor_below_no_comp_every_regime": all(
            (first(r, "floor", "no_comp")["ci95_bootstrap"] or [0, 0])[1] < 0 for r in rows
        ),
        "flexid_never_significantly_worse_than_base": all(
            first(r, "flexid", bases[r])["verdict"] != "higher" for r in rows
        ),
        "flexid_significantly_better_than_base": [
            r for r in rows if first(r, "flexid", bases[r])["verdict"] == "lower"
        ],
        "flexid_minus_base_render_rms_n": {
            r: {
                "base": bases[r],
                "mean": first(r, "flexid", bases[r])["mean_difference"],
                "ci95_bootstrap": first(r, "flexid", bases[r])["ci95_bootstrap"],
            }
            for r in rows
        },
    }
    return {
        "per_regime": per_regime,
        "stability_after_jump": evaluate.summarise(jump_rows, seed) if jump_rows else {},
        "tests": tests,
        "findings": findings,
    }


def seed_shaped_table(metrics: dict) -> dict:
    """Per regime, seed 000's columns for every controller (E_f, E_q, energy, stability), seed's numbers beside."""
    out: dict = {}
    stability = metrics.get("stability_after_jump") or {}
    for regime, block in metrics["per_regime"].items():
        rows = {}
        for name, s in block["controllers"].items():
            rows[name] = {
                "render_rms_n": s["render_rms_n"]["mean"],
                "joint_rms_rad": s["joint_rms_rad"]["mean"],
                "energy_nm2s": s["energy_nm2s"]["mean"],
                "stability_s": (stability.get(name) or {}).get("stability_s", {}).get("mean"),
            }
        out[regime] = {
            "measured": rows,
            "seed_flexid": SEED_TABLE["flexid"].get(regime),
            "seed_smith": SEED_TABLE["smith"].get(regime),
        }
    return out


def operator_loop(cfg: FinetuneParams) -> dict:
    """The benchmark operator's derived gain and crossover per task, and the round trip that uses up its margin."""
    out = {"bandwidth_hz": cfg.operator.bandwidth_hz, "phase_margin_deg": cfg.operator.phase_margin_deg}
    for task in cfg.tasks:
        world = teleop.Teleop(
            replace(train.teleop_config(cfg, 0.2, ""), task=task, randomise=0.0, zero_delay=True),
            np.random.default_rng(0),
        )
        crossover = world.operator_crossover_rad_s
        out[task] = {
            "gain_m_per_ns": world.operator.gain_m_per_ns,
            "crossover_rad_s": crossover,
            "round_trip_at_zero_margin_ms": 1e3 * np.deg2rad(cfg.operator.phase_margin_deg) / crossover,
        }
    return out


def residual_note(metrics: dict) -> str:
    """By how much flexid's residual is (or is not) better than its base, and the measured reasons: the best
    non-zero candidate's validation E_f against the zero correction's, and what an exact robot model would
    remove from smith_echo's E_f (the ceiling of a correction that makes the robot act like its model)."""
    grid = metrics["training"].get("advantage_threshold_grid") or []
    zero = next((g for g in grid if g["weights"] == "checkpoint"), None)
    others = [g for g in grid if g["weights"] != "checkpoint"]
    parts = []
    for regime, d in metrics["findings"]["flexid_minus_base_render_rms_n"].items():
        ci = d["ci95_bootstrap"] or [float("nan")] * 2
        parts.append(f"{regime}: flexid − {d['base']} {d['mean']:+.3f} N [{ci[0]:+.3f}, {ci[1]:+.3f}]")
    note = "; ".join(parts) + "."
    if zero is not None and others:
        best = min(others, key=lambda g: g["render_rms_n"])
        note += (
            f" On the validation seeds the best correcting policy (the {best['weights']} weights, threshold "
            f"{best['threshold']:g}) had pooled E_f {best['render_rms_n']:.3f} N against the zero correction's "
            f"{zero['render_rms_n']:.3f} N ({best['render_rms_n'] - zero['render_rms_n']:+.3f} N)."
        )
    checks = metrics["training"].get("validation_checks") or []
    # (FQI's checks carry the Bellman residual, stated below with the curve; the DQN's the TD loss)
    held = [c for c in checks if c.get("held_out_td_loss") is not None and "iteration" not in c]
    if len(checks) >= 2:
        note += (
            " Training's validation E_f by check: "
            + ", ".join(f"{c['render_rms_n']:.3f}" for c in checks)
            + " N"
            + (
                f"; the held-out batch's TD loss {held[0]['held_out_td_loss']:.3g} → {held[-1]['held_out_td_loss']:.3g}"
                if held
                else ""
            )
            + f" ({'converged' if metrics['training'].get('converged') else 'not converged'} by the rule)."
        )
    curve = [r for r in metrics["training"].get("residual_curve") or [] if "held_out_bellman_rms" in r]
    if curve:
        note += (
            f" Fitted-Q iteration ({len(curve)} regressions): the held-out Bellman residual (RMS, reward units) "
            f"{curve[0]['held_out_bellman_rms']:.3g} → {curve[-1]['held_out_bellman_rms']:.3g}, the step between "
            f"iterates {curve[0]['held_out_step_rms']:.3g} → {curve[-1]['held_out_step_rms']:.3g}."
        )
    selection = (metrics.get("tuning") or {}).get("base_selection") or {}
    robot_side = {
        r: b["controllers"]["smith_echo_force"]
        for r, b in (selection.get("per_regime") or {}).items()
        if r != "all" and "difference_n" in b["controllers"].get("smith_echo_force", {})
    }
    if robot_side and selection.get("incumbent") == "smith":
        note += (
            " What a robot-side torque over the predictor has shown on the validation seeds (smith_echo_force"
            " − smith, the tuned force loop through the same gate): "
            + ", ".join(
                f"{v['difference_n']:+.3f} N [{v['ci95_bootstrap'][0]:+.3f}, {v['ci95_bootstrap'][1]:+.3f}]"
                f" ({r})"
                for r, v in robot_side.items()
                if v.get("ci95_bootstrap")
            )
            + "."
        )
    shares = {
        r: b["model_mismatch_share"]["mean_difference"]
        for r, b in metrics["per_regime"].items()
        if "model_mismatch_share" in b
    }
    if shares:
        note += (
            " An exact robot model would change smith_echo's E_f by "
            + ", ".join(f"{-v:+.3f} N ({r})" for r, v in shares.items())
            + ": the rest of the base's error is the delay itself (the predictor renders the undelayed loop's"
            " force, which the robot reaches one forward delay later), which a torque at the robot cannot"
            " bring forward."
        )
    return note
