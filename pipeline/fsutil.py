"""Outputs that survive failures, interrupts and concurrent runs.

Every stage writes into a temporary sibling of its output and swaps it in at the end:

- the swap exchanges the two directory entries in one system call (Linux renameat2 RENAME_EXCHANGE), so a
  reader opening the output at any instant finds the previous folder or the new one, never nothing; where the
  filesystem cannot exchange, the old folder is renamed aside first. A journal (`.<name>.commit`) written
  when every new folder is complete is the commit point: from then on the swap only goes forward, and the next
  run, or a reader (`settled`), finishes a swap a SIGKILL cut short before it reads (several outputs, e.g.
  fit's two models, are one swap: `atomic_dirs`; a reader of one of them finds the journal and waits for, or
  finishes, the whole swap);
- SIGINT and SIGTERM are deferred during the swap on every thread (the process's Python handlers are replaced
  by one that records the signal, which is raised again right after the swap; a handler runs in the main
  thread whichever thread the kernel picked), and `interrupt_on_sigterm` turns SIGTERM into the same clean
  unwinding as Ctrl-C, so a temporary folder is removed on either;
- a lock beside the output (`.<name>.lock`, flock: released by the kernel however the process ends, the file
  removed on release) makes a second concurrent run fail with a clear message instead of racing the first;
  the CLI takes every output's lock before any work (re-entrant, so the stage's own swap finds it held), after
  `check_stage_paths` refused an output inside one of the stage's inputs, a file output naming a folder and any
  name too long for the filesystem, each named by its option or params key;
- temporary, set-aside and scratch folders (`.<name>.tmp-*`, `.old-*`, `.spill-*`) a killed run left behind
  are removed by the next run, under the lock, and every one this process made is removed again at its exit
  (`remove_own_temporaries`: a destructor that wrote into one after the error is undone too);
- each output folder carries a sha256 manifest of its files (`.flexid-sha256.json`), written before the swap
  and verified by every reader (`pipeline.manifest`);
- `pause_point` stops the process at a named point of the swap when $FLEXID_PAUSE_AT names it (the interrupt
  tests kill a real stage there);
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
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from pipeline.errors import FlexidError

MARKER = ".flexid-output"
MANIFEST = ".flexid-sha256.json"  # every file of an output with its sha256 (pipeline.manifest verifies it)
ANY_STAGE = None  # atomic_dir(final) without a stage: any flexid output may be replaced, nothing else
REPO_ROOT = Path(__file__).resolve().parents[1]
_HELD_SIGNALS = (signal.SIGINT, signal.SIGTERM)
NAME_MAX = 255  # bytes in one path component (Linux, macOS)
# the longest sibling flexid makes of an output: ".<name>.spill-<pid>-<8 hex>" (pids up to 7 digits)
_SIBLING_EXTRA = len("..spill--") + 7 + 8
PAUSE_ENV = "FLEXID_PAUSE_AT"  # tests: stop the process (SIGSTOP) at a named point of the swap
log = logging.getLogger("flexid.fsutil")
# outputs this process holds the lock of: the holding thread and how many times (re-entrant in that thread)
_held_locks: dict[Path, list[int]] = {}
_own_temporaries: set[Path] = set()  # temporary folders this process made, removed again at exit


class OutputError(FlexidError):
    """An output path that must not be replaced, or one another run is writing."""


def _tmp_name(final: Path, kind: str) -> Path:
    return final.parent / f".{final.name}.{kind}-{os.getpid()}-{os.urandom(4).hex()}"


def pause_point(name: str) -> None:
    """Stop this process (SIGSTOP) when $FLEXID_PAUSE_AT names `name`: the interrupt tests look at what a reader
    sees there, then kill or continue it. SIGSTOP cannot be held back, so it works inside the swap too."""
    if os.environ.get(PAUSE_ENV) == name:
        print(f"flexid: paused at {name}", file=sys.stderr, flush=True)
        os.kill(os.getpid(), signal.SIGSTOP)


def check_name_lengths(path: Path, what: str, output: bool = False) -> None:
    """Refuse a path with a component longer than the filesystem allows (255 bytes), naming `what` (the option
    or the params key) before anything is read or written; an output's own name must leave room for the
    siblings flexid makes beside it (its lock, its temporary folder)."""
    parts = Path(path).parts
    for index, part in enumerate(parts):
        limit = NAME_MAX - (_SIBLING_EXTRA if output and index == len(parts) - 1 else 0)
        size = len(os.fsencode(part))
        if size > limit:
            raise OutputError(
                f"{what}: {str(path)[:60]}...: a path component ({part[:30]}...) is {size} bytes long; a "
                f"filesystem allows {NAME_MAX}"
                + (
                    f", an output's name {limit} (its lock and temporary "
                    "folder sit beside it with longer names)"
                    if output
                    else ""
                )
                + ": choose a shorter name"
            )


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


def _inside(path: Path, folder: Path) -> bool:
    path, folder = Path(path).resolve(), Path(folder).resolve()
    return path == folder or folder in path.parents


def check_stage_paths(
    folders: dict[str, Path],
    files: dict[str, Path],
    inputs: dict[str, Path],
    file_folders: dict[str, Path] | None = None,
) -> None:
    """Before a stage reads or writes anything: every output (folders it replaces, files it writes; each
    keyed by the option or params key that named it) has names a filesystem takes, is not inside one of the
    stage's inputs (`align --out` inside its own dataset would change that input), holds no input (replacing
    it would delete the input), and is not an existing folder where a file goes (`--metrics datasets/x`).
    `file_folders` (--plots) receive files and are not replaced: only their names and place are checked."""
    file_folders = file_folders or {}
    for what, path in file_folders.items():
        check_name_lengths(path, what)
        if Path(path).exists() and not Path(path).is_dir():
            raise OutputError(f"{what} {path}: is a file; it names the folder this stage writes files into")
        for source, input_path in inputs.items():
            if _inside(path, input_path):
                raise OutputError(f"{what} {path}: is inside {source} {input_path}, which this stage reads")
    for what, path in {**inputs, **folders, **files}.items():
        check_name_lengths(path, what, output=what in folders or what in files)
    for path in folders.values():
        check_output(path)  # first: `--out .` is refused as the working directory, whatever it holds
    for what, path in {**folders, **files}.items():
        for source, input_path in inputs.items():
            if _inside(path, input_path):
                raise OutputError(
                    f"{what} {path}: is inside {source} {input_path}, which this stage reads; writing there "
                    "would change its own input: choose an output folder outside it"
                )
            if what in folders and _inside(input_path, path):
                raise OutputError(
                    f"{what} {path}: holds {source} {input_path}, which this stage reads; replacing it would "
                    "delete that input: choose another output folder"
                )
    for what, path in folders.items():
        for other, file_path in files.items():
            if _inside(file_path, path):
                raise OutputError(f"{other} {file_path}: is inside {what} {path}, which this stage replaces")
    for what, path in files.items():
        path = Path(path)
        if path.is_dir():
            raise OutputError(f"{what} {path}: is a folder; it names the file this stage writes")
        if path.resolve() in protected_paths():
            raise OutputError(f"{what} {path}: is the working directory or one of its parents")
        existing = next((p for p in [path.parent, *path.parent.parents] if p.exists()), None)
        if existing is not None and not existing.is_dir():
            raise OutputError(f"{what} {path}: {existing} is a file, not a folder")


def umask() -> int:
    current = os.umask(0o022)
    os.umask(current)
    return current


def _acquire(final: Path) -> tuple[Path | None, Any]:
    """Open and flock `.<name>.lock`: (its path, the open file), or (None, who holds it) when another process
    does. The file is removed on release, so the path is re-checked after the lock is taken (a file unlinked
    by the previous holder in the meantime is not the lock any more)."""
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
            return None, owner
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


def _release(path: Path, handle) -> None:
    with contextlib.suppress(FileNotFoundError):
        path.unlink()  # while still holding it: a waiting opener re-checks the path
    handle.close()


@contextlib.contextmanager
def output_lock(finals: Sequence[Path]) -> Iterator[None]:
    """Hold `.<name>.lock` beside each output (in name order, so two runs cannot deadlock); flock is released
    by the kernel however the process ends, and the file is removed on a normal release. Re-entrant: the CLI
    takes the stage's locks before any work, and the stage's own atomic_dirs finds them held."""
    held = []
    made: list[Path] = []  # parent folders created for a lock file: removed again if still empty
    try:
        for final in sorted({Path(f).resolve() for f in finals}):
            if final in _held_locks and _held_locks[final][0] == threading.get_ident():
                _held_locks[final][1] += 1
                held.append((final, None, None))
                continue
            if final in _held_locks:  # another thread of this process: as refused as another process
                raise OutputError(f"{final}: another flexid run in this process is writing this output")
            made += [p for p in (final.parent, *final.parent.parents) if not p.exists()]
            final.parent.mkdir(parents=True, exist_ok=True)
            path, handle = _acquire(final)
            if path is None:
                raise OutputError(
                    f"{final}: another flexid run ({handle}) is writing this output (lock "
                    f"{_lock_path(final)}); wait for it to finish or stop it, then run again"
                )
            _held_locks[final] = [threading.get_ident(), 1]
            held.append((final, path, handle))
        yield
    finally:
        for final, path, handle in reversed(held):
            _held_locks[final][1] -= 1
            if _held_locks[final][1] == 0:
                del _held_locks[final]
                _release(path, handle)
        for folder in made:  # deepest first; a refused or failed run leaves no empty metrics folder
            with contextlib.suppress(OSError):
                folder.rmdir()


def _inode(path: Path) -> int | None:
    try:
        return os.lstat(path).st_ino
    except FileNotFoundError:
        return None


_RENAME_EXCHANGE = 2
_AT_FDCWD = -100


def _exchange(first: Path, second: Path) -> bool:
    """Swap two directory entries in one step (renameat2 RENAME_EXCHANGE); False where the system or the
    filesystem cannot (the caller renames instead)."""
    import ctypes

    try:
        renameat2 = ctypes.CDLL(None, use_errno=True).renameat2
    except (AttributeError, OSError):
        return False
    if renameat2(_AT_FDCWD, os.fsencode(first), _AT_FDCWD, os.fsencode(second), _RENAME_EXCHANGE) == 0:
        return True
    code = ctypes.get_errno()
    if code in (errno.EINVAL, errno.ENOSYS, errno.ENOTSUP, errno.EXDEV):
        return False
    raise OSError(code, os.strerror(code), str(first), None, str(second))


def _move_in(final: Path, tmp: Path, old: Path) -> None:
    """`tmp` becomes `final`: exchanged with the previous output (which ends up at `tmp`), or, where the
    filesystem cannot exchange, the previous output renamed to `old` first."""
    if final.exists() and _exchange(tmp, final):
        return
    if final.exists():
        os.rename(final, old)
    os.rename(tmp, final)


def _read_journal(final: Path) -> list[tuple[Path, Path, Path, int]]:
    try:
        entries = json.loads(_journal(final).read_text())["entries"]
        return [(Path(f), Path(t), Path(o), int(i)) for f, t, o, i in entries]
    except (OSError, ValueError, KeyError, TypeError):
        return []


def _roll_forward(entries: list[tuple[Path, Path, Path, int]]) -> None:
    """Finish a committed swap: every new folder (known by its inode) moved in, the previous ones removed,
    the journals last. Idempotent, so a swap cut short while finishing is finished again."""
    for final, tmp, old, inode in entries:
        if _inode(final) != inode and _inode(tmp) == inode:
            _move_in(final, tmp, old)
    for final, _, _, _ in entries:
        _remove(_journal(final))
    for _, tmp, old, inode in entries:
        if _inode(tmp) != inode:
            _remove(tmp)
        _remove(old)


def _stale_siblings(final: Path) -> list[Path]:
    """What killed runs writing `final` left beside it, and the spill folders earlier versions of ingest named
    `.ingest-spill-*` (no owner in the name; nothing makes them any more, and no later run removed them)."""
    mine = [p for kind in ("tmp", "old", "spill") for p in final.parent.glob(f".{final.name}.{kind}-*")]
    return sorted(mine + list(final.parent.glob(".ingest-spill-*")))


def recover(final: Path) -> list[str]:
    """Finish a swap a killed run committed, then remove the temporary folders it left. Under the lock."""
    actions = []
    if _journal(final).is_file():
        entries = _read_journal(final)
        _roll_forward(entries)
        _remove(_journal(final))
        actions.append(f"finished an interrupted swap of {[str(e[0]) for e in entries]}")
    for stale in _stale_siblings(final):
        if stale not in _own_temporaries:
            _remove(stale)
            actions.append(f"removed {stale.name} left by an interrupted run")
    return actions


def settled(final: Path, wait_s: float = 30.0) -> None:
    """Before reading `final`: if a swap is committed but not finished (its journal is there), wait for the
    writer to finish it, or, when the writer is gone (its lock is free), finish it here, so that a reader never
    sees one output of a swap new and another old. A swap takes milliseconds with signals held; `wait_s` only
    bounds a writer stopped mid-swap."""
    final = Path(final).resolve()
    deadline = time.monotonic() + wait_s
    while _journal(final).is_file():
        if final in _held_locks:
            return  # this process is the writer
        path, handle = _acquire(final)
        if path is not None:
            try:
                for action in recover(final):
                    log.warning("%s: %s", final, action)
            finally:
                _release(path, handle)
            return
        if time.monotonic() > deadline:
            raise OutputError(
                f"{final}: is being replaced by another flexid run ({handle}) whose swap has not finished in "
                f"{wait_s:.0f} s; run again when it has"
            )
        time.sleep(0.05)


@contextlib.contextmanager
def _signals_held() -> Iterator[None]:
    """SIGINT and SIGTERM wait until the block ends (then they are delivered as usual), whichever thread the
    kernel hands them to: the Python handlers (which always run in the main thread) are replaced by one that
    records the signal, and this thread also blocks them. SIGKILL cannot be held: the journal covers it."""
    pending: list[int] = []
    previous_handlers = {}
    if threading.current_thread() is threading.main_thread():
        for signum in _HELD_SIGNALS:
            previous_handlers[signum] = signal.getsignal(signum)
            signal.signal(signum, lambda number, frame: pending.append(number))
    previous_mask = signal.pthread_sigmask(signal.SIG_BLOCK, _HELD_SIGNALS)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous_mask)
        for signum, handler in previous_handlers.items():
            signal.signal(signum, handler)
        for signum in dict.fromkeys(pending):
            signal.raise_signal(signum)


def _swap(pairs: list[tuple[Path, Path]]) -> None:
    """Move each complete new output in: the journals (the commit point), each entry exchanged, the journals
    removed, the previous outputs deleted. Named pause points let the tests stop it between any two steps."""
    # absolute paths: a reader or the next run may recover the journal from another working directory
    pairs = [(Path(os.path.abspath(final)), Path(os.path.abspath(tmp))) for final, tmp in pairs]
    entries = [(final, tmp, _tmp_name(final, "old"), os.lstat(tmp).st_ino) for final, tmp in pairs]
    text = json.dumps({"entries": [[str(f), str(t), str(o), i] for f, t, o, i in entries]}) + "\n"
    with _signals_held():
        for final, _, _, _ in entries:
            staging = _tmp_name(_journal(final), "tmp")
            staging.write_text(text)
            os.replace(staging, _journal(final))
        pause_point("swap:committed")
        for index, (final, tmp, old, _) in enumerate(entries):
            _move_in(final, tmp, old)
            pause_point(f"swap:moved-{index}")
        for final, _, _, _ in entries:
            _journal(final).unlink()
        pause_point("swap:journal-removed")
        for _, tmp, old, _ in entries:
            _remove(tmp)
            _remove(old)


@contextlib.contextmanager
def atomic_dirs(
    finals: Sequence[Path], stage: str | None = ANY_STAGE, create: bool = True
) -> Iterator[list[Path]]:
    """Yield one temporary folder per output (created, or only named when `create` is False, for writers
    that insist on creating it); on success they replace the outputs together, each with its marker and its
    manifest; on error or interrupt they are removed and the previous outputs stay as they were."""
    finals = [Path(f) for f in finals]
    for final in finals:
        check_name_lengths(final, str(final), output=True)
        check_output(final, stage)
    with output_lock(finals):
        for final in finals:
            for action in recover(final):
                log.warning("%s: %s", final, action)
            check_output(final, stage)  # again: a recovered swap may have put something back
        tmps = [_tmp_name(final, "tmp") for final in finals]
        _own_temporaries.update(tmps)
        try:
            if create:
                for tmp in tmps:
                    os.mkdir(tmp)  # mode 0777 & ~umask
            yield tmps
            for tmp in tmps:
                if not tmp.is_dir():
                    raise RuntimeError(f"{tmp} was not created")
                (tmp / MARKER).write_text(marker_text(stage))
                write_manifest(tmp)
            pause_point("outputs:complete")
            _swap(list(zip(finals, tmps, strict=True)))
        except BaseException:
            if not any(_journal(final).is_file() for final in finals):  # committed: the next run finishes it
                for tmp in tmps:
                    _remove(tmp)
            raise
        # the temporary names stay registered: a destructor (lerobot's metadata writer) may recreate one after
        # an error has removed it, and remove_own_temporaries removes it again at the process's exit


@contextlib.contextmanager
def scratch_dir(final: Path) -> Iterator[Path]:
    """A scratch folder beside `final` (`.<name>.spill-<pid>-*`, on the disk that will hold the output),
    removed on exit and, if a SIGKILL prevented that, by the next run writing `final`."""
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    scratch = _tmp_name(final, "spill")
    os.mkdir(scratch)
    _own_temporaries.add(scratch)
    try:
        yield scratch
    finally:
        _remove(scratch)
        _own_temporaries.discard(scratch)


def remove_own_temporaries() -> list[Path]:
    """Remove every temporary folder this process made that is still there (the CLI calls it at exit, after
    the garbage collector ran destructors that may have written into one after an error)."""
    import gc

    gc.collect()
    left = sorted(p for p in list(_own_temporaries) if p.exists())
    for path in left:
        _remove(path)
    _own_temporaries.clear()
    return left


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


def manifest_files(folder: Path) -> list[Path]:
    """Every file under `folder` but the manifest itself, in path order (lerobot's `.cache` left out: the
    library may write there while reading)."""
    folder = Path(folder)
    return sorted(
        p
        for p in folder.rglob("*")
        if (p.is_file() or p.is_symlink())
        and p.name != MANIFEST
        and ".cache" not in p.relative_to(folder).parts
    )


def write_manifest(folder: Path) -> None:
    """Write `folder`'s manifest (an output's temporary folder, complete): each file's path, size and sha256 in
    path order, so the same output gives the same bytes (DVC's hashes stay put)."""
    folder = Path(folder)
    files = {
        p.relative_to(folder).as_posix(): {"bytes": p.stat().st_size, "sha256": sha256_file(p)}
        for p in manifest_files(folder)
    }
    text = json.dumps({"written_by": "flexid", "files": files}, indent=1, sort_keys=True) + "\n"
    (folder / MANIFEST).write_text(text)


def ignore_late_signals() -> None:
    """Ignore SIGINT and SIGTERM from here to the process's exit: the run is over and its outputs are in place
    or removed, so a signal can undo nothing. Without this a SIGTERM during the interpreter's teardown, which
    restores the default handlers of the signals Python handles, ends a finished run with exit -15 (and a
    SIGINT with -2) instead of its own status; an ignored signal keeps SIG_IGN through the teardown."""
    for signum in _HELD_SIGNALS:
        signal.signal(signum, signal.SIG_IGN)


def interrupt_on_sigterm() -> None:
    """Make SIGTERM unwind like Ctrl-C (KeyboardInterrupt), so temporary outputs are removed on either."""

    def handler(signum: int, frame: object) -> None:
        raise KeyboardInterrupt(f"signal {signal.Signals(signum).name}")

    signal.signal(signal.SIGTERM, handler)
