"""`flexid sweep`: a Ray Tune sweep of the fit stage on a local Ray of two CPUs, recorded in the shape of
`dvc exp show --json`; the same sweep twice gives the same metrics; a bad override is refused before any trial
runs, naming the key; a trial whose stage refuses its input fails with the stage's message; `flexid sweep
show` reads a sweep record and real `dvc exp show --json` output alike.

tests/fixtures/dvc_exp_show.json is real output of `dvc exp show --json` (DVC 3.67.1) after four queued fit
experiments on flexid (`dvc exp run --queue fit -S 'fit.models.0.input_taps=[0,5,10,20,40],[5,10,15,25,45]'`,
with and without cheap settings; README, "Sweeps"), trimmed to stay small: each params.yaml to `seed` and a
few fit keys, fit.json to the models' headline metrics, deps and outs to two entries. The structure (every
key from the top down to the files' "data") is DVC's, untouched.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pytest
import yaml

from pipeline.cli import run_stage
from pipeline.errors import FlexidError, ParamsError
from pipeline.sweep import overrides as sweep_overrides
from pipeline.sweep import records as sweep_records
from pipeline.sweep import run as sweep
from tests.fit_helpers import nonlinear_dataset

REPO = Path(__file__).resolve().parents[1]
DVC_SAMPLE = Path(__file__).parent / "fixtures" / "dvc_exp_show.json"
FIT_JSON = "reports/metrics/fit.json"

# a NARX of the known nonlinear system, tiny: three episodes, three hidden units at most, a few LM epochs
TINY_PARAMS = {
    "seed": 3,
    "fit": {
        "models": [
            {
                "name": "narx",
                "inputs": [{"feature": "observation.force"}],
                "outputs": [{"feature": "observation.position"}],
                "input_taps": [1],
                "output_taps": [1, 2],
            }
        ],
        "network": {"hidden": [3]},
        "lm": {"epochs": 8},
        "loeo": False,
        "compare_unaligned": False,
        "compare_random_split": False,
        "anchors": {"sysidentpy": False, "n4sid": False},
    },
}
SWEEP = ["fit.network.hidden=[2],[3]"]


@pytest.fixture(scope="module")
def tiny_repo(tmp_path_factory) -> Path:
    """A repository as a sweep sees one: flexid's own dvc.yaml, a small params.yaml, an aligned dataset, and
    the fit stage's outputs of its own run (the baseline a sweep is compared with, and must not touch)."""
    from pipeline import parallel
    from pipeline.params import load_params
    from pipeline.stages import fit

    root = tmp_path_factory.mktemp("repo")
    shutil.copy(REPO / "dvc.yaml", root / "dvc.yaml")
    (root / "params.yaml").write_text(yaml.safe_dump(TINY_PARAMS, sort_keys=False))
    nonlinear_dataset(root / "datasets" / "flexarm-aligned", episodes=3, frames=240, seed=11)
    here = Path.cwd()
    os.chdir(root)  # the stage's own relative paths, as dvc.yaml gives them (they are in fit.json)
    try:
        with parallel.one_thread():  # as a trial runs
            fit.run(
                load_params(Path("params.yaml")),
                Path("datasets/flexarm-aligned"),
                Path("datasets/flexarm"),
                Path("models"),
                Path(FIT_JSON),
                Path("reports/plots"),
            )
    finally:
        os.chdir(here)
    return root


def _run(repo: Path, name: str, sets: list[str]) -> list[dict]:
    return sweep.main(
        name,
        Path("params.yaml"),
        sets,
        ["fit"],
        repo / "sweeps",
        repo / "records" / f"{name}.json",
        repo,
        run_stage=run_stage,
    )


@pytest.fixture(scope="module")
def two_sweeps(tiny_repo, ray_two_workers):
    return _run(tiny_repo, "first", SWEEP), _run(tiny_repo, "again", SWEEP)


def _skeleton(entry: dict) -> dict:
    """The key structure of one `dvc exp show --json` baseline: every key from the top down to each params
    and metrics file's "data" (the values and the files' contents are what differs between runs)."""

    def files(section: dict) -> list:
        return sorted({tuple(sorted(result)) for result in section.values()})

    def state(item: dict) -> dict:
        data = item["data"]
        return {
            "keys": sorted(item),
            "data": sorted(data),
            "params": files(data["params"]),
            "metrics": files(data["metrics"]),
            "error": item["error"] if item["error"] is None else sorted(item["error"]),
        }

    out = state(entry)
    ranges = entry["experiments"]
    out["experiments"] = sorted({tuple(sorted(r)) for r in ranges})
    out["executor"] = sorted({tuple(sorted(r["executor"])) for r in ranges})
    out["local"] = sorted({tuple(sorted(r["executor"]["local"])) for r in ranges})
    out["revs"] = [state(rev) for r in ranges for rev in r["revs"]][:1]
    return out


