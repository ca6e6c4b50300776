"""`flexid bench simulate`: the real-time factor of the default arm, and how wall time (and the answer)
changes with beam elements per link and with the step size, measured side by side in one run."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.bench.record import BENCH_DIR, write_bench
from pipeline.params import CircleParams, effective_rig, load_params
from pipeline.sim import flexarm, trajectories


def _segment(params_path: Path, duration_s: float):
    params = load_params(params_path)
    sim = params.simulate
    rig = effective_rig(params)
    circle = CircleParams(**{**sim.circle.model_dump(), "settle_s": 0.2, "ramp_s": 0.3, "revolutions": 1.0})
    full = trajectories.circle(rig, circle, sim.sensors.command_rate_hz)
    keep = full.time_s <= duration_s
    segment = trajectories.Trajectory("bench", "circle", full.time_s[keep], full.command_rad[keep], None)
    return sim, rig, segment


def main(
    params_path: Path,
    duration_s: float,
    elements: list[int],
    steps_ms: list[float],
    out_dir: Path | str = BENCH_DIR,
) -> list[dict]:
    sim, rig, segment = _segment(params_path, duration_s)
    default_elements = tuple(link.elements for link in rig.links)
    configs = [("default", default_elements, sim.step_s)]
    configs += [(f"{n} el/link", (n, n), sim.step_s) for n in elements if (n, n) != default_elements]
    configs += [
        (f"step {h:g} ms", default_elements, h / 1e3) for h in steps_ms if abs(h / 1e3 - sim.step_s) > 1e-12
    ]
    rows = []
    reference = None
    for label, n_el, step in configs:
        result = flexarm.simulate_episode(rig, segment, step, sim.joint_delay_s, elements_per_link=n_el)
        grid = np.arange(0.0, segment.duration_s, 0.01)
        tip = np.stack(
            [np.interp(grid, result.time_s, result.tip_position_m[:, k]) for k in range(3)], axis=1
        )
        if reference is None:
            reference = (result.wall_s, tip)
        rows.append(
            {
                "config": label,
                "elements": n_el,
                "step_ms": step * 1e3,
                "wall_s": result.wall_s,
                "realtime_factor": result.realtime_factor,
                "wall_ratio_to_default": result.wall_s / reference[0],
                "max_tip_difference_mm": float(np.max(np.linalg.norm(tip - reference[1], axis=1)) * 1e3),
            }
        )
    print(
        f"flexid bench simulate: {segment.duration_s:.1f} s of the circle per run, default "
        f"{default_elements[0]}+{default_elements[1]} elements at {sim.step_s * 1e3:g} ms steps"
    )
    print(
        f"{'config':<16}{'elements':>10}{'step ms':>9}{'wall s':>9}{'real-time x':>13}{'wall / default':>16}"
        f"{'tip diff mm':>13}"
    )
    for r in rows:
        print(
            f"{r['config']:<16}{r['elements']!s:>10}{r['step_ms']:>9.2g}{r['wall_s']:>9.2f}"
            f"{r['realtime_factor']:>13.2f}{r['wall_ratio_to_default']:>16.2f}{r['max_tip_difference_mm']:>13.3f}"
        )
    path = write_bench(
        "simulate",
        {
            "params": str(params_path),
            "segment_s": segment.duration_s,
            "default": {"elements": list(default_elements), "step_ms": sim.step_s * 1e3},
            "rows": rows,
        },
        out_dir,
    )
    print(f"wrote {path}")
    return rows
