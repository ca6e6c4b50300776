"""`flexid bench lm` on the synthetic fallback (no dataset): its epoch paths agree as the bench claims
(flexid's default structured Gram and the closed-form Jacobian against torch.func to rounding, the closed
form against the naive analytic form bit for bit), and a wrong Jacobian or a wrong Gram block is caught by
the bench's own check (the bench refuses to report ratios of unequal outputs)."""

from __future__ import annotations

import json

import pytest
import torch

from pipeline.bench import lm as bench_lm
from pipeline.nn import lm_gram


def test_bench_lm_writes_ratios_of_paths_that_agree(tmp_path, capsys):
    report = bench_lm.main(None, repeat=1, hidden=[4], out_dir=tmp_path)
    written = json.loads((tmp_path / "lm.json").read_text())["results"]
    assert written["equal"] and report["equal"]
    for row in written["models"]:
        assert row["agreement"]["closed_form_vs_naive_analytic"]["bit_equal"]
        for key in ("flexid_vs_torch_func", "closed_form_vs_torch_func"):
            assert row["agreement"][key]["jtj_max_rel"] < 1e-12
        assert row["speedup_over_torch_func"] > 0
        assert set(row["epoch_cpu_ms_median"]) == {"flexid", "closed_form", "torch_func", "naive_analytic"}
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


def test_bench_lm_refuses_a_wrong_gram(tmp_path, monkeypatch):
    original = lm_gram.normal_equations

    def hidden_block_off(core, params, x, y, chunk_rows):
        jtj, jte, sse = original(core, params, x, y, chunk_rows)
        return jtj * 1.001, jte, sse  # every entry 0.1 % off

    monkeypatch.setattr(lm_gram, "normal_equations", hidden_block_off)
    with pytest.raises(SystemExit, match="disagree"):
        bench_lm.main(None, repeat=1, hidden=[4], structures=["network"], out_dir=tmp_path)