def test_a_grid_expands_as_dvc_queues_it():
    trials = sweep_overrides.expand(["fit.models.0.input_taps=[0,5],[4,9]", "fit.lm.epochs=3,5", "seed=1"])
    assert trials == [
        ["fit.models.0.input_taps=[0,5]", "fit.lm.epochs=3", "seed=1"],
        ["fit.models.0.input_taps=[0,5]", "fit.lm.epochs=5", "seed=1"],
        ["fit.models.0.input_taps=[4,9]", "fit.lm.epochs=3", "seed=1"],
        ["fit.models.0.input_taps=[4,9]", "fit.lm.epochs=5", "seed=1"],
    ]


def test_a_bad_override_is_refused_before_any_trial(tiny_repo, monkeypatch):
    def no_trials(*args, **kwargs):
        raise AssertionError("a trial started")

    monkeypatch.setattr(sweep, "execute", no_trials)
    with pytest.raises(ParamsError) as unknown:
        _run(tiny_repo, "typo", ["fit.network.hidden=[2],[3]", "fit.lm.epochz=5"])
    assert "'fit.lm.epochz'" in str(unknown.value) and "unknown key" in str(unknown.value)
    with pytest.raises(ParamsError) as bracket:
        _run(tiny_repo, "typo", ["fit.models[0].input_taps=[1,2]"])
    assert "fit.models.0.input_taps" in str(bracket.value)  # what to write instead
    with pytest.raises(ParamsError) as value:
        _run(tiny_repo, "typo", ["fit.lm.epochs=4,0"])
    assert "typo-001" in str(value.value) and "fit.lm.epochs" in str(value.value)
    assert not (tiny_repo / "sweeps" / "typo").exists()


def test_trials_are_recorded_in_dvc_exp_show_shape(two_sweeps, tiny_repo):
    record = two_sweeps[0]
    dvc = json.loads(DVC_SAMPLE.read_text())
    with_experiments = next(e for e in dvc if e.get("experiments"))
    assert _skeleton(record[0]) == _skeleton(with_experiments)
    assert [r["executor"]["state"] for r in record[0]["experiments"]] == ["success", "success"]
    # the file on disk is the returned record; each trial's params are its own params.yaml
    assert json.loads((tiny_repo / "records" / "first.json").read_text()) == record
    revs = [r["revs"][0] for r in record[0]["experiments"]]
    assert [rev["data"]["params"]["params.yaml"]["data"]["fit"]["network"]["hidden"] for rev in revs] == [
        [2],
        [3],
    ]
    assert {rev["data"]["params"]["params.yaml"]["data"]["seed"] for rev in revs} == {TINY_PARAMS["seed"]}
    for r in record[0]["experiments"]:
        folder = Path(r["executor"]["local"]["root"])
        assert (folder / "models" / "narx" / "model.safetensors").is_file()
        written = sweep_records.dvc_metrics(json.loads((folder / FIT_JSON).read_text()), FIT_JSON)
        assert written == r["revs"][0]["data"]["metrics"][FIT_JSON]["data"]


def test_the_repositorys_outputs_are_untouched_and_reproduced(two_sweeps, tiny_repo):
    baseline = two_sweeps[0][0]["data"]["metrics"][FIT_JSON]["data"]
    assert baseline == sweep_records.dvc_metrics(json.loads((tiny_repo / FIT_JSON).read_text()), FIT_JSON)
    model = tiny_repo / "models" / "narx"
    assert json.loads((model / "config.json").read_text())["architecture"]["hidden"] == [3]
    # trial 001 has hidden [3], the repository's own value: the same params, the same metrics as its fit
    same = two_sweeps[0][0]["experiments"][1]["revs"][0]
    assert same["data"]["params"]["params.yaml"]["data"] == TINY_PARAMS
    assert same["data"]["metrics"][FIT_JSON]["data"] == baseline


def test_the_same_sweep_twice_gives_the_same_metrics(two_sweeps):
    first, again = ([r["revs"][0] for r in s[0]["experiments"]] for s in two_sweeps)
    metrics = [rev["data"]["metrics"][FIT_JSON]["data"] for rev in first]
    assert metrics == [rev["data"]["metrics"][FIT_JSON]["data"] for rev in again]
    assert [rev["rev"] for rev in first] == [rev["rev"] for rev in again]  # the same params files
    # and the two trials differ (a sweep whose trials all gave one answer would not show a swept parameter)
    assert (
        metrics[0]["models"]["narx"]["network"]["parameters"]
        != metrics[1]["models"]["narx"]["network"]["parameters"]
    )


def test_a_trial_that_refuses_its_input_fails_with_its_message(tiny_repo, ray_two_workers):
    with pytest.raises(FlexidError) as failed:
        _run(tiny_repo, "missing", ["fit.models.0.inputs.0.feature=observation.nothing"])
    assert "missing-000" in str(failed.value)
    assert "['observation.nothing'] missing" in str(failed.value)
    record = json.loads((tiny_repo / "records" / "missing.json").read_text())
    (trial,) = record[0]["experiments"]
    assert trial["executor"]["state"] == "failed"
    assert "['observation.nothing'] missing" in trial["revs"][0]["error"]["msg"]


