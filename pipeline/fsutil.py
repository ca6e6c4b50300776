"""Atomic outputs: every stage writes into a temporary sibling and renames it at the end, so a failure
never leaves a half-written file or folder where a finished one is expected."""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any


@contextlib.contextmanager
def atomic_dir(final: Path) -> Iterator[Path]:
    """Yield an empty temporary folder beside `final`; on success it replaces `final`, on error it is removed."""
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.tmp-", dir=final.parent))
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)


@contextlib.contextmanager
def atomic_file(final: Path, mode: str = "w") -> Iterator[Any]:
    """Open a temporary file beside `final` for writing; it is renamed onto `final` only on success."""
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{final.name}.tmp-", dir=final.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        with open(tmp, mode) as handle:
            yield handle
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    os.replace(tmp, final)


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


@contextlib.contextmanager
def atomic_new_dir(final: Path) -> Iterator[Path]:
    """Like atomic_dir, but the yielded path does not exist yet (for writers that insist on creating it)."""
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = final.parent / f".{final.name}.tmp-{os.getpid()}-{os.urandom(4).hex()}"
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if not tmp.is_dir():
        raise RuntimeError(f"{tmp} was not created")
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
