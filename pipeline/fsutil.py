"""Outputs that survive failures, interrupts and concurrent runs.

Every stage writes into a temporary sibling of its output and swaps it in at the end:

- the swap renames the old output aside, renames the new one in, then deletes the old one; a journal written
  before the first rename lets the next run finish or undo a swap that a SIGKILL cut short, so the output is
  always the previous one intact or the new one complete (several outputs, e.g. fit's two models, are swapped
  as one: `atomic_dirs`);
- SIGINT and SIGTERM are held back during the swap (delivered right after it), and `interrupt_on_sigterm`
  turns SIGTERM into the same clean unwinding as Ctrl-C, so a temporary folder is removed on either;
- a lock beside the output (`.<name>.lock`, flock: released by the kernel however the process ends, the file
  removed on release) makes a second concurrent run fail with a clear message instead of racing the first;
- temporary and set-aside folders a killed run left behind are removed by the next run, under the lock;
- every output folder carries a marker file (`.flexid-output`) naming the stage that wrote it, and a folder
  without it (or with another stage's) is never replaced: `--out .` or `--out datasets` are refused, as are
  the working directory, the repository root and their parents;
- files and folders are created with the user's umask (not mkstemp's 0600 / mkdtemp's 0700), so a dataset
  can be shared as any other file.

Python's tempfile is not used for the folders because its names cannot carry the owner's pid and its modes
ignore the umask; fcntl.flock is used for the lock because it is released when the process dies.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import json
import logging
import os
import shutil
import signal
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from pipeline.errors import FlexidError

MARKER = ".flexid-output"
ANY_STAGE = None  # atomic_dir(final) without a stage: any flexid output may be replaced, nothing else
REPO_ROOT = Path(__file__).resolve().parents[1]
_HELD_SIGNALS = {signal.SIGINT, signal.SIGTERM}
log = logging.getLogger("flexid.fsutil")


class OutputError(FlexidError):
    """An output path that must not be replaced, or one another run is writing."""


def _tmp_name(final: Path, kind: str) -> Path:
    return final.parent / f".{final.name}.{kind}-{os.getpid()}-{os.urandom(4).hex()}"


def _journal(final: Path) -> Path:
    return final.parent / f".{final.name}.commit"


def _lock_path(final: Path) -> Path:
    return final.parent / f".{final.name}.lock"


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        with contextlib.suppress(FileNotFoundError):
            path.unlink()


def marker_text(stage: str | None) -> str:
    """The marker's content: deterministic (no time, no pid), so outputs stay byte-identical for DVC."""
    return json.dumps({"written_by": "flexid", "stage": stage or "(any)"}, indent=2) + "\n"


def protected_paths() -> set[Path]:
    """Folders no stage may replace: the working directory, the repository root, and all their parents."""
    protected = set()
    for base in (Path.cwd().resolve(), REPO_ROOT):
        protected.add(base)
        protected.update(base.parents)
    return protected


def check_output(final: Path, stage: str | None = ANY_STAGE) -> None:
    """Refuse an output path that is not ours to replace; call it before any work, atomic_* call it again."""
    final = Path(final)
    resolved = final.resolve()
    if resolved in protected_paths():
        raise OutputError(
            f"{final}: refusing to write an output there: it is the working directory, the repository root or "
            "one of their parents (every file in it would be replaced); name a folder of its own"
        )
    if final.is_symlink() or (final.exists() and not final.is_dir()):
        raise OutputError(f"{final}: exists and is not a folder; refusing to replace it")
    if not final.is_dir() or not any(final.iterdir()):
        return  # nothing there, or an empty folder: nothing to lose
    marker = final / MARKER
    if not marker.is_file():
        raise OutputError(
            f"{final}: exists and is not a flexid output (no {MARKER} in it); refusing to replace it: remove it "
            "yourself or choose another output folder"
        )
    if stage is not None:
        try:
            written_by = json.loads(marker.read_text()).get("stage")
        except (ValueError, OSError, AttributeError):
            written_by = None
        if written_by not in (stage, "(any)"):
            raise OutputError(
                f"{final}: holds the output of flexid {written_by}, not of {stage}; refusing to replace it"
            )


def umask() -> int:
    current = os.umask(0o022)
    os.umask(current)
    return current