def test_show_reads_a_sweep_record_and_dvc_output_alike(two_sweeps, tiny_repo, capsys):
    from pipeline.cli import main

    dvc_table, dvc_headers = sweep_records.table(sweep_records.load(DVC_SAMPLE))
    assert "fit.models.0.input_taps" in dvc_headers["params"]  # a list of mappings, by index as -S names it
    assert "fit.models.1.input_taps" not in dvc_headers["params"]  # unchanged: not shown
    assert "models.forward.loeo.summary.free_run.network.mean" in dvc_headers["metrics"]
    assert "[5, 10, 15, 25, 45]" in [str(cell) for cell in dvc_table.column("fit.models.0.input_taps")]

    tune_table, tune_headers = sweep_records.table(sweep_records.load(tiny_repo / "records" / "first.json"))
    assert tune_headers["params"] == ["fit.network.hidden"]
    assert tune_headers["metrics"] == ["models.narx.test.network.free_run.mean_fit_percent"]
    assert [str(cell) for cell in tune_table.column("fit.network.hidden")][1:] == ["[2]", "[3]"]

    assert (
        main(["sweep", "show", str(DVC_SAMPLE), str(tiny_repo / "records" / "first.json"), "--format", "csv"])
        == 0
    )
    printed = capsys.readouterr().out
    for name in ("larky-pour", "gusty-tams", "first-000", "first-001"):
        assert name in printed
    with pytest.raises(FlexidError, match="not JSON"):
        sweep_records.load(tiny_repo / "params.yaml")


def test_a_trial_writes_under_its_folder_and_chains_its_stages(default_raw, tmp_path):
    from pipeline.sweep import dvc_stages as sweep_stages

    stages = sweep_stages.load_stages(REPO, default_raw, ["align", "fit"])
    planned = sweep_stages.plan(stages, ["fit", "align"], tmp_path, tmp_path / "params.yaml")
    assert [s.name for s in planned] == ["align", "fit"]  # dvc.yaml's order
    align, fit = (dict(zip(s.args[1::2], s.args[2::2], strict=False)) for s in planned)
    assert align["--dataset"] == "datasets/flexarm"  # the repository's input
    assert align["--out"] == str(tmp_path / "datasets" / "flexarm-aligned")
    assert fit["--aligned"] == str(tmp_path / "datasets" / "flexarm-aligned")  # align's, in this trial
    assert fit["--unaligned"] == "datasets/flexarm"
    assert fit["--models"] == str(tmp_path / "models") and fit["--params"] == str(tmp_path / "params.yaml")
    assert planned[1].args[-2:] == ("--workers", "1")
    # a stage whose command takes no --workers (pipeline.commands) is not given one
    (real,) = sweep_stages.plan(
        sweep_stages.load_stages(REPO, default_raw, ["real"]),
        ["real"],
        tmp_path,
        tmp_path / "params.yaml",
    )
    assert "--workers" not in real.args and real.args[0] == "real"
    with pytest.raises(ParamsError, match="--stages fitt"):
        sweep_stages.load_stages(REPO, default_raw, ["fitt"])
    # ingest reads its raw logs from a params key (${ingest.episodes_dir}): after simulate, the trial's own
    chained = sweep_stages.plan(
        sweep_stages.load_stages(REPO, default_raw, ["simulate", "ingest"]),
        ["simulate", "ingest"],
        tmp_path,
        tmp_path / "params.yaml",
    )
    assert chained[1].overrides == (f"ingest.episodes_dir='{tmp_path / 'datasets' / 'raw'}'",)


def test_the_sweep_chooses_on_the_validation_score_not_the_test_column():
    """Two experiments where validation and test disagree: gusty-tams has the lower validation score
    (loeo.validation.mean), larky-pour the lower test error; `chosen_on_validation` names gusty-tams.
    One that ranked by loeo.summary (the test folds) would name larky-pour; the experiments without the key
    are named as not comparable."""
    entries = json.loads(DVC_SAMPLE.read_text())
    for rev in entries[1]["experiments"]:
        for state in rev["revs"]:
            models = state["data"]["metrics"]["reports/metrics/fit.json"]["data"]["models"]
            score = {"larky-pour": 2.0, "gusty-tams": 1.5}.get(state["name"])
            if score is not None:
                models["forward"]["loeo"]["validation"] = {"mean": score}
    lines = sweep_records.chosen_on_validation(sweep_records.load("sample", json.dumps(entries)))
    forward = next(line for line in lines if line.startswith("forward:"))
    assert "lowest validation error 1.5" in forward and "in gusty-tams" in forward
    assert "not comparable" in forward and "larky-pour" not in forward.split(";")[0].split(" in ")[-1]
