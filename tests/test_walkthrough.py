"""README "Your own rig in ten minutes", run as written: its params block is saved as the file it names and
its `flexid` commands run one by one, from a folder beside ../shared like a clean clone's."""

from __future__ import annotations

import json
import re
import shlex
from pathlib import Path

import pytest

from pipeline.bench import walkthrough as bench_walkthrough
from tests.conftest import REPO, SHARED


def walkthrough() -> tuple[str, str, list[list[str]]]:
    """(params file name, its text, the commands) parsed from the README's section (as the bench does)."""
    return bench_walkthrough.walkthrough(REPO / "README.md")


def test_walkthrough_runs_as_written(tmp_path):
    *_, commands = walkthrough()
    assert [c[:2] for c in commands] == [
        ["flexid", "ingest"],
        ["flexid", "ingest"],
        ["flexid", "align"],
        ["flexid", "fit"],
        ["flexid", "evaluate"],
    ]
    assert commands[0][2] == "--inspect"
    # run as the bench runs it: a clone-like folder beside ../shared (a link to the shared data), one fresh
    # process per command; a command that fails raises with its stderr
    rows = bench_walkthrough.run_walkthrough(REPO, SHARED, tmp_path, timeout_s=300)
    clone = tmp_path / "clone"
    outputs = [row["output"] for row in rows]

    inspect = outputs[0]
    assert "time field rec.time_cont: 2501 samples, 250 Hz" in inspect
    assert re.search(r"rec\.act_pos_se_deg .*channels × samples \(6 channels\): transpose: true", inspect)

    ingest = json.loads((clone / "my_rig" / "ingest.json").read_text())
    assert ingest["frames"] == 2501 and ingest["warnings"] == []
    align = json.loads((clone / "my_rig" / "align.json").read_text())
    joints = align["joints"]
    for axis in ("A1", "A2", "A3"):
        entry = joints[axis]
        assert "no_reliable_estimate" not in entry, entry
        assert abs(entry["delay_s"]) < 0.012 and entry["ci_s"][1] - entry["ci_s"][0] < 0.01
    for axis in ("A4", "A5", "A6"):  # the wrist axes' link-side encoders are all zeros in this log
        assert "does not move" in joints[axis]["no_reliable_estimate"]
    assert "no wave prior: the params give no rig geometry" in outputs[2]
    assert "nan" not in outputs[2]
    assert (clone / "my_rig" / "aligned" / "meta" / "info.json").is_file()
    assert (clone / "my_rig" / "plots" / "align_xcorr.png").is_file()
    assert Path(clone / "my_rig" / "dataset" / "meta" / "flexid.json").is_file()

    fit = json.loads((clone / "my_rig" / "fit.json").read_text())
    axes = ("A1", "A2", "A3")
    outside: dict[str, int] = {}
    assert sorted(fit["models"]) == [f"reference_to_link.{a}" for a in axes]  # per_output: axis
    evaluation = json.loads((clone / "my_rig" / "evaluate.json").read_text())
    assert sorted(evaluation["models"]) == [f"my_rig/models/{name}" for name in sorted(fit["models"])]
    for axis in axes:
        model = fit["models"][f"reference_to_link.{axis}"]
        assert model["split"]["scheme"] == "blocks"
        folder = clone / "my_rig" / "models" / f"reference_to_link.{axis}"
        config = json.loads((folder / "config.json").read_text())
        assert config["units"]["outputs"] == {"observation.state": "rad"}  # the unit the dataset declares
        # the README's claims, axis by axis (each choice made on the validation block, never the held-back one):
        # A1's chosen model is the FIR at the taps validation chose, below "link = reference"; A3's network
        # beats "link = reference"; A2's network, which validation preferred to the identity by a paired
        # interval below zero, loses to "link = reference" on the held-back block (the blocks disagree: the
        # README says why, and real.json's stepwise KUKA rule is the one that is at or below both)
        test = model["test"]
        rmse = {
            k: test[k]["free_run"]["channels"][f"observation.state[{axis}]"]["rmse"]
            for k in test
            if k in ("network", "linear", "trivial")
        }
        gate = model["network"]["selection"]["identity_gate"]
        assert gate["kept"] is (gate["paired_rmse_difference"]["ci95"][1] < 0), (axis, gate)
        if axis == "A1":
            assert model["network"]["structure"] == "linear"
            assert rmse["network"] == pytest.approx(rmse["linear"], rel=1e-3), (axis, rmse)
            assert rmse["network"] < rmse["trivial"], (axis, rmse)
        elif axis == "A3":
            assert rmse["trivial"] > rmse["network"] > rmse["linear"], (axis, rmse)
        else:
            assert gate["kept"] and rmse["network"] > rmse["trivial"], (axis, gate, rmse)
        outside[axis] = model["range"]["test"]["rows_outside"]
        scored = evaluation["models"][f"my_rig/models/reference_to_link.{axis}"]
        assert scored["range_warning"] is bool(outside[axis])
        # the recording the model was fitted on: labelled `seen` (params: seen: label), never `test`
        assert "test" not in scored and scored["overlap"]["episodes"] == [0]
        # rows start after the longest memory of the regressor candidates the search compared on the same rows
        first_frame = config["architecture"].get("row_rule", {}).get("first_frame", 0)
        assert scored["range"]["seen"]["rows"] == 2501 - max(max(model["spec"]["input_taps"]), first_frame)
    # the last block of the trajectory visits angles the first blocks never reached: the fit says so
    assert any(outside.values()), outside
    assert "outside the training range" in outputs[3] and "outside the training range" in outputs[4]
    assert "labelled `seen`, not a test" in outputs[4]

    # issue 27, item 8: each log says what happened, and nothing that did not
    for command, output in zip(commands, outputs, strict=True):
        assert "Using video codec" not in output, shlex.join(command)  # no stage here writes video
        assert "Warning:" not in output, f"{shlex.join(command)}: {output[-2000:]}"
    # 2501 frames at 250 Hz hold 2 sub-windows of 5 bootstrap blocks: the method says 2, not the 4 asked
    assert "2 equal sub-windows (align.consistency_windows asks 4" in align["method"]
    assert {entry["consistency"]["windows"] for entry in joints.values() if "consistency" in entry} == {2}
    # the aligned dataset keeps the units ingest recorded, and fit reads them from it
    aligned_meta = json.loads((clone / "my_rig" / "aligned" / "meta" / "flexid.json").read_text())
    assert aligned_meta["units"] == {"action": "rad", "observation.state": "rad"}
    assert "DESIGN.md" not in json.dumps(config)
