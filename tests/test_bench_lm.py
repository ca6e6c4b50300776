"""`flexid bench lm` on the synthetic fallback (no dataset): its three epoch paths agree as the bench claims
(flexid's against torch.func to rounding, against the naive analytic form bit for bit, the structured Gram
limit to rounding), and a Jacobian that
is wrong is caught by the bench's own check (the bench refuses to report ratios of unequal outputs)."""

from __future__ import annotations

import json

import pytest
import torch

from pipeline.bench import lm as bench_lm


def test_bench_lm_writes_ratios_of_paths_that_agree(tmp_path, capsys):
    report = bench_lm.main(None, repeat=1, hidden=[4], out_dir=tmp_path)
    written = json.loads((tmp_path / "lm.json").read_text())["results"]
    assert written["equal"] and report["equal"]
    for row in written["models"]:
        assert row["agreement"]["naive_analytic"]["bit_equal"]
        assert row["agreement"]["torch_func"]["jtj_max_rel"] < 1e-12
        assert row["speedup_over_torch_func"] > 0 and set(row["epoch_cpu_ms_median"]) == {
            "flexid",
            "torch_func",
            "naive_analytic",
            "structured_gram",
        }
        assert row["agreement"]["structured_gram"]["jtj_max_rel"] < 1e-12
    assert "x" in capsys.readouterr().out


def test_bench_lm_refuses_a_wrong_jacobian(tmp_path, monkeypatch):
    original = bench_lm.models.StructuredCore.jacobian_into

    def off_by_a_tenth(self, params, z, out):
        original(self, params, z, out)
        with torch.no_grad():
            out[:, :, 0] *= 1.1  # one weight's column 10 % off

    monkeypatch.setattr(bench_lm.models.StructuredCore, "jacobian_into", off_by_a_tenth)
    with pytest.raises(SystemExit, match="disagree"):
        bench_lm.main(None, repeat=1, hidden=[4], structures=["network"], out_dir=tmp_path)