def _acquire(final: Path):
    """Open and flock `.<name>.lock`; the file is removed on release, so the path is re-checked after the lock
    is taken (a file unlinked by the previous holder in the meantime is not the lock any more)."""
    path = _lock_path(final)
    while True:
        handle = open(path, "a+")  # noqa: SIM115 (held open for the lock's lifetime)
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as error:
            if error.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                handle.close()
                raise
            handle.seek(0)
            owner = handle.read().strip() or "another process"
            handle.close()
            raise OutputError(
                f"{final}: another flexid run ({owner}) is writing this output (lock {path}); wait for it "
                "to finish or stop it, then run again"
            ) from None
        try:
            same = os.stat(path).st_ino == os.fstat(handle.fileno()).st_ino
        except FileNotFoundError:
            same = False
        if same:
            handle.seek(0)
            handle.truncate()
            handle.write(f"pid {os.getpid()}\n")
            handle.flush()
            return path, handle
        handle.close()


@contextlib.contextmanager
def output_lock(finals: Sequence[Path]) -> Iterator[None]:
    """Hold `.<name>.lock` beside each output (in name order, so two runs cannot deadlock); flock is released
    by the kernel however the process ends, and the file is removed on a normal release."""
    held = []
    try:
        for final in sorted({Path(f).resolve() for f in finals}):
            final.parent.mkdir(parents=True, exist_ok=True)
            held.append(_acquire(final))
        yield
    finally:
        for path, handle in reversed(held):
            with contextlib.suppress(FileNotFoundError):
                path.unlink()  # while still holding it: a waiting opener re-checks the path
            handle.close()


def _recover(final: Path) -> list[str]:
    """Finish or undo a swap a killed run left half-done, then remove its temporary folders. Under the lock."""
    actions = []
    journal = _journal(final)
    if journal.is_file():
        try:
            entries = [tuple(map(Path, e)) for e in json.loads(journal.read_text())["entries"]]
        except (ValueError, KeyError, TypeError):
            entries = []
        if entries and all(not tmp.exists() for _, tmp, _ in entries):
            actions.append(f"finished an interrupted swap of {[str(f) for f, _, _ in entries]}")
        elif entries:  # not every new output was moved in: put every previous one back
            for target, tmp, old in entries:
                if not tmp.exists() and target.exists():
                    os.rename(target, tmp)
                if old.exists() and not target.exists():
                    os.rename(old, target)
            actions.append(f"undid an interrupted swap of {[str(f) for f, _, _ in entries]}")
        for target, tmp, old in entries:
            _remove(tmp)
            _remove(old)
            _remove(_journal(target))
        _remove(journal)
    for stale in sorted(final.parent.glob(f".{final.name}.tmp-*")) + sorted(
        final.parent.glob(f".{final.name}.old-*")
    ):
        _remove(stale)
        actions.append(f"removed {stale.name} left by an interrupted run")
    return actions


@contextlib.contextmanager
def _signals_held() -> Iterator[None]:
    """SIGINT and SIGTERM wait until the block ends (then they are delivered as usual)."""
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, _HELD_SIGNALS)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)


def _swap(pairs: list[tuple[Path, Path]]) -> None:
    """Move each new output in: old ones aside, new ones in, journal removed, old ones deleted."""
    entries = [(final, tmp, _tmp_name(final, "old")) for final, tmp in pairs]
    text = json.dumps({"entries": [[str(p) for p in e] for e in entries]}) + "\n"
    with _signals_held():
        for final, _, _ in entries:
            journal = _journal(final)
            staging = _tmp_name(journal, "tmp")
            staging.write_text(text)
            os.replace(staging, journal)
        try:
            for final, _, old in entries:
                if final.exists():
                    os.rename(final, old)
            for final, tmp, _ in entries:
                os.rename(tmp, final)
        except BaseException:
            _recover(entries[0][0])  # put the previous outputs back
            raise
        for final, _, _ in entries:
            _journal(final).unlink()
        for _, _, old in entries:
            _remove(old)


