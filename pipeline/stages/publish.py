"""`flexid publish`: push a dataset folder, with its card, to the Hugging Face Hub (not part of `dvc repro`).

It is the one command that needs the network. `--dry-run` shows what would be uploaded and the card,
offline. Without network the push fails with one clear message and nothing is left half-done locally.
"""

from __future__ import annotations

import os
from pathlib import Path

from pipeline.errors import FlexidError
from pipeline.fsutil import MARKER
from pipeline.manifest import MANIFEST

IGNORED = ("images/",)  # lerobot's push leaves temporary PNG frames out
LOCAL_ONLY = (MARKER, MANIFEST)  # flexid's own bookkeeping, not part of the dataset


def _card(dataset, license_id: str, tags: list[str]):
    from lerobot.datasets.utils import create_lerobot_dataset_card

    return create_lerobot_dataset_card(
        tags=tags, dataset_info=dataset.meta.info, license=license_id, repo_id=dataset.repo_id
    )


def upload_plan(root: Path) -> list[tuple[str, int]]:
    files = []
    for path in sorted(root.rglob("*")):
        relative = path.relative_to(root).as_posix()
        if (
            path.is_file()
            and not relative.startswith(IGNORED)
            and not relative.startswith(".cache")
            and relative not in LOCAL_ONLY
        ):
            files.append((relative, path.stat().st_size))
    return files


def main(path: Path, repo_id: str, dry_run: bool, private: bool, license_id: str) -> list[str]:
    from pipeline.lerobot_io.reader import open_dataset

    root = Path(path)
    if not (root / "meta" / "info.json").is_file():
        raise FlexidError(f"{root}: not a LeRobot dataset (meta/info.json missing)")
    if not dry_run and os.environ.get("HF_HUB_OFFLINE", "0") not in ("0", "", "false", "False"):
        raise FlexidError("publish needs the network, but HF_HUB_OFFLINE is set: unset it (or use --dry-run)")
    dataset = open_dataset(root, repo_id, network=not dry_run)  # a dry run stays offline
    tags = ["flexid", "system-identification"]
    lines = []
    if dry_run:
        plan = upload_plan(root)
        total = sum(size for _, size in plan)
        lines.append(
            f"dry run: would create dataset repo {repo_id} ({'private' if private else 'public'}) and upload "
            f"{len(plan)} files, {total / 1e6:.2f} MB, from {root}:"
        )
        lines += [f"  {size:>12,d}  {name}" for name, size in plan]
        lines.append("and this dataset card (README.md):")
        lines.append(str(_card(dataset, license_id, tags)))
        return lines
    try:
        dataset.push_to_hub(tags=tags, license=license_id, private=private)
    except Exception as error:  # requests/httpx connection errors, HfHubHTTPError, OfflineModeIsEnabled
        raise FlexidError(
            f"cannot publish {root} to the Hugging Face Hub as {repo_id}: {type(error).__name__}: "
            f"{str(error).splitlines()[0] if str(error) else ''} (is there a network and a token? "
            "`huggingface-cli login`)"
        ) from None
    lines.append(f"published {root} as https://huggingface.co/datasets/{repo_id}")
    return lines
