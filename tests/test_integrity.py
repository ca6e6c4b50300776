"""A real stage process killed at every point of its swap and at random times, and outputs edited after flexid
wrote them (issue 25: interrupts, tampering, outputs, locks).

The stage is `flexid ingest` of a 50-row CSV (about 7 s here, most of it imports): a real process with lerobot's
writer, the spill folder and the CLI's lock. `FLEXID_PAUSE_AT` stops it (SIGSTOP) at a named point of the swap;
the test looks at what a reader sees there (the readers call `fsutil.settled` and `manifest.verify`), then kills
it, and asserts what a reader sees after, and that the next start leaves nothing behind.
"""

from __future__ import annotations

import json
import os
import random
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from pipeline import fsutil, manifest
from pipeline.errors import FlexidError
from pipeline.fsutil import MARKER, OutputError
from tests.cli_helpers import FLEXID, run_stage
from tests.conftest import REPO

ENV = {**os.environ, "PYTHONPATH": str(REPO)}


def _write_episode(root: Path, scale: float) -> None:
    episode = root / "episodes" / "run"
    episode.mkdir(parents=True, exist_ok=True)
    rows = "\n".join(f"{k / 100:.2f},{scale * 0.001 * k:.4f}" for k in range(50))
    (episode / "log.csv").write_text("t,q\n" + rows + "\n")


@pytest.fixture(scope="module")
def params(tmp_path_factory) -> Path:
    import yaml

    from pipeline.params import load_raw

    root = tmp_path_factory.mktemp("integrity")
    smoke = load_raw(REPO / "params.smoke.yaml")
    head = yaml.safe_dump({k: smoke[k] for k in ("seed", "rig", "simulate")}, sort_keys=False)
    path = root / "params.yaml"
    path.write_text(
        head + "\ningest:\n  episodes_dir: episodes\n  streams:\n"
        "    - {feature: action, file: log.csv, format: csv, time: t, columns: [q], unit: rad}\n"
    )
    return path


@pytest.fixture(scope="module")
def dataset(params, tmp_path_factory) -> Path:
    """One dataset written by a real `flexid ingest` (action 0.001 at frame 1); each test copies it."""
    work = tmp_path_factory.mktemp("dataset")
    shutil.copy(params, work / "params.yaml")
    _write_episode(work, 1.0)
    proc = _ingest(work, "ds")
    assert proc.returncode == 0, proc.stderr
    return work / "ds"


def _command(work: Path, out: str, *extra: str) -> list[str]:
    return [*FLEXID, "ingest", "--params", "params.yaml", "--out", out, "--metrics", "m/ingest.json", *extra]


def _ingest(work: Path, out: str, *extra: str, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        _command(work, out, *extra), cwd=work, env=env or ENV, capture_output=True, text=True, timeout=120
    )


def _first_action(ds: Path) -> float:
    """What a reader sees: the dataset verified (and a committed swap finished) and its second action value."""
    from pipeline.lerobot_io import reader

    return float(reader.columns(reader.open_dataset(ds), ["action"])["action"].ravel()[1])


def _leftovers(work: Path) -> list[str]:
    return sorted(p.name for p in work.iterdir() if p.name.startswith(".ds."))


