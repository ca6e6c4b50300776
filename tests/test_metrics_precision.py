"""Metrics are written at the precision they carry, so float noise cannot change their bytes (or DVC's hashes)."""

from __future__ import annotations

import json
import math

from pipeline.fsutil import round_significant, write_json


def test_float_noise_below_the_sixth_digit_does_not_change_the_file(tmp_path):
    value = 0.5631247129
    noisy = value * (1 + 3e-11)  # a different BLAS summation order on another CPU
    write_json(tmp_path / "a.json", {"rmse_mm": value, "rows": [{"mse": value * 1e-6}]})
    write_json(tmp_path / "b.json", {"rmse_mm": noisy, "rows": [{"mse": noisy * 1e-6}]})
    assert (tmp_path / "a.json").read_bytes() == (tmp_path / "b.json").read_bytes()
    assert json.loads((tmp_path / "a.json").read_text()) == {
        "rmse_mm": 0.563125,
        "rows": [{"mse": 5.63125e-07}],
    }


def test_rounding_keeps_what_is_not_a_float():
    payload = {"n": 1767268800, "flag": True, "name": "x", "none": None, "nan": math.nan, "t": (1.0, 2.5)}
    out = round_significant(payload)
    assert out["n"] == 1767268800 and out["flag"] is True and out["name"] == "x" and out["none"] is None
    assert math.isnan(out["nan"]) and out["t"] == [1.0, 2.5]
    assert round_significant(-0.000123456789) == -0.000123457 and round_significant(0.0) == 0.0
    assert round_significant(12345678.9, 6) == 12345700.0
