"""`flexid publish`: a dry run shows the files and the card offline; a push without network fails clearly.

The no-network case points the Hub client at a closed port on this machine (HF_ENDPOINT), so the test
sends nothing off the machine.
"""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from pipeline.stages import ingest
from tests.ingest_helpers import TIAGO_EPISODE, TIAGO_WRIST, ingest_params, tiago_stream

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory, default_raw):
    root = tmp_path_factory.mktemp("publish")
    streams = [tiago_stream("observation.force", TIAGO_WRIST, "wrench.force", unit="N")]
    params = ingest_params(
        default_raw,
        streams,
        fps=50,
        reference="observation.force",
        repo_id="flexid/tiago-wrist",
        **TIAGO_EPISODE,
    )
    ingest.run(params, root / "ds", root / "m.json")
    return root / "ds"


def _publish(args, env_updates):
    env = {**os.environ, **env_updates}
    return subprocess.run(
        [sys.executable, "-m", "pipeline.cli", "publish", *args],
        capture_output=True,
        text=True,
        env=env,
        check=False,
        timeout=300,
    )


def test_dry_run_lists_files_and_card(small_dataset):
    proc = _publish(
        [str(small_dataset), "--repo-id", "someone/tiago-wrist", "--dry-run"], {"HF_HUB_OFFLINE": "1"}
    )
    assert proc.returncode == 0, proc.stderr
    assert "would create dataset repo someone/tiago-wrist (public)" in proc.stdout
    assert "meta/info.json" in proc.stdout and "meta/flexid.json" in proc.stdout
    assert "data/chunk-000/file-000.parquet" in proc.stdout
    assert "LeRobot" in proc.stdout and "robotics" in proc.stdout  # the dataset card's tags


def test_push_refuses_while_offline_mode_is_set(small_dataset):
    proc = _publish([str(small_dataset), "--repo-id", "someone/tiago-wrist"], {"HF_HUB_OFFLINE": "1"})
    assert proc.returncode == 2
    assert "publish needs the network, but HF_HUB_OFFLINE is set" in proc.stderr


def test_push_without_network_fails_with_one_clear_message(small_dataset):
    env = {"HF_HUB_OFFLINE": "0", "HF_ENDPOINT": "http://127.0.0.1:9", "HF_TOKEN": "hf_dummy_token_for_tests"}
    proc = _publish([str(small_dataset), "--repo-id", "someone/tiago-wrist"], env)
    assert proc.returncode == 2
    assert "cannot publish" in proc.stderr and "someone/tiago-wrist" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_publish_refuses_a_folder_that_is_not_a_dataset(tmp_path):
    proc = _publish([str(tmp_path), "--repo-id", "someone/x", "--dry-run"], {"HF_HUB_OFFLINE": "1"})
    assert proc.returncode == 2 and "not a LeRobot dataset" in proc.stderr
