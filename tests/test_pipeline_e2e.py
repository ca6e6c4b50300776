"""End to end: `dvc repro` on small parameters in a fresh git + DVC repository, then a no-op second run,
then `dvc exp run -S` changing one parameter."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from pipeline.params import load_raw
from tests.conftest import SHARED

pytestmark = pytest.mark.slow

BIN = Path(sys.executable).parent


def _run(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    env = {
        **os.environ,
        "PATH": f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}",
        "DVC_NO_ANALYTICS": "1",
        "GIT_AUTHOR_NAME": "flexid-test",
        "GIT_AUTHOR_EMAIL": "test@flexid.invalid",
        "GIT_COMMITTER_NAME": "flexid-test",
        "GIT_COMMITTER_EMAIL": "test@flexid.invalid",
    }
    proc = subprocess.run(args, cwd=cwd, env=env, capture_output=True, text=True, check=False, timeout=600)
    assert proc.returncode == 0, f"{' '.join(args)} failed:\n{proc.stdout}\n{proc.stderr}"
    return proc


@pytest.fixture(scope="module")
def project(tmp_path_factory, repo_root) -> Path:
    root = tmp_path_factory.mktemp("project")
    # the `real` stage reads ../shared/data/real, as from a clone of the project beside the shared data
    if not (root.parent / "shared").exists():
        (root.parent / "shared").symlink_to(SHARED)
    shutil.copytree(repo_root / "pipeline", root / "pipeline", ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(repo_root / "dvc.yaml", root / "dvc.yaml")
    # the report stage reads the committed benchmark files, as a clone has them
    shutil.copytree(repo_root / "reports" / "bench", root / "reports" / "bench")
    # DVC tracks the values in params.yaml itself: the smoke overlay, merged over the defaults
    (root / "params.yaml").write_text(
        yaml.safe_dump(load_raw(repo_root / "params.smoke.yaml"), sort_keys=False)
    )
    _run(["git", "init", "-q", "-b", "main"], root)
    _run([str(BIN / "dvc"), "init", "-q"], root)
    _run([str(BIN / "dvc"), "config", "core.analytics", "false"], root)
    _run(["git", "add", "-A"], root)
    _run(["git", "commit", "-q", "-m", "flexid smoke project"], root)
    return root


def test_repro_runs_the_graph_then_has_nothing_to_do(project):
    first = _run([str(BIN / "dvc"), "repro"], project)
    stages = ("simulate", "ingest", "align", "fit", "teleop-sim", "fit-delay", "finetune", "export", "report")
    for stage in stages:
        assert f"Running stage '{stage}'" in first.stdout
    metrics = json.loads((project / "reports/metrics/simulate.json").read_text())
    assert set(metrics["episodes"]) == {"circle_00", "random_00"}
    assert (project / "datasets/raw/circle_00/rig.mcap").is_file()
    assert (project / "reports/plots/simulate_circle.png").is_file()
    assert (project / "dvc.lock").is_file()
    ingested = json.loads((project / "reports/metrics/ingest.json").read_text())
    assert ingested["episodes"] == 2 and (project / "datasets/flexarm/meta/flexid.json").is_file()
    aligned = json.loads((project / "reports/metrics/align.json").read_text())
    assert set(aligned["joints"]) == {"joint1", "joint2", "joint3"}
    assert (project / "datasets/flexarm-aligned/meta/info.json").is_file()
    fitted = json.loads((project / "reports/metrics/fit.json").read_text())
    assert set(fitted["models"]) == {"forward", "inverse"}
    assert (project / "models/forward/model.safetensors").is_file()
    delay = json.loads((project / "reports/metrics/delay_rnn.json").read_text())
    assert set(delay["mae_ms"]) == {"constant", "burst"}
    assert (project / "datasets/teleop/meta/info.json").is_file()
    exported = json.loads((project / "reports/metrics/export.json").read_text())
    assert set(exported["models"]) == {"forward", "inverse", "delay_rnn", "dqn"} and "closed_loop" in exported
    assert (project / "models/export/inverse/model.onnx").is_file()
    tuned = json.loads((project / "reports/metrics/finetune.json").read_text())
    assert set(tuned["per_regime"]) == {"constant", "burst"}
    assert (project / "models/dqn/model.safetensors").is_file()
    report = (project / "reports/report.md").read_text()
    assert (
        "## Delays: wave prior against measurement" in report and (project / "reports/report.html").is_file()
    )
    assert (project / "reports/cards/forward.md").is_file() and (project / "reports/cards/dqn.md").is_file()
    shown = _run([str(BIN / "dvc"), "metrics", "show", "--json"], project)
    assert "tip_lag_s" in shown.stdout

    second = _run([str(BIN / "dvc"), "repro"], project)
    assert "Running stage" not in second.stdout
    assert "up to date" in second.stdout.lower()


def test_exp_run_sets_a_parameter(project):
    _run(["git", "add", "-A"], project)
    _run(["git", "commit", "-q", "-m", "baseline results"], project)
    _run([str(BIN / "dvc"), "exp", "run", "-S", "simulate.joint_delay_s=[0.0,0.02,0.05]"], project)
    truth = json.loads((project / "datasets/raw/circle_00/ground_truth.json").read_text())
    assert truth["joint_delay_s"] == [0.0, 0.02, 0.05]
