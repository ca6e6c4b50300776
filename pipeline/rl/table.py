"""The finetune stage's table as Markdown, per regime: `python -m pipeline.rl.table [reports/metrics/finetune.json]`.

Rows are the five controllers; cells are means over every task's trials with their 95 % intervals."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from pipeline.errors import FlexidError


def _cell(summary: dict, digits: int) -> str:
    mean, ci = summary["mean"], summary["ci95"]
    return f"{mean:.{digits}f} [{ci[0]:.{digits}f}, {ci[1]:.{digits}f}]" if ci else f"{mean:.{digits}f}"


def _fraction(name: str, value: float | None) -> str:
    if name in ("no_comp", "floor"):
        return "—"
    return "no gap" if value is None else f"{value:+.2f}"


def _change(test: dict) -> str:
    d, p = test["difference"], test["p_value"]
    ci = f" [{d['ci95'][0]:+.3f}, {d['ci95'][1]:+.3f}]" if d["ci95"] else ""
    return (
        f"{d['mean']:+.3f} N{ci} ({100 * (test['relative_change'] or 0):+.1f} %, p = "
        + ("n/a" if p is None else f"{p:.3g}")
        + ")"
    )


def markdown(metrics: dict) -> str:
    lines = []
    for regime, block in metrics["per_regime"].items():
        gap = block["gap_closed"]["force_rms_n"]
        gap_q = block["gap_closed"]["joint_rms_rad"]
        gap_c = block["gap_closed"]["force_rms_contact_n"]
        floor_gap = block["no_comp_minus_floor"]["force_rms_n"]["difference"]
        lines += [
            f"### {regime} ({block['flexid_vs_smith']['n']} trials per controller, all tasks)",
            "",
            "| controller | E_f (N) | E_f from 1 s (N) | E_q (rad) | energy (N·m²·s) | rendered E_f (N) | diverged "
            "| saturated | time to either (s) | gap closed E_f / E_f from 1 s / E_q |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        for name, s in block["controllers"].items():
            closed = " / ".join(_fraction(name, g.get(name)) for g in (gap, gap_c, gap_q))
            lines.append(
                f"| {name} | {_cell(s['force_rms_n'], 3)} | {_cell(s['force_rms_contact_n'], 3)} | "
                f"{_cell(s['joint_rms_rad'], 4)} | "
                f"{_cell(s['energy_nm2s'], 0)} | {_cell(s['render_rms_n'], 3)} | {s['diverged_fraction']:.2f} | "
                f"{s['saturated_fraction']:.2f} | {_cell(s['time_to_event_s'], 2)} | {closed} |"
            )
        test = block["flexid_vs_smith"]
        d = test["difference"]
        ci = d["ci95"]
        lines += [
            "",
            f"flexid − Smith, E_f: {d['mean']:+.3f} N"
            + (f" [{ci[0]:+.3f}, {ci[1]:+.3f}]" if ci else "")
            + f" ({100 * (test['relative_change'] or 0):+.1f} %), paired t-test p = "
            + ("n/a" if test["p_value"] is None else f"{test['p_value']:.3g}")
            + f"; from 1 s on: {_change(block['flexid_vs_smith_contact'])}"
            + f"; no_comp − floor: {floor_gap['mean']:+.3f} N"
            + (f" [{floor_gap['ci95'][0]:+.3f}, {floor_gap['ci95'][1]:+.3f}]" if floor_gap["ci95"] else ""),
            "",
        ]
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
