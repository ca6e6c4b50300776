"""The params schema refuses bad values with their key path, before any work is done."""

from __future__ import annotations

import pytest
import yaml

from pipeline.errors import ParamsError
from pipeline.params import effective_rig, load_params, parse_params
from tests.cli_helpers import run_stage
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
    proc = run_stage(
        "simulate", str(bad), out=str(out), metrics=str(tmp_path / "m.json"), plots=str(tmp_path / "plots")
    )
    assert proc.returncode == 2
    assert "simulate.rig.tip_mass_kg" in proc.stderr
    assert "Traceback" not in proc.stderr
    assert not out.exists()
    assert not (tmp_path / "m.json").exists()


# --- strict parameters (issue 11): types, duplicates, non-finite values, bounds, malformed files ----------


@pytest.mark.parametrize(
    ("updates", "path", "reason"),
    [
        ({"ingest.fps": "100"}, "ingest.fps", "valid integer"),
        ({"ingest.anti_alias": "yes"}, "ingest.anti_alias", "valid boolean"),
        ({"seed": "7"}, "seed", "valid integer"),
        ({"seed": 7.0}, "seed", "valid integer"),
        ({"simulate.rig.tip_mass_kg": "0.1"}, "simulate.rig.tip_mass_kg", "valid number"),
        ({"simulate.rig.tip_mass_kg": True}, "simulate.rig.tip_mass_kg", "valid number"),
        ({"simulate.rig.tip_mass_kg": float("nan")}, "simulate.rig.tip_mass_kg", "finite number"),
        ({"simulate.sensors.tracker_clock_offset_s": float("inf")}, "tracker_clock_offset_s", "finite"),
        ({"rig.links.0.length_m": float("inf")}, "rig.links.0.length_m", "finite"),
        ({"fit.lm.mu": float("inf")}, "fit.lm.mu", "finite number"),
        ({"simulate.joint_delay_s": [0.0, float("nan"), 0.0]}, "simulate.joint_delay_s.1", "finite"),
        ({"fit.network.hidden": [1024, 1024]}, "fit.network", "GB"),
        ({"fit.lm.epochs": 10**12}, "fit.lm.epochs", "less than or equal to 100000"),
        ({"fit_delay.epochs": 10**12}, "fit_delay.epochs", "less than or equal"),
        ({"simulate.sensors.tracker_rate_hz": 1e9}, "tracker_rate_hz", "less than or equal to 2000"),
        ({"simulate.excitation.duration_s": 1e9}, "simulate.excitation.duration_s", "less than or equal"),
        (
            {"simulate.circle.period_s": 600.0, "simulate.circle.revolutions": 100.0},
            "simulate",
            "solver steps",
        ),
        ({"simulate.step_s": 1e-9}, "simulate.step_s", "greater than or equal"),
        ({"teleop.episodes_per_case": 1000}, "teleop", "1 kHz simulation"),
        ({"ingest.streams.0.select": []}, "ingest.streams.0.select", "at least 1 item"),
        ({"ingest.streams.0.select": [-1]}, "ingest.streams.0.select.0", "greater than or equal to 0"),
        ({"ingest.episodes": []}, "ingest.episodes", "at least 1 item"),
    ],
)
def test_strict_types_finite_values_and_bounds(default_raw, updates, path, reason):
    with pytest.raises(ParamsError) as caught:
        parse_params(with_updates(default_raw, updates), "params.yaml")
    message = str(caught.value)
    assert path in message, message
    assert reason in message, message


def _yaml_file(tmp_path, text: str | bytes):
    path = tmp_path / "params.yaml"
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    return path


def test_yaml_numbers_load_as_numbers_yaml_1_2(tmp_path, repo_root):
    from pipeline.params import read_yaml

    raw = read_yaml(
        _yaml_file(tmp_path, "a: 2.0e4\nb: 1.0e10\nc: 1e-3\nd: 100\ne: yes\nf: 1_000\ng: 010\nh: true\n")
    )
    assert raw == {"a": 20000.0, "b": 1e10, "c": 1e-3, "d": 100, "e": "yes", "f": "1_000", "g": 10, "h": True}
    # the shipped files hold such numbers (drive stiffness 2.0e4, mu_max 1.0e10): they are floats now
    shipped = read_yaml(repo_root / "params.yaml")
    assert shipped["simulate"]["rig"]["joints"]["drive_stiffness_nm_per_rad"] == [2.0e4, 8.0e3, 4.0e3]
    assert isinstance(shipped["fit"]["lm"]["mu_max"], float)
    assert load_params(repo_root / "params.smoke.yaml").fit is not None


def test_duplicate_keys_are_refused_with_their_line(tmp_path):
    path = _yaml_file(tmp_path, "seed: 0\nsimulate:\n  step_s: 0.002\n  step_s: 0.001\n")
    with pytest.raises(ParamsError, match=r"duplicate key 'step_s' \(first at line 3\).* line 4") as caught:
        load_params(path)
    assert "\n" not in str(caught.value)


@pytest.mark.parametrize(
    ("content", "reason"),
    [
        (b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR", "not a UTF-8 text file"),
        ("seed: 0\nsimulate: {}\n".encode("utf-16"), "not a UTF-8 text file"),
        (b"seed: 0\x00\x01\x02\n", "binary file"),
        (b"seed: 0\nsimulate: [unclosed\n", "not valid YAML"),
        (b"seed: 0\n  bad indent: 1\n", "not valid YAML"),
        (b"seed: 0\nseed: 1\n", "duplicate key"),
        (b"\xef\xbb\xbfseed: [", "not valid YAML"),
        (b"seed: \x07\n", "not allowed in YAML"),
    ],
)
def test_malformed_files_get_one_line(tmp_path, content, reason):
    path = _yaml_file(tmp_path, content)
    with pytest.raises(ParamsError) as caught:
        load_params(path)
    message = str(caught.value)
    assert message.startswith(str(path)) and reason in message, message
    assert "\n" not in message


def test_alias_bomb_is_refused_quickly(tmp_path):
    lines = ['a0: &a0 ["x", "x", "x", "x", "x", "x", "x", "x", "x", "x"]']
    for i in range(1, 10):
        lines.append(f"a{i}: &a{i} [{', '.join([f'*a{i - 1}'] * 10)}]")
    path = _yaml_file(tmp_path, "\n".join(lines) + "\n")  # 10**10 strings once expanded
    with pytest.raises(ParamsError, match="alias bomb"):
        load_params(path)
    recursive = _yaml_file(tmp_path, "a: &a [*a]\n")
    with pytest.raises(ParamsError):
        load_params(recursive)
    big = _yaml_file(tmp_path, "# " + "x" * (2 << 20) + "\n")
    with pytest.raises(ParamsError, match="is not a parameter file"):
        load_params(big)


def test_cli_refuses_string_numbers_before_any_work(tmp_path, repo_root):
    text = (repo_root / "params.yaml").read_text().replace("  fps: 100", '  fps: "100"', 1)
    assert '"100"' in text
    bad = _yaml_file(tmp_path, text)
    proc = run_stage("ingest", str(bad), out=str(tmp_path / "ds"), metrics=str(tmp_path / "m.json"))
    assert proc.returncode == 2, proc.stderr
    assert "ingest.fps" in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "ds").exists() and not (tmp_path / "m.json").exists()