def _wait_stopped(proc: subprocess.Popen, timeout_s: float = 90.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
        if Path(f"/proc/{proc.pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "T":
            return
        time.sleep(0.05)
    raise AssertionError("the stage never reached its pause point")


@pytest.fixture
def work(params, dataset, tmp_path) -> Path:
    """A folder with the previous dataset (action 0.001 at frame 1) and new sources (0.002) for the next run."""
    shutil.copy(params, tmp_path / "params.yaml")
    shutil.copytree(dataset, tmp_path / "ds")
    _write_episode(tmp_path, 2.0)
    return tmp_path


OLD, NEW = 0.001, 0.002


@pytest.mark.parametrize(
    ("point", "after_kill"),
    [
        ("outputs:complete", OLD),
        ("swap:committed", NEW),
        ("swap:moved-0", NEW),
        ("swap:journal-removed", NEW),
    ],
)
def test_ingest_killed_at_each_point_of_its_swap(work, point, after_kill):
    proc = subprocess.Popen(
        _command(work, "ds"),
        cwd=work,
        env={**ENV, fsutil.PAUSE_ENV: point},
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        _wait_stopped(proc)
        # while the writer is stopped there: a reader sees the old dataset or the new one, complete and
        # verified, or (a swap committed but not finished, its writer alive) waits for it, never a mix
        if point in ("swap:committed", "swap:moved-0"):
            with pytest.raises(OutputError, match="is being replaced by another flexid run"):
                fsutil.settled(work / "ds", wait_s=0.3)
        else:
            assert _first_action(work / "ds") == pytest.approx(OLD if point == "outputs:complete" else NEW)
        if point == "swap:moved-0":  # a second run on the same output is refused before any work
            second = _ingest(work, "ds")
            assert second.returncode == 2 and "another flexid run" in second.stderr
            assert "writing 1 episodes" not in second.stderr and "Traceback" not in second.stderr
    finally:
        proc.kill()
        proc.wait()
    assert _leftovers(work)  # SIGKILL: nothing could clean up ...
    assert _first_action(work / "ds") == pytest.approx(after_kill)  # ... and a reader still sees one whole
    with fsutil.output_lock([work / "ds"]):  # what the next run does first, under the lock
        fsutil.recover(work / "ds")
    assert _leftovers(work) == []
    assert _first_action(work / "ds") == pytest.approx(after_kill)


def test_the_next_run_reclaims_a_killed_runs_spill_and_temporary_folders(work):
    proc = subprocess.Popen(
        _command(work, "ds"),
        cwd=work,
        env={**ENV, fsutil.PAUSE_ENV: "outputs:complete"},
        stderr=subprocess.PIPE,
    )
    _wait_stopped(proc)
    proc.kill()
    proc.wait()
    left = _leftovers(work)
    assert any(".spill-" in name for name in left) and any(".tmp-" in name for name in left), left
    done = _ingest(work, "ds")
    assert done.returncode == 0, done.stderr
    assert "left by an interrupted run" in done.stderr
    assert _leftovers(work) == [] and _first_action(work / "ds") == pytest.approx(NEW)


@pytest.mark.parametrize("signal_name", ["SIGINT", "SIGTERM"])
def test_an_interrupt_inside_lerobots_write_pass_leaves_nothing(work, signal_name):
    """Stopped inside the write pass (lerobot's dataset object alive, whose destructor writes meta files into
    the temporary folder after the error), interrupted, continued: exit 130, the previous dataset, nothing left;
    a legacy `.ingest-spill-*` of an earlier version is reclaimed too."""
    (work / ".ingest-spill-abc123").mkdir()
    proc = subprocess.Popen(
        _command(work, "ds"),
        cwd=work,
        env={**ENV, fsutil.PAUSE_ENV: "ingest:write"},
        stderr=subprocess.PIPE,
        text=True,
    )
    _wait_stopped(proc)
    proc.send_signal(getattr(signal, signal_name))
    proc.send_signal(signal.SIGCONT)
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130, stderr
    assert "temporary folders were removed" in stderr and "Traceback" not in stderr
    assert _leftovers(work) == [] and not (work / ".ingest-spill-abc123").exists()
    assert _first_action(work / "ds") == pytest.approx(OLD)


def test_a_second_fit_on_the_same_models_is_refused_before_reading(work):
    """fit's outputs (models/<name> for each fit.models) are locked by the CLI before the dataset is read."""
    with fsutil.output_lock([work / "models" / "forward"]):
        proc = run_stage(
            "fit",
            REPO / "params.yaml",
            cwd=work,
            env=ENV,
            timeout=60,
            aligned="missing",
            models="models",
            metrics="m/fit.json",
            plots="plots",
        )
    assert proc.returncode == 2, proc.stderr
    # refused for the lock (before the missing dataset is even looked at), naming the model folder
    assert "models/forward: another flexid run" in proc.stderr and "Traceback" not in proc.stderr


def test_ingest_interrupted_at_random_times(work):
    """SIGINT, SIGTERM and SIGKILL each at a random instant of a run (start-up included): the dataset is the
    old or the new one, whole and verified; SIGINT/SIGTERM leave nothing behind; after SIGKILL the next
    start's recovery leaves nothing."""
    rng = random.Random(25)
    for signal_name in ("SIGINT", "SIGTERM", "SIGKILL"):
        delay_s = rng.uniform(0.0, 8.0)
        proc = subprocess.Popen(_command(work, "ds"), cwd=work, env=ENV, stderr=subprocess.PIPE, text=True)
        time.sleep(delay_s)
        proc.send_signal(getattr(signal, signal_name))
        _, stderr = proc.communicate(timeout=60)
        assert proc.returncode in ((0, -9) if signal_name == "SIGKILL" else (0, 130)), (delay_s, stderr)
        assert "Traceback" not in stderr
        assert _first_action(work / "ds") in (pytest.approx(OLD), pytest.approx(NEW))
        if signal_name != "SIGKILL":
            assert _leftovers(work) == [], (delay_s, stderr)
        with fsutil.output_lock([work / "ds"]):
            fsutil.recover(work / "ds")
        assert _leftovers(work) == []
        manifest.verify(work / "ds", "dataset")


def _copy(dataset: Path, tmp_path: Path) -> Path:
    target = tmp_path / "ds"
    shutil.copytree(dataset, target)
    return target


def test_edited_dataset_files_are_refused_naming_them(dataset, tmp_path):
    from pipeline.lerobot_io import reader
    from pipeline.lerobot_io.dataset import load_dataset

    ds = _copy(dataset, tmp_path)
    reader.open_dataset(ds)  # as written: accepted
    info = ds / "meta" / "info.json"
    text = info.read_text()
    assert '"fps": 100' in text
    info.write_text(text.replace('"fps": 100', '"fps": 50'))  # align's delays would silently double
    with pytest.raises(manifest.IntegrityError, match=r"meta/info.json: edited"):
        reader.open_dataset(ds)
    info.write_text(text)
    reader.open_dataset(ds)  # restored: accepted again
    parquet = ds / "data" / "chunk-000" / "file-000.parquet"
    raw = bytearray(parquet.read_bytes())
    raw[len(raw) // 2] ^= 0x01  # one flipped bit, same size
    parquet.write_bytes(bytes(raw))
    with pytest.raises(
        manifest.IntegrityError, match=r"data/chunk-000/file-000.parquet: edited \(its sha256"
    ):
        load_dataset(ds, ["action"])
    parquet.unlink()
    (ds / "data" / "chunk-000" / "file-001.parquet").write_bytes(b"PAR1")
    with pytest.raises(manifest.IntegrityError) as refused:
        reader.provenance(ds)
    assert "file-000.parquet: removed" in str(refused.value)
    assert "file-001.parquet: added (not written by flexid)" in str(refused.value)


def test_removing_the_marker_or_planting_a_link_does_not_get_past_the_manifest(dataset, tmp_path):
    from pipeline.lerobot_io import reader

    ds = _copy(dataset, tmp_path)
    (ds / MARKER).unlink()  # the manifest still lists it: an edit after this must not read as someone else's
    info = ds / "meta" / "info.json"
    info.write_text(info.read_text() + "\n")
    with pytest.raises(manifest.IntegrityError, match=r"\.flexid-output: removed"):
        reader.open_dataset(ds)
    ds = _copy(dataset, tmp_path / "again")
    (ds / "meta" / "dangling").symlink_to(tmp_path / "nowhere")
    with pytest.raises(manifest.IntegrityError, match=r"meta/dangling: unreadable") as refused:
        reader.open_dataset(ds)
    assert "\n" not in str(refused.value)


def test_a_stage_refuses_a_tampered_dataset_in_one_line_before_writing(dataset, tmp_path):
    ds = _copy(dataset, tmp_path)
    (ds / "meta" / "info.json").write_text((ds / "meta" / "info.json").read_text().replace("100", "50", 1))
    proc = run_stage(
        "align",
        REPO / "params.yaml",
        cwd=tmp_path,
        env=ENV,
        timeout=120,
        dataset=ds,
        out=tmp_path / "aligned",
        metrics=tmp_path / "m" / "align.json",
        plots=tmp_path / "plots",
    )
    assert proc.returncode == 2, proc.stderr
    assert "meta/info.json: edited" in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "aligned").exists() and not (tmp_path / "m").exists()


def _model(folder: Path) -> None:
    import torch

    from pipeline.nn import export, models

    torch.manual_seed(0)
    net = models.ScaledNet(
        models.mlp(1, [3], 1),
        models.Scaler(torch.zeros(1), torch.ones(1)),
        models.Scaler(torch.zeros(1), torch.ones(1)),
    ).double()
    config = {"architecture": {"n_inputs": 1, "n_outputs": 1, "hidden": [3], "activation": "logsig"}}
    export.save(folder, net, config, {})


def test_a_flipped_bit_in_weights_and_a_corrupt_header_are_refused_in_one_line(tmp_path):
    from pipeline.nn import export

    folder = tmp_path / "forward"
    _model(folder)
    export.load(folder)  # as written: accepted
    weights = folder / "model.safetensors"
    raw = bytearray(weights.read_bytes())
    raw[-3] ^= 0x40  # an exponent bit of the last weight
    weights.write_bytes(bytes(raw))
    with pytest.raises(manifest.IntegrityError, match=r"model.safetensors: edited"):
        export.load(folder)
    # a folder without a manifest (written before manifests) with a damaged header: one line, not SafetensorError
    (folder / manifest.MANIFEST).unlink()
    weights.write_bytes(b"\xff" * 8 + b"{not json" + bytes(raw[17:]))
    with pytest.raises(FlexidError, match=r"model.safetensors: damaged or not a safetensors file") as refused:
        export.load(folder)
    assert "\n" not in str(refused.value)
    (folder / "config.json").unlink()
    with pytest.raises(FlexidError, match=r"not a flexid model folder \(config.json missing\)"):
        export.load(folder)


def _evaluate_argv(model: Path, dataset: Path, metrics: Path) -> list[str]:
    return [*FLEXID, "evaluate", "--model", str(model), "--dataset", str(dataset), "--metrics", str(metrics)]


def test_report_refuses_to_describe_a_tampered_model(tmp_path):
    from pipeline.stages import report

    models_dir, cards_dir = tmp_path / "models", tmp_path / "cards"

    def write_report() -> None:
        report.run(
            tmp_path / "metrics",
            models_dir,
            [],
            tmp_path / "bench",
            tmp_path / "dvc.lock",
            cards_dir,
            tmp_path / "report.md",
            tmp_path / "report.html",
        )

    _model(models_dir / "forward")
    export = models_dir / "export"
    export.mkdir()
    (export / "model.onnx").write_bytes(b"onnx")
    fsutil.write_manifest(export)
    (export / MARKER).write_text("export\n")  # not in the manifest: an added file
    with pytest.raises(manifest.IntegrityError, match=r"export.*\.flexid-output: added"):
        write_report()
    shutil.rmtree(export)
    config = models_dir / "forward" / "config.json"
    edited = json.loads(config.read_text())
    edited["architecture"]["hidden"] = [4]  # a card would state 4 units
    config.write_text(json.dumps(edited))
    with pytest.raises(manifest.IntegrityError, match=r"config.json: edited"):
        write_report()
    assert not cards_dir.exists() and not (tmp_path / "report.md").exists()


def test_evaluate_refuses_tampered_weights_naming_the_file(dataset, tmp_path):
    folder = tmp_path / "forward"
    _model(folder)
    weights = folder / "model.safetensors"
    raw = bytearray(weights.read_bytes())
    raw[-3] ^= 0x40
    weights.write_bytes(bytes(raw))
    proc = subprocess.run(
        _evaluate_argv(folder, dataset, tmp_path / "evaluate.json"),
        cwd=tmp_path,
        env=ENV,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2, proc.stderr
    assert "model.safetensors: edited" in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "evaluate.json").exists()


def test_a_second_run_on_the_same_metrics_file_is_refused_before_reading(dataset, tmp_path):
    """evaluate (like real) writes only a metrics file: that file is locked before any work too."""
    folder = tmp_path / "forward"
    _model(folder)
    metrics = tmp_path / "evaluate.json"
    argv = _evaluate_argv(folder, dataset, metrics)
    with fsutil.output_lock([metrics]):  # another run holds it
        started = time.monotonic()
        proc = subprocess.run(argv, cwd=tmp_path, env=ENV, capture_output=True, text=True, timeout=120)
        assert proc.returncode == 2, proc.stderr
        assert "another flexid run" in proc.stderr and "Traceback" not in proc.stderr, proc.stderr
        assert time.monotonic() - started < 60
    assert not metrics.exists()


def test_outputs_are_checked_before_any_work(dataset, work):
    before = {p: p.stat().st_mtime_ns for p in (work / "ds").rglob("*")}
    stage = [*FLEXID, "ingest", "--params", "params.yaml"]
    cases = [
        # align --out inside its own input dataset
        (
            [*FLEXID, "align", "--dataset", "ds", "--out", "ds/aligned"],
            "--out ds/aligned: is inside --dataset ds",
        ),
        # --metrics naming an existing folder: refused before the dataset is replaced
        ([*stage, "--out", "ds", "--metrics", "ds"], "--metrics ds: is inside --out ds"),
        ([*stage, "--out", "new", "--metrics", "ds"], "--metrics ds: is a folder"),
        ([*stage, "--out", "new", "--metrics", "/"], "--metrics /: is a folder"),
        # a path component longer than a filesystem takes, named by its option
        (_command(work, "d" * 250), "--out: " + "d" * 60),
        ([*stage, "--out", "ds", "--metrics", "m/" + "x" * 300 + ".json"], "--metrics: m/"),
        ([*FLEXID, "ingest", "--params", "p" * 300, "--out", "ds"], "--params: "),
    ]
    for argv, expected in cases:
        proc = subprocess.run(argv, cwd=work, env=ENV, capture_output=True, text=True, timeout=60)
        assert proc.returncode == 2, (argv[-4:], proc.stderr)
        assert expected in proc.stderr and "Traceback" not in proc.stderr, proc.stderr
        assert "\n" not in proc.stderr.strip(), proc.stderr
    assert {p: p.stat().st_mtime_ns for p in (work / "ds").rglob("*")} == before
    assert not (work / "ds" / "aligned").exists() and not (work / "new").exists()


def test_a_params_path_component_over_255_bytes_is_named_by_its_key(work):
    params = (
        (work / "params.yaml").read_text().replace("episodes_dir: episodes", f"episodes_dir: {'e' * 300}")
    )
    (work / "long.yaml").write_text(params)
    proc = run_stage("ingest", "long.yaml", cwd=work, env=ENV, timeout=60, out="ds2", metrics="m2/i.json")
    assert proc.returncode == 2, proc.stderr
    assert "ingest.episodes_dir: " in proc.stderr and "255" in proc.stderr and "Traceback" not in proc.stderr


def test_manifest_is_deterministic_and_excluded_from_the_dataset_hash(dataset, tmp_path):
    from pipeline.nn import export

    ds = _copy(dataset, tmp_path)
    written = (ds / manifest.MANIFEST).read_bytes()
    manifest.write(ds)
    assert (ds / manifest.MANIFEST).read_bytes() == written  # same files, same bytes (DVC's hash stays)
    recorded = json.loads(written)["files"]
    assert MARKER in recorded and "meta/info.json" in recorded and manifest.MANIFEST not in recorded
    hash_with = export.dataset_hash(ds)
    (ds / manifest.MANIFEST).unlink()
    assert export.dataset_hash(ds) == hash_with  # models trained before manifests keep matching


@pytest.mark.parametrize(
    ("section", "key"),
    [
        ({"ingest": {"episodes_dir": "raw", "episodes": ["a", "e" * 256]}}, "ingest.episodes[1]"),
        (
            {"ingest": {"episodes_dir": "raw", "streams": [{"file": "x/" + "f" * 300}]}},
            "ingest.streams[0].file",
        ),
        ({"fit": {"models": [{"name": "m" * 260}]}}, "fit.models[0].name"),
    ],
)
def test_params_with_a_path_component_over_255_bytes_name_the_key(section, key):
    from pipeline.errors import ParamsError
    from pipeline.params.load import parse_params

    with pytest.raises(
        ParamsError, match=rf"params: {re.escape(key)}: the path component .* is \d+ bytes long"
    ):
        parse_params(section)


def test_a_killed_driver_takes_its_ray_processes_with_it():
    """SIGKILL of a driver that started local Ray: raylet's agents (ray::DashboardAgent, RuntimeEnvAgent) used
    to stay orphaned every time; the reaper beside the driver (parallel._REAPER) kills them."""
    import psutil

    script = "import time\nfrom pipeline import parallel\nparallel.start_local(1)\nprint('up', flush=True)\ntime.sleep(120)\n"
    driver = subprocess.Popen([sys.executable, "-c", script], env=ENV, stdout=subprocess.PIPE, text=True)
    try:
        assert driver.stdout.readline().strip() == "up"
        time.sleep(2)  # raylet starts its agents after ray.init returns
        family = psutil.Process(driver.pid).children(recursive=True)
        assert any("DashboardAgent" in " ".join(p.cmdline()) for p in family), [p.cmdline() for p in family]
    finally:
        driver.kill()
        driver.wait()
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline and any(p.is_running() and p.status() != "zombie" for p in family):
        time.sleep(0.2)
    left = [" ".join(p.cmdline())[:60] for p in family if p.is_running() and p.status() != "zombie"]
    assert left == []


def test_a_signal_after_the_run_is_over_does_not_change_its_exit_status():
    """A SIGTERM that lands after a run's work is done (its cleanup over, the interpreter tearing down) can undo
    nothing: the process ends with its own status, without a traceback, not -15 or a KeyboardInterrupt."""
    teardown = "import atexit, time\natexit.register(lambda: time.sleep(1.5))\n"
    late = "from pipeline import fsutil\nfsutil.interrupt_on_sigterm()\n"
    for ignored, code in ((False, late), (True, late + "fsutil.ignore_late_signals()\n")):
        proc = subprocess.Popen(
            [sys.executable, "-c", code + teardown], env=ENV, stderr=subprocess.PIPE, text=True
        )
        time.sleep(1.0)
        proc.send_signal(signal.SIGTERM)
        _, stderr = proc.communicate(timeout=30)
        if ignored:
            assert proc.returncode == 0 and "Traceback" not in stderr, (proc.returncode, stderr)
        else:  # the state the CLI ended in before: the late signal interrupts the teardown
            assert "KeyboardInterrupt" in stderr or proc.returncode == -15, (proc.returncode, stderr)
