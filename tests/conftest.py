"""Shared fixtures. Tests run offline (HF_HUB_OFFLINE=1) and read the real recordings in ../shared/ in place."""

from __future__ import annotations

import os
import signal
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MPLBACKEND", "Agg")
# A shell without job control starts background jobs with SIGINT ignored, and an ignored signal stays ignored
# across exec: the stage processes the interrupt tests send SIGINT to would never see it. Handled here, it is
# reset to the default in every child.
if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)

import pytest

from pipeline.params import Params, load_raw, parse_params, read_yaml

REPO = Path(__file__).resolve().parents[1]
# ../shared beside the checkout (the main checkout), or the nearest ancestor's shared/ (a worktree below it)
SHARED = next(
    (p / "shared" for p in REPO.parents if (p / "shared" / "data").is_dir()), REPO.parent / "shared"
)


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return REPO


@pytest.fixture(scope="session")
def default_raw() -> dict:
    return read_yaml(REPO / "params.yaml")


@pytest.fixture(scope="session")
def default_params(default_raw) -> Params:
    return parse_params(default_raw, "params.yaml")


@pytest.fixture(scope="session")
def smoke_raw() -> dict:
    return load_raw(REPO / "params.smoke.yaml")  # an overlay of params.yaml, merged


@pytest.fixture(scope="session")
def smoke_params(smoke_raw) -> Params:
    return parse_params(smoke_raw, "params.smoke.yaml")


@pytest.fixture(scope="session")
def smoke_logs(tmp_path_factory, smoke_params) -> tuple[Path, Params]:
    """The smoke rig simulated once for the session: its folder (logs in raw/, each episode's ground truth
    beside them) and the smoke params with ingest reading those logs."""
    from pipeline.stages import simulate

    root = tmp_path_factory.mktemp("smoke_logs")
    simulate.run(smoke_params, root / "raw", root / "s.json", root / "p")
    ingest = smoke_params.ingest.model_copy(update={"episodes_dir": str(root / "raw")})
    return root, smoke_params.model_copy(update={"ingest": ingest})


def with_updates(raw: dict, updates: dict[str, object]) -> dict:
    """A deep copy of raw params with dotted keys set (`simulate.rig.tip_mass_kg`, list indices as digits)."""
    import copy

    out = copy.deepcopy(raw)
    for dotted, value in updates.items():
        node = out
        parts = dotted.split(".")
        for part in parts[:-1]:
            node = node[int(part)] if isinstance(node, list) else node[part]
        last = parts[-1]
        if isinstance(node, list):
            node[int(last)] = value
        else:
            node[last] = value
    return out


@pytest.fixture(scope="session")
def ray_two_workers():
    """A local Ray instance with two CPUs (started once for the session) and the Workers that use both."""
    from pipeline import parallel

    pytest.importorskip("ray")
    parallel.start_local(num_cpus=2)
    yield parallel.Workers(count=2)
