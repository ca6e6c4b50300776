"""`flexid bench simulate`: the real-time factor of the default arm, and how its cost (and the answer)
changes, measured side by side in one run on the same circle segment:

- `rows`: beam elements per link and the step size against the default model (4 + 4 elements at 2 ms),
  the tip compared on a 10 ms grid (the steps differ);
- `pre_step`: the pre-step's set-point table (flexid's path) against the interpolating pre-step it
  replaced (issue 26), the solve's outputs checked equal bit for bit;
- `newton_tolerance`: looser tolerances of the dynamic solve (the static one kept at its default), with
  the Newton iterations they need and how far the tip moves, step by step.

Every configuration runs `repeat` times, interleaved (one of each, then again), and its median is kept, so
a neighbour's load lands on all of them alike. Times are the dynamic solve's alone (the model's assembly
and the static solve are a fixed cost of a few tens of ms), as wall time and as the process's CPU time:
on a shared machine the CPU time is the steadier of the two."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.bench.record import BENCH_DIR, write_bench
from pipeline.params import CircleParams, effective_rig, load_params
from pipeline.sim import flexarm, trajectories

# a SimResult's arrays that the solve computes: the pre-step paths must agree on every one, bit for bit
SOLVED_ARRAYS = (
    "time_s",
    "command_applied_rad",
    "motor_angle_rad",
    "link_angle_rad",
    "motor_torque_nm",
    "tip_position_m",
    "tip_rotation",
    "curvature_per_m",
    "static_tip_displacement_m",
)
TIP_GRID_S = 0.01  # where runs with different steps are compared


@dataclass(frozen=True)
class Config:
    """One way to solve the segment."""

    elements: tuple[int, int]
    step_s: float
    tolerance: float
    pre_step_path: flexarm.PreStepPath = "table"


def _segment(params_path: Path, duration_s: float):
    params = load_params(params_path)
    sim = params.simulate
    rig = effective_rig(params)
    circle = CircleParams(**{**sim.circle.model_dump(), "settle_s": 0.2, "ramp_s": 0.3, "revolutions": 1.0})
    full = trajectories.circle(rig, circle, sim.sensors.command_rate_hz)
    keep = full.time_s <= duration_s
    segment = trajectories.Trajectory("bench", "circle", full.time_s[keep], full.command_rad[keep], None)
    return sim, rig, segment


def _median(results: list[flexarm.SimResult], name: str) -> float:
    return float(np.median([getattr(r, name) for r in results]))


def _max_tip_difference_m(a: flexarm.SimResult, b: flexarm.SimResult) -> float:
    """Largest tip distance between two runs: step by step on the same steps, else on a 10 ms grid."""
    if np.array_equal(a.time_s, b.time_s):
        return float(np.max(np.linalg.norm(a.tip_position_m - b.tip_position_m, axis=1)))
    grid = np.arange(0.0, min(a.time_s[-1], b.time_s[-1]), TIP_GRID_S)

    def on_grid(r):
        return np.stack([np.interp(grid, r.time_s, r.tip_position_m[:, k]) for k in range(3)], axis=1)

    return float(np.max(np.linalg.norm(on_grid(a) - on_grid(b), axis=1)))


def _timing(results: list[flexarm.SimResult], reference: list[flexarm.SimResult]) -> dict:
    wall, cpu = _median(results, "wall_s"), _median(results, "cpu_s")
    rig_s = float(results[0].time_s[-1])
    return {
        "wall_s": wall,
        "cpu_s": cpu,
        "realtime_factor": rig_s / wall,
        "realtime_factor_cpu": rig_s / cpu,
        "wall_ratio_to_default": wall / _median(reference, "wall_s"),
        "cpu_ratio_to_default": cpu / _median(reference, "cpu_s"),
        "newton_iterations_per_step": results[0].newton_iterations / results[0].steps,
    }


def main(
    params_path: Path,
    duration_s: float,
    elements: list[int],
    steps_ms: list[float],
    tolerances: list[float],
    repeat: int,
    out_dir: Path | str = BENCH_DIR,
) -> dict:
    sim, rig, segment = _segment(params_path, duration_s)
    default_elements = tuple(link.elements for link in rig.links)
    default = Config(default_elements, sim.step_s, sim.newton_tolerance)
    rows = [("default", default)]
    rows += [(f"{n} el/link", Config((n, n), sim.step_s, default.tolerance)) for n in elements]
    rows += [(f"step {h:g} ms", Config(default_elements, h / 1e3, default.tolerance)) for h in steps_ms]
    rows = [(label, c) for label, c in rows if label == "default" or c != default]
    interpolating = Config(default_elements, sim.step_s, default.tolerance, "interpolate")
    loose = [Config(default_elements, sim.step_s, t) for t in tolerances if t != default.tolerance]
    configs = list(dict.fromkeys([c for _, c in rows] + [interpolating, *loose]))

    runs: dict[Config, list[flexarm.SimResult]] = {c: [] for c in configs}
    for _ in range(repeat):  # interleaved: one of each configuration, then the next round
        for c in configs:
            runs[c].append(
                flexarm.simulate_episode(
                    rig,
                    segment,
                    c.step_s,
                    sim.joint_delay_s,
                    sim.sensors.gauge_position_from_root_m,
                    c.tolerance,
                    elements_per_link=c.elements,
                    static_tolerance=sim.static_newton_tolerance,
                    pre_step_path=c.pre_step_path,
                )
            )
    reference = runs[default]
    first = reference[0]

    table_rows = [
        {
            "config": label,
            "elements": list(c.elements),
            "step_ms": c.step_s * 1e3,
            **_timing(runs[c], reference),
            "max_tip_difference_mm": _max_tip_difference_m(runs[c][0], first) * 1e3,
        }
        for label, c in rows
    ]
    old = runs[interpolating]
    identical = all(np.array_equal(getattr(old[0], a), getattr(first, a)) for a in SOLVED_ARRAYS)
    pre_step = {
        "table": _timing(reference, reference),
        "interpolate": _timing(old, reference),
        "identical": identical,
        "max_tip_difference_m": _max_tip_difference_m(old[0], first),
        "interpolate_wall_over_table": _median(old, "wall_s") / _median(reference, "wall_s"),
        "interpolate_cpu_over_table": _median(old, "cpu_s") / _median(reference, "cpu_s"),
    }
    tolerance_rows = [
        {"newton_tolerance": c.tolerance, **_timing(runs[c], reference), "max_tip_difference_m": 0.0}
        for c in [default]
    ] + [
        {
            "newton_tolerance": c.tolerance,
            **_timing(runs[c], reference),
            "max_tip_difference_m": _max_tip_difference_m(runs[c][0], first),
        }
        for c in loose
    ]
    load = os.getloadavg()
    _print(segment.duration_s, default, repeat, table_rows, pre_step, tolerance_rows, load)
    results = {
        "params": str(params_path),
        "segment_s": segment.duration_s,
        "repeat": repeat,
        "load_average_1_5_15": [round(x, 2) for x in load],
        "default": {
            "elements": list(default_elements),
            "step_ms": sim.step_s * 1e3,
            "newton_tolerance": default.tolerance,
            "static_newton_tolerance": sim.static_newton_tolerance,
        },
        "rows": table_rows,
        "pre_step": pre_step,
        "newton_tolerance": tolerance_rows,
    }
    path = write_bench("simulate", results, out_dir)
    print(f"wrote {path}")
    if not identical:
        raise AssertionError("the pre-step table changed the solve: the table path is wrong (see pre_step)")
    return results


def _print(segment_s, default, repeat, rows, pre_step, tolerance_rows, load) -> None:
    print(
        f"flexid bench simulate: {segment_s:.1f} s of the circle per run, default {default.elements[0]}+"
        f"{default.elements[1]} elements at {default.step_s * 1e3:g} ms steps, Newton tolerance "
        f"{default.tolerance:g}; medians of {repeat} interleaved runs; load average {load[0]:.1f}"
    )
    print(
        f"{'config':<16}{'elements':>10}{'step ms':>9}{'wall s':>9}{'cpu s':>8}{'real-time x':>13}"
        f"{'x (cpu)':>9}{'wall / default':>16}{'tip diff mm':>13}"
    )
    for r in rows:
        print(
            f"{r['config']:<16}{r['elements']!s:>10}{r['step_ms']:>9.2g}{r['wall_s']:>9.2f}{r['cpu_s']:>8.2f}"
            f"{r['realtime_factor']:>13.2f}{r['realtime_factor_cpu']:>9.2f}{r['wall_ratio_to_default']:>16.2f}"
            f"{r['max_tip_difference_mm']:>13.3f}"
        )
    print(
        f"pre-step: the interpolating pre-step takes {pre_step['interpolate_wall_over_table']:.3f}x the "
        f"table's wall time ({pre_step['interpolate_cpu_over_table']:.3f}x CPU); outputs "
        f"{'identical bit for bit' if pre_step['identical'] else 'DIFFERENT'} "
        f"(max tip difference {pre_step['max_tip_difference_m']:.3g} m)"
    )
    print(f"{'Newton tol':>12}{'it/step':>9}{'wall / default':>16}{'cpu / default':>15}{'tip diff m':>13}")
    for r in tolerance_rows:
        print(
            f"{r['newton_tolerance']:>12.0e}{r['newton_iterations_per_step']:>9.2f}"
            f"{r['wall_ratio_to_default']:>16.3f}{r['cpu_ratio_to_default']:>15.3f}"
            f"{r['max_tip_difference_m']:>13.2g}"
        )
