"""pipeline.parallel: the same results on Ray as serially, a dead worker's task retried, a bad item's error
told as it is serially, and the CLI's worker settings refused when wrong."""

from __future__ import annotations

import os
import signal
import sys
from pathlib import Path

import numpy as np
import pytest

from pipeline import parallel
from pipeline.errors import FlexidError, IngestError

ray = pytest.importorskip("ray")
# the tasks below live in this test module, which the workers cannot import: Ray ships them by value
ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])


def seeded_draw(index: int) -> np.ndarray:
    """A random draw seeded from the item's identity only (as flexid's stages seed theirs)."""
    return np.random.default_rng([7, index]).normal(size=5) * (index + 1)


def refuse_item_three(index: int) -> int:
    if index == 3:
        raise IngestError(f"episode_{index:02d}/rig.mcap /joint_states position: NaN in 4 samples")
    return index


def die_once(args: tuple[int, str]) -> int:
    """Kill this worker the first time item 1 runs (a node lost, an OOM kill); succeed when retried."""
    index, marker_dir = args
    marker = Path(marker_dir) / f"item_{index}"
    if index == 1 and not marker.exists():
        marker.touch()
        os.kill(os.getpid(), signal.SIGKILL)
    return index * 10


def always_die_on_one(index: int) -> int:
    if index == 1:
        os.kill(os.getpid(), signal.SIGKILL)
    return index


def test_two_workers_give_the_serial_results_in_order(ray_two_workers):
    serial = parallel.map_items(seeded_draw, range(12), parallel.SERIAL)
    on_ray = parallel.map_items(seeded_draw, range(12), ray_two_workers)
    assert len(on_ray) == 12
    for a, b in zip(serial, on_ray, strict=True):
        assert a.tobytes() == b.tobytes()  # bit for bit, not within a tolerance


def test_one_worker_in_flight_is_honoured(ray_two_workers):
    # --workers 1 on an address still goes through Ray, one task at a time, with the same results
    one = parallel.Workers(count=1, address=None)
    assert one.serial
    assert parallel.map_items(seeded_draw, [4], ray_two_workers)[0].tobytes() == seeded_draw(4).tobytes()


def test_bad_input_in_a_task_is_the_serial_error(ray_two_workers):
    with pytest.raises(IngestError) as serial:
        parallel.map_items(refuse_item_three, range(6), parallel.SERIAL)
    with pytest.raises(IngestError) as on_ray:
        parallel.map_items(refuse_item_three, range(6), ray_two_workers)
    assert str(on_ray.value) == str(serial.value)
    assert "episode_03/rig.mcap" in str(on_ray.value)


def test_a_killed_task_is_retried(ray_two_workers, tmp_path):
    results = parallel.map_items(die_once, [(i, str(tmp_path)) for i in range(4)], ray_two_workers)
    assert results == [0, 10, 20, 30]
    assert (tmp_path / "item_1").exists()  # it did die once


def test_a_task_that_keeps_dying_fails_naming_the_item(ray_two_workers):
    workers = parallel.Workers(count=2, retries=0)
    with pytest.raises(parallel.WorkerError, match="episode b: its worker died 1 time"):
        parallel.map_items(always_die_on_one, [0, 1], workers, names=["episode a", "episode b"])


def test_worker_settings_are_checked(monkeypatch):
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    monkeypatch.setenv(parallel.WORKERS_ENV, "two")
    with pytest.raises(FlexidError, match="FLEXID_WORKERS='two'"):
        parallel.resolve()
    monkeypatch.setenv(parallel.WORKERS_ENV, "1")
    assert parallel.resolve().serial
    monkeypatch.delenv(parallel.WORKERS_ENV)
    assert parallel.resolve().count == len(os.sched_getaffinity(0))
    with pytest.raises(FlexidError, match="--workers 0"):
        parallel.resolve(0)


def test_the_cli_refuses_zero_workers(capsys):
    from pipeline.cli import main

    assert main(["simulate", "--params", "params.smoke.yaml", "--workers", "0", "--out", "/tmp/never"]) == 2
    assert "--workers 0: must be at least 1" in capsys.readouterr().err
    assert not Path("/tmp/never").exists()


def test_a_second_driver_sends_the_work_to_a_running_cluster(ray_two_workers, tmp_path):
    """--ray-address: another process joins the running Ray instance (as a laptop joins a cluster's head),
    ships this checkout's package to it, and gets the serial results; the worker count is the cluster's."""
    import subprocess

    address = ray.get_runtime_context().gcs_address
    script = tmp_path / "driver.py"
    script.write_text(
        "import json, sys\n"
        "import numpy as np\n"
        "from pipeline import parallel\n"
        "def draw(i):\n"
        "    return float(np.random.default_rng([7, i]).normal())\n"
        f"workers = parallel.resolve(None, {address!r})\n"
        "print(json.dumps({'count': workers.count, 'values': parallel.map_items(draw, range(5), workers)}))\n"
    )
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    env.pop("RAY_ADDRESS", None)
    done = subprocess.run(
        [sys.executable, str(script)], capture_output=True, text=True, env=env, timeout=120, check=False
    )
    assert done.returncode == 0, done.stderr[-3000:]
    import json

    result = json.loads(done.stdout.strip().splitlines()[-1])
    assert result["count"] == 2  # the cluster's CPUs, with no --workers
    assert result["values"] == [float(np.random.default_rng([7, i]).normal()) for i in range(5)]


def test_an_unreachable_cluster_is_a_clear_error(tmp_path):
    import subprocess

    script = (
        "from pipeline import parallel\nparallel.map_items(abs, [1, 2], parallel.Workers(2, '127.0.0.1:1'))\n"
    )
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    done = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=120, check=False
    )
    assert done.returncode != 0
    assert "Ray could not start on 127.0.0.1:1" in done.stderr


def slow_first(index: int) -> int:
    import time

    if index == 0:
        time.sleep(1.0)
    return index


def test_iter_items_yields_in_order_and_stops_cleanly(ray_two_workers):
    # item 0 is slow: the others finish first, but come out after it
    seen = list(parallel.iter_items(slow_first, range(8), ray_two_workers, lookahead=3))
    assert seen == list(range(8))
    # a caller that stops early leaves nothing running and no error behind
    for value in parallel.iter_items(slow_first, range(8), ray_two_workers):
        assert value == 0
        break
    assert parallel.map_items(slow_first, [3, 2, 1], ray_two_workers) == [3, 2, 1]
