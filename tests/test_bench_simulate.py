"""`flexid bench simulate` measures what it says, side by side in one run (moved here from test_cli.py and
extended with the pre-step and Newton tolerance sections of issue 26)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline.bench import simulate as bench_simulate
from pipeline.sim import flexarm

pytestmark = pytest.mark.slow


def test_bench_simulate_prints_ratios_side_by_side(repo_root, capsys, tmp_path, monkeypatch):
    calls = [0]
    interpolate = flexarm.held_command

    def counted(*args):
        calls[0] += 1
        return interpolate(*args)

    monkeypatch.setattr(flexarm, "held_command", counted)
    results = bench_simulate.main(
        repo_root / "params.smoke.yaml", 0.8, [1], [2.0], [1e-4], 1, out_dir=tmp_path
    )
    written = json.loads((tmp_path / "simulate.json").read_text())
    rows = results["rows"]
    assert written["machine"]["cpu_model"] and len(written["results"]["rows"]) == len(rows)
    out = capsys.readouterr().out
    assert [r["config"] for r in rows] == ["default", "1 el/link", "step 2 ms"]
    assert rows[0]["wall_ratio_to_default"] == 1.0 and rows[0]["max_tip_difference_mm"] == 0.0
    # the ratios are the ratios of what was measured: simulated seconds per wall (and CPU) second, wall time
    # against the default's, and the tip against the default run's tip (zero for itself, sub-mm for a coarser
    # mesh or a halved step: a tip compared with anything but the default run's would be off by the arm's reach)
    segment_s = written["results"]["segment_s"]
    assert segment_s == 0.8
    for r in rows:
        assert r["wall_s"] > 0 and r["realtime_factor"] * r["wall_s"] == pytest.approx(segment_s, rel=1e-3)
        assert r["cpu_s"] > 0 and r["realtime_factor_cpu"] * r["cpu_s"] == pytest.approx(segment_s, rel=1e-3)
        assert r["wall_ratio_to_default"] == pytest.approx(r["wall_s"] / rows[0]["wall_s"], rel=1e-12)
    assert all(0.0 < r["max_tip_difference_mm"] < 2.0 for r in rows[1:])
    for mine, on_disk in zip(rows, written["results"]["rows"], strict=True):
        assert on_disk["wall_s"] == pytest.approx(mine["wall_s"], rel=1e-5)
    assert "wall / default" in out and "tip diff mm" in out

    # pre-step: one run went through the interpolating pre-step (one interpolation per 4 ms step, plus the
    # two command columns), the four others through the table (three each), and the outputs agree exactly
    steps = round(segment_s / 0.004)
    assert calls[0] == (steps + 2) + 4 * 3
    pre_step = results["pre_step"]
    assert pre_step["identical"] is True and pre_step["max_tip_difference_m"] == 0.0
    assert pre_step["table"]["wall_ratio_to_default"] == 1.0
    assert pre_step["interpolate_wall_over_table"] == pytest.approx(
        pre_step["interpolate"]["wall_s"] / pre_step["table"]["wall_s"], rel=1e-12
    )
    assert "identical bit for bit" in out

    # Newton tolerance: the default first; a looser one needs fewer iterations and moves the tip, a little
    default, loose = results["newton_tolerance"]
    assert default["newton_tolerance"] == 1e-6 and default["max_tip_difference_m"] == 0.0
    assert loose["newton_tolerance"] == 1e-4
    assert loose["newton_iterations_per_step"] < default["newton_iterations_per_step"]
    assert 0.0 < loose["max_tip_difference_m"] < 1e-5


def test_bench_simulate_fails_when_the_pre_step_paths_disagree(repo_root, tmp_path, monkeypatch):
    """The bit-for-bit check compares the two paths' runs (not a run with itself): a last-bit change in the
    interpolating path's tip is reported and fails the bench."""
    simulate_episode = flexarm.simulate_episode

    def perturbed(*args, **kwargs):
        result = simulate_episode(*args, **kwargs)
        if kwargs.get("pre_step_path") == "interpolate":
            result.tip_position_m[-1, 2] = np.nextafter(result.tip_position_m[-1, 2], 1.0)
        return result

    monkeypatch.setattr(flexarm, "simulate_episode", perturbed)
    with pytest.raises(AssertionError, match="the pre-step table changed the solve"):
        bench_simulate.main(repo_root / "params.smoke.yaml", 0.4, [], [], [], 1, out_dir=tmp_path)
    written = json.loads((tmp_path / "simulate.json").read_text())["results"]["pre_step"]
    assert written["identical"] is False and 0.0 < written["max_tip_difference_m"] < 1e-15
