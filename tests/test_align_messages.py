"""Align's messages to someone pointing it at their own rig: which channel names differ and how to fix it,
and "no wave prior" (with why) instead of "prior nan s"."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from pipeline.errors import FlexidError
from pipeline.params import parse_params
from pipeline.stages import align, ingest


def _dataset(tmp_path, names: dict[str, list[str] | None]) -> None:
    folder = tmp_path / "raw" / "run"
    folder.mkdir(parents=True)
    t = np.arange(1001) / 100.0
    rng = np.random.default_rng(0)
    cmd = np.cumsum(rng.normal(size=(len(t) + 5, 2)), axis=0)
    rows = ["t,cmd_a,cmd_b,enc_a,enc_b"] + [
        f"{tk:.4f},{c[0]:.6f},{c[1]:.6f},{e[0]:.6f},{e[1]:.6f}"
        for tk, c, e in zip(t, cmd[5:], cmd[:-5], strict=False)
    ]
    (folder / "log.csv").write_text("\n".join(rows) + "\n")
    streams = []
    for feature, columns in (("action", ["cmd_a", "cmd_b"]), ("observation.state", ["enc_a", "enc_b"])):
        stream = {"feature": feature, "file": "log.csv", "format": "csv", "columns": columns, "time": "t"}
        if names[feature] is not None:
            stream["names"] = names[feature]
        streams.append(stream)
    raw = {"ingest": {"fps": 100, "episodes_dir": str(tmp_path / "raw"), "streams": streams}}
    ingest.run(parse_params(raw), tmp_path / "ds", tmp_path / "ingest.json")


def _align(tmp_path, raw: dict):
    params = parse_params({**raw, "align": {"tip_response": None, "max_lag_s": 0.3, "bootstrap": 20}})
    return align.run(
        params, tmp_path / "ds", tmp_path / "aligned", tmp_path / "align.json", tmp_path / "plots"
    )


def test_different_channel_names_say_which_and_how_to_fix(tmp_path):
    _dataset(tmp_path, {"action": None, "observation.state": None})  # csv: the column names
    with pytest.raises(FlexidError) as caught:
        _align(tmp_path, {})
    message = str(caught.value)
    assert "action and observation.state name different channels" in message
    assert "action has ['cmd_a', 'cmd_b'], observation.state ['enc_a', 'enc_b']" in message
    assert "give both streams the same `names:` in ingest.streams" in message


def test_no_wave_prior_is_said_not_printed_as_nan(tmp_path, caplog, default_raw):
    _dataset(tmp_path, {"action": ["a", "b"], "observation.state": ["a", "b"]})
    with caplog.at_level(logging.INFO, logger="flexid.align"):
        metrics = _align(tmp_path, {})  # a real rig's params: no simulate section
    lines = [r.getMessage() for r in caplog.records if r.getMessage().startswith(("a:", "b:"))]
    assert len(lines) == 2 and all("no wave prior: the params give no rig geometry" in x for x in lines)
    assert not any("nan" in x for x in lines)
    assert metrics["joints"]["a"]["delay_s"] == pytest.approx(0.05, abs=0.011)  # 5 frames at 100 fps
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="flexid.align"):
        _align(tmp_path, {"rig": default_raw["rig"]})  # geometry, but not for joints named a, b
    lines = [r.getMessage() for r in caplog.records if r.getMessage().startswith(("a:", "b:"))]
    assert lines and all(
        "no wave prior: computed only for the rig section's joint1, joint2, joint3" in x for x in lines
    )
