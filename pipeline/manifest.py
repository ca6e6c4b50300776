"""What flexid wrote, as it wrote it: a sha256 manifest inside every output folder, checked by every reader.

A dataset's provenance (meta/flexid.json) holds the sha256 of the *sources* it was made from, nothing of the
dataset itself, so a parquet file edited after ingest, or `info.json`'s fps changed from 100 to 50 (which
doubles every delay align measures), would be read as if flexid had written it. The manifest closes that:
`fsutil.atomic_dirs` writes `.flexid-sha256.json` (every file's path, size and sha256, in path order, so the
same output gives the same bytes and DVC's hashes stay put) into each output folder before the swap, and the
readers (the dataset reader, the model loaders; so align, fit, evaluate, export, fit-delay, finetune and report)
call `verify` first: a file edited, removed or added since is refused naming it, before any of it is parsed.

A folder with the flexid marker but no manifest was written before manifests existed: it is read with a
warning (rerun the stage that wrote it to give it one). A folder without the marker is not flexid's (someone
else's LeRobot dataset given to ingest) and is not checked. Hashing costs about 2 ms per MB here; a process
verifies a folder once (while its files' sizes and modification times stay as they were).
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

from pipeline.errors import FlexidError
from pipeline.fsutil import MANIFEST, MARKER, settled, sha256_file
from pipeline.fsutil import manifest_files as _files
from pipeline.fsutil import write_manifest as write

__all__ = ["MANIFEST", "IntegrityError", "verify", "write"]
log = logging.getLogger("flexid.manifest")
_verified: dict[Path, tuple] = {}  # folder -> the (path, size, mtime) of its files when it was last verified


class IntegrityError(FlexidError):
    """A file of a flexid output changed, removed or added after flexid wrote it."""


def _signature(folder: Path) -> tuple:
    signature = []
    for path in _files(folder):
        try:
            status = path.stat()
        except OSError as error:  # a dangling or looping link put in a flexid output
            raise IntegrityError(
                f"{path}: unreadable ({error.strerror}): not a file flexid wrote; rerun the stage that wrote "
                f"{folder}"
            ) from None
        signature.append((path.as_posix(), status.st_size, status.st_mtime_ns))
    return tuple(signature)


def verify(folder: Path, what: str = "output") -> None:
    """Refuse `folder` if a file in it differs from what flexid wrote (naming the file and how); first finish
    a swap a killed writer committed (`fsutil.settled`), so the files checked are those a reader will read."""
    folder = Path(folder)
    if not folder.is_dir():
        return  # the reader names the missing folder itself
    settled(folder)
    if not (folder / MARKER).is_file() and not (folder / MANIFEST).is_file():
        return  # not written by flexid: nothing recorded to check against (a removed marker is a removed file)
    key = folder.resolve()
    signature = _signature(folder)
    if _verified.get(key) == signature:
        return
    manifest_path = folder / MANIFEST
    if not manifest_path.is_file():
        log.warning(
            "%s: has no %s (written before manifests): its files are not verified; rerun the stage "
            "that wrote it to give it one",
            folder,
            MANIFEST,
        )
        return
    try:
        recorded = json.loads(manifest_path.read_text())["files"]
        recorded = {str(name): (int(e["bytes"]), str(e["sha256"])) for name, e in recorded.items()}
    except (ValueError, KeyError, TypeError, AttributeError) as error:
        raise IntegrityError(
            f"{manifest_path}: the {what}'s manifest is damaged ({error}); rerun the stage that wrote it"
        ) from None
    present = {p.relative_to(folder).as_posix(): p for p in _files(folder)}
    problems = [f"{name}: removed" for name in recorded if name not in present]
    problems += [f"{name}: added (not written by flexid)" for name in present if name not in recorded]
    for name, path in present.items():
        if name in recorded:
            size, digest = recorded[name]
            if os.path.getsize(path) != size:
                problems.append(f"{name}: edited ({os.path.getsize(path)} bytes, flexid wrote {size})")
            elif sha256_file(path) != digest:
                problems.append(f"{name}: edited (its sha256 differs from the one flexid wrote)")
    if problems:
        shown = "; ".join(problems[:5]) + (f"; and {len(problems) - 5} more" if len(problems) > 5 else "")
        raise IntegrityError(
            f"{folder}: this {what} was changed after flexid wrote it: {shown}. Refusing to read it: rerun the "
            "stage that wrote it (dvc repro), or restore the files (dvc checkout)"
        )
    _verified[key] = signature
