"""Outputs survive interrupts and concurrent runs, and an output path that is not ours is never replaced.

The interrupts are delivered by the writing process itself at a chosen point (inside the body of the write,
or at one of the swap's named points, `fsutil.pause_point`), so every case is deterministic: no timing.
tests/test_integrity.py kills a real `flexid ingest` the same way and at random times.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from pipeline import fsutil
from pipeline.fsutil import MARKER, OutputError, atomic_dir, atomic_dirs, output_lock
from tests.cli_helpers import run_stage
from tests.conftest import REPO

SCRIPT = textwrap.dedent(
    """
    import os, signal, sys, time
    from pathlib import Path
    from pipeline import fsutil

    fsutil.interrupt_on_sigterm()  # as the CLI does
    import threading
    finals = [Path(p) for p in sys.argv[3:]]
    sig, when = getattr(signal, sys.argv[1]), sys.argv[2].removesuffix("+threads")
    if sys.argv[2].endswith("+threads"):  # other threads, which the kernel may hand a signal to
        for _ in range(3):
            threading.Thread(target=time.sleep, args=(30,), daemon=True).start()

    def pause_point(name):  # the swap's named points (fsutil.pause_point): the signal arrives exactly there
        if name == when:
            os.kill(os.getpid(), sig)

    fsutil.pause_point = pause_point
    try:
        with fsutil.atomic_dirs(finals, stage="test") as tmps:
            for tmp in tmps:
                (tmp / "data.txt").write_text("new\\n")
            if when == "write":
                os.kill(os.getpid(), sig)
                time.sleep(30)  # never reached for SIGINT/SIGTERM: the handler raises at once
            for tmp in tmps:
                (tmp / "complete.txt").write_text("yes\\n")
    except KeyboardInterrupt:
        sys.exit(130)
    """
)


def _previous(final: Path) -> None:
    with atomic_dir(final, stage="test") as tmp:
        (tmp / "data.txt").write_text("old\n")


def _state(final: Path) -> str:
    if not final.is_dir():
        return "missing"
    data = (final / "data.txt").read_text().strip()
    complete = (final / "complete.txt").is_file()
    assert (final / MARKER).is_file()
    if data == "new":
        assert complete, "a new output must be complete"
    return data


def _leftovers(parent: Path) -> list[str]:
    return sorted(p.name for p in parent.iterdir() if ".tmp-" in p.name or ".old-" in p.name)


def _run(tmp_path: Path, signal_name: str, when: str, finals: list[Path]) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", SCRIPT, signal_name, when, *map(str, finals)],
        cwd=tmp_path,
        env={**os.environ, "PYTHONPATH": str(REPO)},
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )


def _next_run_fails(finals: list[Path]) -> None:
    """What the next run does first (recover, clean up), then a failure inside its body."""
    with pytest.raises(RuntimeError, match="boom"), atomic_dirs(finals, stage="test"):
        raise RuntimeError("boom")


@pytest.mark.parametrize("signal_name", ["SIGINT", "SIGTERM", "SIGKILL"])
def test_interrupt_during_the_write_keeps_the_previous_output(tmp_path, signal_name):
    final = tmp_path / "out"
    _previous(final)
    code = _run(tmp_path, signal_name, "write", [final]).returncode
    assert code == (-9 if signal_name == "SIGKILL" else 130)
    assert _state(final) == "old"
    if signal_name == "SIGKILL":  # nothing can clean up after SIGKILL: the next run does
        assert _leftovers(tmp_path)
        _next_run_fails([final])
    assert _leftovers(tmp_path) == []
    assert _state(final) == "old"


@pytest.mark.parametrize("point", ["swap:committed", "swap:moved-0", "swap:journal-removed"])
@pytest.mark.parametrize("signal_name", ["SIGINT", "SIGTERM", "SIGKILL"])
def test_interrupt_during_the_swap(tmp_path, signal_name, point):
    final = tmp_path / "out"
    _previous(final)
    code = _run(tmp_path, signal_name, point, [final]).returncode
    if signal_name == "SIGKILL":
        assert code == -9
        # the output is never missing: the exchange is one system call; once the journal is written the swap
        # is committed, and a reader (fsutil.settled, which the readers call) finishes it before reading
        assert _state(final) == ("old" if point == "swap:committed" else "new")
        assert _leftovers(tmp_path)
        fsutil.settled(final)
        assert _state(final) == "new"
        _next_run_fails([final])
    else:  # held back until the swap was done, then delivered
        assert code == 130
    assert _state(final) == "new"
    assert _leftovers(tmp_path) == []
    assert not list(tmp_path.glob(".*.commit"))


@pytest.mark.parametrize("signal_name", ["SIGINT", "SIGKILL"])
def test_two_outputs_are_replaced_together(tmp_path, signal_name):
    finals = [tmp_path / "models" / "forward", tmp_path / "models" / "inverse"]
    for final in finals:
        _previous(final)
    code = _run(tmp_path, signal_name, "swap:moved-0", finals).returncode
    if signal_name == "SIGKILL":
        assert code == -9
        assert [_state(f) for f in finals] == ["new", "old"]  # cut between the two models, on disk
        fsutil.settled(finals[1])  # a reader of the old one finds the journal and finishes the swap first
        assert [_state(f) for f in finals] == ["new", "new"]
        assert _leftovers(tmp_path / "models") == []
    else:
        assert code == 130
    assert [_state(f) for f in finals] == ["new", "new"]
    assert _leftovers(tmp_path / "models") == []
    # and a failure in Python while writing the second model keeps the first one as it was
    with pytest.raises(RuntimeError), atomic_dirs(finals, stage="test") as tmps:
        (tmps[0] / "data.txt").write_text("newer\n")
        raise RuntimeError("the inverse model failed")
    assert {_state(f) for f in finals} == {"new"}


@pytest.mark.parametrize("signal_name", ["SIGINT", "SIGTERM"])
def test_signals_are_held_on_every_thread_during_the_swap(tmp_path, signal_name):
    """With other threads alive the kernel hands the signal to one that does not block it, and Python runs
    the handler in the main thread mid-swap; the swap defers the handler itself, so both models are new."""
    finals = [tmp_path / "models" / "forward", tmp_path / "models" / "inverse"]
    for final in finals:
        _previous(final)
    proc = _run(tmp_path, signal_name, "swap:moved-0+threads", finals)
    assert proc.returncode == 130, proc.stderr
    assert [_state(f) for f in finals] == ["new", "new"]
    assert _leftovers(tmp_path / "models") == [] and not list((tmp_path / "models").glob(".*.commit"))


def test_the_output_is_never_missing_during_a_swap(tmp_path, monkeypatch):
    """A reader looking at any instant of the swap (after every rename and at every named point) finds the
    output: the previous folder and the new one are exchanged in one system call, not renamed one by one."""
    final = tmp_path / "out"
    _previous(final)
    seen: list[bool] = []
    real_rename = os.rename

    def rename(source, target):
        real_rename(source, target)
        seen.append(final.is_dir())

    monkeypatch.setattr(os, "rename", rename)
    monkeypatch.setattr(fsutil, "pause_point", lambda name: seen.append(final.is_dir()))
    with atomic_dir(final, stage="test") as tmp:
        (tmp / "data.txt").write_text("new\n")
        (tmp / "complete.txt").write_text("yes\n")
    assert len(seen) >= 3 and all(seen), seen
    assert _state(final) == "new"


def test_a_second_concurrent_run_fails_clearly(tmp_path):
    final = tmp_path / "out"
    _previous(final)
    with output_lock([final]):  # another run holds the output
        code = _run(tmp_path, "SIGINT", "never", [final])
        assert code.returncode == 1
        assert "another flexid run (pid " in code.stderr and "is writing this output" in code.stderr
        assert str(final) in code.stderr
        assert _state(final) == "old"
    _run(tmp_path, "SIGINT", "never", [final])  # the lock is gone with its holder
    assert _state(final) == "new"
    assert not list(tmp_path.glob(".*.lock"))  # and its file with it


def _cli_ingest(cwd: Path, out: str, params: Path) -> subprocess.CompletedProcess:
    return run_stage(
        "ingest",
        params,
        out=out,
        metrics=cwd / "m" / "ingest.json",
        cwd=cwd,
        env={**os.environ, "PYTHONPATH": str(REPO)},
        timeout=120,
    )


@pytest.fixture
def csv_params(tmp_path) -> Path:
    episode = tmp_path / "episodes" / "run"
    episode.mkdir(parents=True)
    rows = "\n".join(f"{k / 100:.2f},{0.001 * k:.4f}" for k in range(50))
    (episode / "log.csv").write_text("t,q\n" + rows + "\n")
    import yaml

    from pipeline.params import load_raw

    smoke = load_raw(REPO / "params.smoke.yaml")  # the smoke overlay, merged over params.yaml
    head = yaml.safe_dump({k: smoke[k] for k in ("seed", "rig", "simulate")}, sort_keys=False)
    params = tmp_path / "params.yaml"
    params.write_text(
        head
        + f"\ningest:\n  episodes_dir: {tmp_path / 'episodes'}\n  streams:\n"
        + "    - {feature: action, file: log.csv, format: csv, time: t, columns: [q], unit: rad}\n"
    )
    return params


def test_out_refuses_the_working_directory_and_a_folder_that_is_not_an_output(tmp_path, csv_params):
    work = tmp_path / "work"
    (work / "datasets" / "raw" / "circle_00").mkdir(parents=True)
    (work / "notes.txt").write_text("mine\n")
    (work / "datasets" / "raw" / "circle_00" / "rig.mcap").write_bytes(b"x")
    for out, reason in [
        (".", "the working directory"),
        ("..", "the working directory"),
        (str(REPO), "the working directory, the repository root"),
        ("datasets", "is not a flexid output"),
        ("notes.txt", "is not a folder"),
    ]:
        proc = _cli_ingest(work, out, csv_params)
        assert proc.returncode == 2, (out, proc.stderr)
        assert reason in proc.stderr and "Traceback" not in proc.stderr, proc.stderr
    assert (work / "notes.txt").read_text() == "mine\n"
    assert (work / "datasets" / "raw" / "circle_00" / "rig.mcap").read_bytes() == b"x"
    assert not (work / "m").exists()
    # a flexid output of another stage is not replaced either; one of this stage is
    with atomic_dir(work / "aligned", stage="align") as tmp:
        (tmp / "x").write_text("x")
    proc = _cli_ingest(work, "aligned", csv_params)
    assert proc.returncode == 2 and "holds the output of flexid align, not of ingest" in proc.stderr
    proc = _cli_ingest(work, "ds", csv_params)
    assert proc.returncode == 0, proc.stderr
    proc = _cli_ingest(work, "ds", csv_params)  # replacing its own output
    assert proc.returncode == 0, proc.stderr
    assert (work / "ds" / MARKER).is_file() and (work / "ds" / "meta" / "info.json").is_file()


def test_check_output_protects_parents_of_the_repository(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for path in (Path("."), tmp_path.parent, REPO, REPO.parent, Path("/")):
        with pytest.raises(OutputError, match="refusing to write an output there"):
            fsutil.check_output(path, "ingest")
    fsutil.check_output(tmp_path / "new", "ingest")  # a new folder is fine
    (tmp_path / "empty").mkdir()
    fsutil.check_output(tmp_path / "empty", "ingest")  # so is an empty one


@pytest.mark.parametrize(("mask", "dir_mode", "file_mode"), [(0o022, 0o755, 0o644), (0o077, 0o700, 0o600)])
def test_outputs_follow_the_umask(tmp_path, mask, dir_mode, file_mode):
    previous = os.umask(mask)
    try:
        with atomic_dir(tmp_path / "out", stage="test") as tmp:
            (tmp / "data.txt").write_text("x")
        fsutil.write_json(tmp_path / "metrics.json", {"a": 1})
    finally:
        os.umask(previous)
    assert (tmp_path / "out").stat().st_mode & 0o777 == dir_mode
    assert (tmp_path / "out" / MARKER).stat().st_mode & 0o777 == file_mode
    assert (tmp_path / "metrics.json").stat().st_mode & 0o777 == file_mode


def test_stale_temporary_files_of_dead_writers_are_removed(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True
    )
    dead = int(proc.stdout)
    stale = tmp_path / f".metrics.json.tmp-{dead}-00000000"
    stale.write_text("{")
    alive = tmp_path / f".metrics.json.tmp-{os.getppid()}-00000000"  # a live writer's: left alone
    alive.write_text("{")
    fsutil.write_json(tmp_path / "metrics.json", {"a": 1})
    assert not stale.exists() and alive.exists()
