"""The finetune stage's tables as Markdown, per regime: `python -m pipeline.rl.table [reports/metrics/finetune.json]`.

Seed 000's table in its shape (E_f, E_q, energy, stability) for every controller with the seed's numbers
beside, then the task's force-tracking error (labelled, second), then the paired tests (Holm-corrected)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from pipeline.errors import FlexidError


def _cell(summary: dict | None, digits: int) -> str:
    if not summary:
        return "—"
    mean, ci = summary["mean"], summary.get("ci95")
    return f"{mean:.{digits}f} [{ci[0]:.{digits}f}, {ci[1]:.{digits}f}]" if ci else f"{mean:.{digits}f}"


def _p(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.3g}"


def _test(t: dict) -> str:
    ci = t["ci95_bootstrap"]
    interval = f" [{ci[0]:+.3f}, {ci[1]:+.3f}]" if ci else ""
    return (
        f"| {t['a']} − {t['b']} | {t['metric']} | {t['mean_difference']:+.3f}{interval} | "
        f"{t['median_difference']:+.3f} | {_p(t['p_wilcoxon'])} | {_p(t['p_sign_flip'])} | {_p(t['p_holm'])} | "
        f"{t['verdict']} |"
    )


def validation_markdown(tuning: dict) -> list[str]:
    """The base selection's validation table: per training regime, each deployable controller's mean E_f and
    its paired difference against the incumbent, and the base the rule picked."""
    selection = tuning.get("base_selection")
    if not selection:
        return []
    lines = [
        f"### flexid's base on the validation seeds (incumbent {selection['incumbent']}; "
        f"{selection['rule']})",
        "",
        "| regime | base | trials | "
        + " | ".join(next(iter(selection["per_regime"].values()))["controllers"])
        + " |",
        "|---|---|---|" + "---|" * len(next(iter(selection["per_regime"].values()))["controllers"]),
    ]
    for regime, block in selection["per_regime"].items():
        cells = []
        for entry in block["controllers"].values():
            ci = entry.get("ci95_bootstrap")
            versus = (
                f" ({entry['difference_n']:+.3f} [{ci[0]:+.3f}, {ci[1]:+.3f}])"
                if "difference_n" in entry and ci
                else ""
            )
            cells.append(f"{entry['mean_render_rms_n']:.3f}{versus}")
        lines.append(f"| {regime} | {block['base']} | {block['trials']} | " + " | ".join(cells) + " |")
    return [*lines, ""]


def markdown(metrics: dict) -> str:
    lines = []
    stability = metrics.get("stability_after_jump") or {}
    for regime, block in metrics["per_regime"].items():
        seed = metrics["seed_table"]
        lines += [
            f"### {regime} (best classical on validation: {block['best_classical']})",
            "",
            "| controller | E_f (N) | E_q (rad) | energy (N²·m²·s) | stability after 10 → 300 ms (s) "
            "| task force error from 1 s (N) | gate clips |",
            "|---|---|---|---|---|---|---|",
        ]
        for name, s in block["controllers"].items():
            lines.append(
                f"| {name} | {_cell(s['render_rms_n'], 3)} | {_cell(s['joint_rms_rad'], 4)} | "
                f"{_cell(s['energy_nm2s'], 0)} | {_cell((stability.get(name) or {}).get('stability_s'), 2)} | "
                f"{_cell(s.get('task_force_rms_contact_n'), 3)} | {s['gate_clip_fraction']:.3f} |"
            )
        for who in ("flexid", "smith"):
            claimed = seed[who].get(regime)
            if claimed:
                lines.append(
                    f"| seed 000's {who} (claimed) | {claimed['render_rms_n']} | {claimed['joint_rms_rad']} | "
                    f"{claimed['energy_nm2s']} | {claimed.get('stability_s', '—')} | — | — |"
                )
        lines += [
            "",
            "| paired test | metric | mean [95 % bootstrap] | median | p Wilcoxon | p sign-flip | p Holm | verdict |",
            "|---|---|---|---|---|---|---|---|",
            *(_test(t) for t in block["tests"]),
            "",
        ]
        share = block.get("model_mismatch_share")
        if share:
            ci = share["ci95_bootstrap"] or [float("nan")] * 2
            lines += [
                f"Diagnostic: smith_echo − smith_exact_model (what an exact robot model would remove) "
                f"{share['mean_difference']:+.3f} N [{ci[0]:+.3f}, {ci[1]:+.3f}].",
                "",
            ]
    jump = [t for t in metrics.get("tests", []) if t["regime"] == "jump"]
    if jump:
        lines += [
            "### stability trials (10 → 300 ms at 1.5 s)",
            "",
            "| paired test | metric | mean [95 % bootstrap] "
            "| median | p Wilcoxon | p sign-flip | p Holm | verdict |",
            "|---|---|---|---|---|---|---|---|",
        ]
        lines += [_test(t) for t in jump] + [""]
    lines += validation_markdown(metrics.get("tuning", {}))
    note = metrics.get("findings", {}).get("residual_note")
    if note:
        lines += [f"The residual: {note}", ""]
    lines += [f"Seed 000: {item}" for item in metrics.get("seed_inconsistencies", [])]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    path = Path(args[0] if args else "reports/metrics/finetune.json")
    if not path.is_file():
        raise FlexidError(f"{path}: no finetune metrics (run `dvc repro finetune`)")
    print(markdown(json.loads(path.read_text())))
    return 0


if __name__ == "__main__":
    sys.exit(main())