@contextlib.contextmanager
def atomic_dirs(
    finals: Sequence[Path], stage: str | None = ANY_STAGE, create: bool = True
) -> Iterator[list[Path]]:
    """Yield one temporary folder per output (created, or only named when `create` is False, for writers
    that insist on creating it); on success they replace the outputs together, each with its marker; on
    error or interrupt they are removed and the previous outputs stay as they were."""
    finals = [Path(f) for f in finals]
    for final in finals:
        check_output(final, stage)
    with output_lock(finals):
        for final in finals:
            for action in _recover(final):
                log.warning("%s: %s", final, action)
            check_output(final, stage)  # again: a recovered swap may have put something back
        tmps = [_tmp_name(final, "tmp") for final in finals]
        try:
            if create:
                for tmp in tmps:
                    os.mkdir(tmp)  # mode 0777 & ~umask
            yield tmps
            for tmp in tmps:
                if not tmp.is_dir():
                    raise RuntimeError(f"{tmp} was not created")
                (tmp / MARKER).write_text(marker_text(stage))
            _swap(list(zip(finals, tmps, strict=True)))
        except BaseException:
            for tmp in tmps:
                _remove(tmp)
            raise


@contextlib.contextmanager
def atomic_dir(final: Path, stage: str | None = ANY_STAGE) -> Iterator[Path]:
    """Yield an empty temporary folder beside `final`; on success it replaces `final`, on error it is removed."""
    with atomic_dirs([final], stage) as (tmp,):
        yield tmp


@contextlib.contextmanager
def atomic_new_dir(final: Path, stage: str | None = ANY_STAGE) -> Iterator[Path]:
    """Like atomic_dir, but the yielded path does not exist yet (for writers that insist on creating it)."""
    with atomic_dirs([final], stage, create=False) as (tmp,):
        yield tmp


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _remove_stale_files(final: Path) -> None:
    """Temporary files of `final` whose writer has died (their pid is in the name)."""
    for stale in final.parent.glob(f".{final.name}.tmp-*"):
        try:
            pid = int(stale.name.rsplit(".tmp-", 1)[1].split("-")[0])
        except (IndexError, ValueError):
            continue
        if pid != os.getpid() and not _pid_alive(pid):
            _remove(stale)


@contextlib.contextmanager
def atomic_file(final: Path, mode: str = "w") -> Iterator[Any]:
    """Open a temporary file beside `final` for writing; it is renamed onto `final` only on success."""
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    _remove_stale_files(final)
    tmp = _tmp_name(final, "tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)  # 0666 & ~umask, as open() does
    try:
        with os.fdopen(fd, mode) as handle:
            yield handle
        os.replace(tmp, final)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


METRIC_SIGNIFICANT_DIGITS = 6


def round_significant(payload: Any, digits: int = METRIC_SIGNIFICANT_DIGITS) -> Any:
    """Every float in `payload` (nested dicts, lists, tuples) rounded to `digits` significant digits.

    A metric carries far fewer digits than a float64 prints: written in full, the 11th digit of a BLAS
    reduction (which differs between CPUs and thread counts) changes the file's bytes and DVC's hashes
    although no number a reader could use has moved. Non-finite floats, ints and bools pass through."""
    if isinstance(payload, bool) or not isinstance(payload, float | dict | list | tuple):
        return payload
    if isinstance(payload, float):
        if payload == 0.0 or payload != payload or payload in (float("inf"), float("-inf")):
            return payload
        return float(f"{payload:.{digits}g}")
    if isinstance(payload, dict):
        return {key: round_significant(value, digits) for key, value in payload.items()}
    return [round_significant(value, digits) for value in payload]


def write_json(path: Path, payload: Any, significant_digits: int | None = METRIC_SIGNIFICANT_DIGITS) -> None:
    """Write JSON atomically, pretty-printed and with a trailing newline (diff-friendly for DVC metrics),
    floats at `significant_digits` (None: as Python prints them)."""
    if significant_digits is not None:
        payload = round_significant(payload, significant_digits)
    with atomic_file(path) as handle:
        json.dump(payload, handle, indent=2, sort_keys=False)
        handle.write("\n")


def sha256_file(path: Path, chunk_bytes: int = 1 << 20) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        while block := handle.read(chunk_bytes):
            digest.update(block)
    return digest.hexdigest()


def interrupt_on_sigterm() -> None:
    """Make SIGTERM unwind like Ctrl-C (KeyboardInterrupt), so temporary outputs are removed on either."""

    def handler(signum: int, frame: object) -> None:
        raise KeyboardInterrupt(f"signal {signal.Signals(signum).name}")

    signal.signal(signal.SIGTERM, handler)
