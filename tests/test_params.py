"""The params schema refuses bad values with their key path, before any work is done."""

from __future__ import annotations

import subprocess
import sys

import pytest
import yaml

from pipeline.errors import ParamsError
from pipeline.params import effective_rig, load_params, parse_params
from tests.conftest import with_updates


def test_shipped_params_are_valid(default_params, smoke_params):
    assert default_params.rig.links[0].radius_m == pytest.approx(0.005)
    assert smoke_params.simulate.step_s > default_params.simulate.step_s


@pytest.mark.parametrize(
    ("updates", "path", "reason"),
    [
        ({"rig.links.0.radiuss_m": 0.005}, "rig.links.0.radiuss_m", "unknown key"),
        ({"simulate.stepsize": 0.001}, "simulate.stepsize", "unknown key"),
        ({"simulate.step_s": "fast"}, "simulate.step_s", "valid number"),
        ({"rig.links.1.radius_m": -0.004}, "rig.links.1.radius_m", "greater than 0"),
        ({"simulate.joint_delay_s": [0.0, -0.01, 0.0]}, "simulate.joint_delay_s", "within [0, 2] s"),
        ({"simulate.joint_delay_s": [0.0, 0.01]}, "simulate.joint_delay_s", "at least 3"),
        ({"simulate.rig.joints.position_gain_per_s": [3.45, 0.0, 3.45]}, "position_gain_per_s", "> 0"),
        ({"simulate.rig_preset": "seed"}, "simulate.rig_preset", "sane"),
        ({"simulate.step_s": 0.009}, "simulate", "fastest sensor period"),
        ({"seed": -1}, "seed", "greater than or equal to 0"),
    ],
)
def test_bad_value_is_refused_with_its_key_path(default_raw, updates, path, reason):
    with pytest.raises(ParamsError) as caught:
        parse_params(with_updates(default_raw, updates), "params.yaml")
    message = str(caught.value)
    assert message.startswith("params.yaml: invalid parameters")
    assert path in message
    assert reason in message


def test_smoke_params_are_an_overlay_of_the_defaults(repo_root, default_raw, smoke_raw):
    """params.smoke.yaml holds only what differs; everything else is params.yaml's, so they cannot drift."""
    from pipeline.params import OVERLAY_KEY, merge_overlay

    overlay = yaml.safe_load((repo_root / "params.smoke.yaml").read_text())
    assert overlay.pop(OVERLAY_KEY) == "params.yaml"
    assert merge_overlay(default_raw, overlay) == smoke_raw
    assert smoke_raw["align"] == default_raw["align"] and smoke_raw["ingest"] == default_raw["ingest"]
    assert smoke_raw["rig"]["links"][1]["radius_m"] == default_raw["rig"]["links"][1]["radius_m"]
    assert smoke_raw["rig"]["links"][1]["elements"] == 2 != default_raw["rig"]["links"][1]["elements"]


def test_an_overlay_cycle_is_refused(tmp_path):
    (tmp_path / "a.yaml").write_text("overlay_of: b.yaml\nseed: 1\n")
    (tmp_path / "b.yaml").write_text("overlay_of: a.yaml\n")
    with pytest.raises(ParamsError, match="cycle"):
        load_params(tmp_path / "a.yaml")


def test_a_real_rig_needs_no_simulate_section(default_raw):
    params = parse_params({"rig": default_raw["rig"], "align": default_raw["align"]})
    assert params.simulate is None and params.rig.shoulder_height_m == 0.5
    with pytest.raises(ParamsError, match="simulate needs the rig section"):
        parse_params({"simulate": default_raw["simulate"]})


def test_missing_and_malformed_files(tmp_path):
    with pytest.raises(ParamsError, match="not found"):
        load_params(tmp_path / "nope.yaml")
    broken = tmp_path / "broken.yaml"
    broken.write_text("simulate: [unclosed\n")
    with pytest.raises(ParamsError, match="not valid YAML"):
        load_params(broken)
    scalar = tmp_path / "scalar.yaml"
    scalar.write_text("42\n")
    with pytest.raises(ParamsError, match="mapping"):
        load_params(scalar)


def test_seed_preset_puts_table1_over_the_rig(default_params, default_raw):
    seed = parse_params(with_updates(default_raw, {"simulate.rig_preset": "seed_table1"}))
    rig = effective_rig(seed)
    assert rig.links[0].radius_m == 0.0005
    assert rig.joints.drive_stiffness_nm_per_rad == [23.0, 1.6e-4, 0.71e-4]
    plain = effective_rig(default_params)
    assert plain.links == default_params.rig.links and plain.joints == default_params.simulate.rig.joints


def test_cli_refuses_bad_params_before_any_work(tmp_path, default_raw):
    bad = tmp_path / "params.yaml"
    bad.write_text(yaml.safe_dump(with_updates(default_raw, {"simulate.rig.tip_mass_kg": "heavy"})))
    out = tmp_path / "raw"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "pipeline.cli",
            "simulate",
            "--params",
            str(bad),
            "--out",
            str(out),
            "--metrics",
            str(tmp_path / "m.json"),
            "--plots",
            str(tmp_path / "plots"),
        ],
        capture_output=True,
        text=True,
        check=False,
    )
    assert proc.returncode == 2
    assert "simulate.rig.tip_mass_kg" in proc.stderr
    assert "Traceback" not in proc.stderr
    assert not out.exists()
    assert not (tmp_path / "m.json").exists()
