"""Offline means offline: with HF_HUB_OFFLINE unset and every internet socket blocked, no stage but publish
tries to reach the network (ingest of someone else's LeRobot dataset did: lerobot looked for the Hub)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import pytest

from tests.conftest import REPO
from tests.ingest_helpers import real

pytestmark = pytest.mark.slow

# Runs the flexid CLI in-process with internet sockets replaced by a recorder that refuses them; prints the
# attempts as JSON on the last line of stdout.
BLOCKED = textwrap.dedent(
    """
    import json, socket, sys
    attempts = []

    def refuse(what):
        def blocked(*args, **kwargs):
            attempts.append(f"{what} {args[1:2] or args[:1]}")
            raise OSError(101, "network blocked by the test")
        return blocked

    real_connect = socket.socket.connect

    def connect(self, address):
        if self.family in (socket.AF_INET, socket.AF_INET6):
            return refuse("connect")(self, address)
        return real_connect(self, address)

    socket.socket.connect = connect
    socket.socket.connect_ex = connect
    socket.create_connection = refuse("create_connection")
    socket.getaddrinfo = refuse("getaddrinfo")
    from pipeline.cli import main
    try:
        code = main(sys.argv[1:])
    except SystemExit as exit:
        code = exit.code
    print(json.dumps({"code": code, "attempts": attempts}))
    """
)


def _blocked(tmp_path, *argv: str) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("HF_HUB_OFFLINE", "HF_DATASETS_OFFLINE"))}
    env["PYTHONPATH"] = str(REPO)
    proc = subprocess.run(
        [sys.executable, "-c", BLOCKED, *argv],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert proc.stdout.strip(), proc.stderr
    return {**json.loads(proc.stdout.strip().splitlines()[-1]), "stderr": proc.stderr}


def test_no_stage_but_publish_reaches_the_network(tmp_path, default_raw):
    import yaml

    root = real("lerobot_v30_so101")  # its videos are absent: lerobot then looks for them on the Hub
    streams = [
        {"feature": "action", "file": str(root), "format": "lerobot", "field": "action", "unit": "deg"},
        {
            "feature": "observation.state",
            "file": str(root),
            "format": "lerobot",
            "field": "observation.state",
            "unit": "deg",
        },
    ]
    raw = {"seed": 0, "rig": default_raw["rig"], "ingest": {"fps": 30, "streams": streams}}  # a real rig
    params = tmp_path / "params.yaml"
    params.write_text(yaml.safe_dump(raw, allow_unicode=True))

    ingest = _blocked(tmp_path, "ingest", "--params", str(params), "--out", "ds", "--metrics", "ingest.json")
    assert ingest["code"] == 0, ingest["stderr"]
    assert ingest["attempts"] == [], ingest["attempts"]
    provenance = json.loads((tmp_path / "ds" / "meta" / "flexid.json").read_text())
    # lerobot's refusal is now huggingface_hub's own offline refusal, not a request's error with its id
    assert "OfflineModeIsEnabled" in provenance["notes"][0] and "Request ID" not in json.dumps(provenance)

    inspect = _blocked(tmp_path, "ingest", "--inspect", str(root))
    assert inspect["code"] == 0 and inspect["attempts"] == []

    dry = _blocked(tmp_path, "publish", str(tmp_path / "ds"), "--repo-id", "someone/so101", "--dry-run")
    assert dry["code"] == 0, dry["stderr"]
    assert dry["attempts"] == []

    # the control: publish itself does reach for the network, and the blocker sees it
    push = _blocked(tmp_path, "publish", str(tmp_path / "ds"), "--repo-id", "someone/so101")
    assert push["code"] == 2 and push["attempts"], push
    assert "cannot publish" in push["stderr"] and "Traceback" not in push["stderr"]
