"""Stream mapping a new user needs: plain electrical units, scale/offset, per-episode files, and no false
"frame(s) invalid" warning on a clean recording."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.errors import IngestError, ParamsError
from pipeline.lerobot_io import reader
from pipeline.sources import resample, units
from pipeline.sources.stream import Stream
from pipeline.stages import ingest
from tests.ingest_helpers import ingest_params


def _csv(path, rate_hz: float, duration_s: float, columns: dict) -> np.ndarray:
    """A CSV log with a time column `t` (printed to the µs, as loggers do) and the given value columns."""
    t = np.arange(round(duration_s * rate_hz) + 1) / rate_hz
    lines = ["t," + ",".join(columns)]
    values = {name: f(t) for name, f in columns.items()}
    for k, tk in enumerate(t):
        lines.append(f"{tk:.6f}," + ",".join(f"{values[n][k]:.9g}" for n in columns))
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    return t


def _run(default_raw, tmp_path, streams, **section):
    params = ingest_params(default_raw, streams, episodes_dir=str(tmp_path / "raw"), **section)
    metrics = ingest.run(params, tmp_path / "ds", tmp_path / "ingest.json")
    return metrics, reader.open_dataset(tmp_path / "ds")


def _stream(feature, columns, **more):
    return {"feature": feature, "file": "log.csv", "format": "csv", "columns": columns, "time": "t", **more}


def test_volts_amps_scale_and_offset(default_raw, tmp_path):
    slow = 2 * np.pi * 0.5
    _csv(
        tmp_path / "raw" / "run_a" / "log.csv",
        100.0,
        2.0,
        {
            "cmd": lambda t: np.sin(slow * t),
            "motor_mv": lambda t: 24000 * np.sin(slow * t),  # a motor voltage, in mV
            "shunt_v": lambda t: 0.5 + 0.1 * np.cos(slow * t),  # a current sensor: 10 A/V, zero at 0.5 V
            "bridge_mv": lambda t: 1.05 * np.sin(slow * t),  # a quarter bridge, mV
        },
    )
    streams = [
        _stream("action", ["cmd"], unit="rad"),
        _stream("observation.voltage", ["motor_mv"], unit="mV"),
        _stream("observation.current", ["shunt_v"], unit="A", scale=10.0, offset=-5.0),
        _stream(
            "observation.strain", ["bridge_mv"], unit="mV", bridge={"gauge_factor": 2.1, "excitation_v": 2.0}
        ),
    ]
    metrics, dataset = _run(default_raw, tmp_path, streams, fps=100)
    cols = reader.columns(
        dataset, ["action", "observation.voltage", "observation.current", "observation.strain"]
    )
    cols = {k: np.asarray(v).reshape(len(v), -1) for k, v in cols.items()}
    cmd = cols["action"][:, 0]
    np.testing.assert_allclose(cols["observation.voltage"][:, 0], 24.0 * cmd, atol=1e-4)  # volts, not mV
    # 10 A/V · (0.5 + 0.1 cos) − 5 A = cos, in amperes
    frame_t = np.arange(len(cmd)) / 100
    np.testing.assert_allclose(cols["observation.current"][:, 0], np.cos(slow * frame_t), atol=1e-5)
    strain = units.bridge_to_strain(1.05e-3 * cmd, 2.1, 2.0)
    np.testing.assert_allclose(cols["observation.strain"][:, 0], strain, rtol=1e-5, atol=1e-9)
    streams_out = metrics["per_episode"]["run_a"]["streams"]
    assert streams_out["observation.voltage"]["unit"] == "V"
    assert streams_out["observation.current"]["unit"] == "A"
    assert streams_out["observation.strain"]["unit"] == "strain"


def test_bridge_needs_volts_and_volts_need_no_bridge(default_raw):
    base = {"feature": "action", "file": "log.csv", "format": "csv", "columns": ["v"], "time": "t"}
    ingest_params(default_raw, [{**base, "unit": "V"}])  # a motor voltage is plain volts
    with pytest.raises(
        ParamsError, match=r"a bridge converts volts to strain: declare unit V or mV, not 'rad'"
    ):
        ingest_params(
            default_raw, [{**base, "unit": "rad", "bridge": {"gauge_factor": 2, "excitation_v": 5}}]
        )


def _two_runs(tmp_path, names: dict[str, str]) -> None:
    for episode, file in names.items():
        _csv(tmp_path / "raw" / episode / file, 50.0, 1.0, {"a": lambda t: t, "b": lambda t: 2 * t})


@pytest.mark.parametrize(
    "mapping",
    [
        {"file": "{episode}.csv"},
        {"file": "*.csv"},
        {"files": {"run_1": "run_1.csv", "run_2": "run_2.csv"}},
        {"file": "run_1.csv", "files": {"run_2": "run_2.csv"}},
    ],
)
def test_per_episode_files(default_raw, tmp_path, mapping):
    _two_runs(tmp_path, {"run_1": "run_1.csv", "run_2": "run_2.csv"})
    streams = [
        {"feature": "action", "format": "csv", "columns": ["a"], "time": "t", **mapping},
        {"feature": "observation.state", "format": "csv", "columns": ["b"], "time": "t", **mapping},
    ]
    metrics, dataset = _run(default_raw, tmp_path, streams, fps=50)
    assert list(metrics["per_episode"]) == ["run_1", "run_2"] and dataset.num_episodes == 2
    for episode in ("run_1", "run_2"):
        source = metrics["per_episode"][episode]["streams"]["action"]["source"]
        assert source.endswith(f"{episode}/{episode}.csv")


def test_per_episode_file_errors(default_raw, tmp_path):
    _two_runs(tmp_path, {"run_1": "a.csv", "run_2": "b.csv"})
    (tmp_path / "raw" / "run_2" / "c.csv").write_text((tmp_path / "raw" / "run_2" / "b.csv").read_text())
    glob = [
        {"feature": "action", "file": "*.csv", "format": "csv", "columns": ["a"], "time": "t"},
        {"feature": "observation.state", "file": "*.csv", "format": "csv", "columns": ["b"], "time": "t"},
    ]
    with pytest.raises(
        IngestError,
        match=r"run_2: action: the pattern '\*.csv' must match exactly one file, it matches \['b.csv', 'c.csv'\]",
    ):
        _run(default_raw, tmp_path, glob, fps=50)
    listed = [{**s, "file": None, "files": {"run_1": "a.csv"}} for s in glob]
    with pytest.raises(
        IngestError, match=r"run_2: action: episode 'run_2' is not in `files` \(\['run_1'\]\)"
    ):
        _run(default_raw, tmp_path, [{k: v for k, v in s.items() if v is not None} for s in listed], fps=50)
    with pytest.raises(ParamsError, match=r"format csv needs file \(or files\)"):
        ingest_params(default_raw, [{k: v for k, v in glob[0].items() if k != "file"}])


def test_clean_1khz_recording_has_no_invalid_frame(default_raw, tmp_path):
    """The last sample of a clean 1 kHz log falls on a frame; it used to be dropped by the anti-alias
    filter's grid (10 s · 1/median(dt) = 9999.999…, floored), and every episode warned "1 frame(s) invalid"."""
    for episode in ("axis_1", "axis_2"):
        _csv(
            tmp_path / "raw" / episode / "log.csv",
            1000.0,
            3.0,
            {"x_ref": lambda t: np.sin(2 * np.pi * 2 * t), "x": lambda t: np.sin(2 * np.pi * 2 * (t - 0.01))},
        )
    streams = [_stream("action", ["x_ref"], unit="m"), _stream("observation.state", ["x"], unit="m")]
    metrics, dataset = _run(default_raw, tmp_path, streams, fps=100)
    assert metrics["warnings"] == []
    for episode in metrics["per_episode"].values():
        assert episode["frames"] == 301  # 0.00, 0.01, ..., 3.00 s: the last frame is on the last sample
        for entry in episode["streams"].values():
            assert entry["invalid_frames"] == 0 and entry["gaps"] == []
            assert entry["method"].startswith("Butterworth")
    assert "observation.state_valid" not in dataset.features


def test_a_true_gap_still_warns_and_names_it(default_raw, tmp_path):
    t = _csv(tmp_path / "raw" / "run" / "log.csv", 1000.0, 3.0, {"a": np.sin, "b": np.cos})
    lines = (tmp_path / "raw" / "run" / "log.csv").read_text().splitlines()
    keep = [lines[0]] + [line for line, tk in zip(lines[1:], t, strict=True) if not 1.5 <= tk < 1.7]
    (tmp_path / "raw" / "run" / "log.csv").write_text("\n".join(keep) + "\n")
    streams = [_stream("action", ["a"]), _stream("observation.state", ["b"])]
    metrics, _ = _run(default_raw, tmp_path, streams, fps=100)
    gap_warnings = [w for w in metrics["warnings"] if "frame(s) invalid" in w]
    assert len(gap_warnings) == 2  # both streams lost 1.5–1.7 s
    assert all("1 gap(s) over 0.05 s" in w and "the first 1.499–1.700 s" in w for w in gap_warnings)


def test_resample_keeps_the_last_frame_of_an_exact_span():
    t = np.arange(10001) / 1000.0
    stream = Stream("action", "x", "a", t, np.sin(t)[:, None], ["a"], "1")
    grid = resample.frame_grid([stream], 100, 0.0)
    out = resample.resample(stream, grid, 100, 0.05)
    assert grid[-1] == pytest.approx(10.0) and out.valid.all()
    np.testing.assert_allclose(out.values[-1, 0], np.sin(10.0), atol=1e-3)
