"""The command line explains itself and refuses bad input with a clear message and a non-zero exit."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

from pipeline import __version__
from pipeline.cli import build_parser, main
from pipeline.commands import STAGES
from tests.cli_helpers import run_stage


@pytest.mark.parametrize(
    "argv", [["--help"], ["simulate", "--help"], ["bench", "--help"], ["bench", "simulate", "--help"]]
)
def test_help(argv, capsys):
    with pytest.raises(SystemExit) as caught:
        build_parser().parse_args(argv)
    assert caught.value.code == 0
    out = capsys.readouterr().out
    assert "usage: flexid" in out
    assert len(out.splitlines()) > 5


def test_version():
    proc = subprocess.run(
        [sys.executable, "-m", "pipeline.cli", "--version"], capture_output=True, text=True, check=True
    )
    assert proc.stdout.strip() == f"flexid {__version__}"


def test_console_script_is_installed():
    script = Path(sys.executable).parent / "flexid"  # the venv's console script, active or not
    proc = subprocess.run([str(script), "--help"], capture_output=True, text=True, check=False)
    assert proc.returncode == 0 and "simulate" in proc.stdout


def test_seed_table1_is_refused_on_the_command_line(tmp_path, repo_root, capsys):
    params = tmp_path / "params.yaml"
    params.write_text(
        (repo_root / "params.yaml").read_text().replace("rig_preset: sane", "rig_preset: seed_table1")
    )
    code = main(
        [
            "simulate",
            "--params",
            str(params),
            "--out",
            str(tmp_path / "raw"),
            "--metrics",
            str(tmp_path / "m.json"),
            "--plots",
            str(tmp_path / "p"),
        ]
    )
    err = capsys.readouterr().err
    assert code == 2
    assert "the arm collapses" in err and "drive_stiffness_nm_per_rad[1]" in err
    assert not (tmp_path / "raw").exists()


def test_bench_ingest_readers_count_the_same_messages(repo_root):
    from pipeline.bench import ingest as bench_ingest
    from tests.ingest_helpers import real

    started = time.perf_counter()
    rows = bench_ingest.ros1_rows(
        real("ros1_tiago", "arm_jointstate.bag"), "/arm_right_controller/state", "actual.positions", repeat=1
    )
    wall_s = time.perf_counter() - started
    assert [r["messages"] for r in rows] == [2206, 2206, 2206]
    # each row is one timed pass in seconds (not ms, not a rate): together they fit in the call's wall time
    assert all(r["s"] > 0 for r in rows) and sum(r["s"] for r in rows) <= wall_s


def test_bench_fit_lm_against_adam_prints_ratios(capsys):
    from pipeline.bench import fit as bench_fit

    result = bench_fit.main(None, 1.0, [6], [0])
    out = capsys.readouterr().out
    assert "Adam / LM" in out and "synthetic" in out
    assert result["lm"][-1][1] < result["lm"][0][1] and result["adam"][-1][1] < result["adam"][0][1]


def test_bench_teleop_prints_the_overhead_ratio_and_writes_it(capsys, tmp_path):
    from pipeline.bench import teleop as bench_teleop

    result = bench_teleop.main(steps=100, model_dir=None, out_dir=tmp_path)
    out = capsys.readouterr().out
    assert "aba calls" in out and "ms per tick" in out
    assert result["aba_calls_per_s"] > result["env_steps_per_s"] > 0
    written = json.loads((tmp_path / "teleop.json").read_text())
    assert written["results"]["control_period_ms"] == 2.0 and written["machine"]["cores"] >= 1


@pytest.mark.parametrize(
    "stage", ["simulate", "ingest", "align", "fit", "teleop-sim", "fit-delay", "finetune"]
)
def test_every_stage_takes_its_params_and_metrics(stage):
    args = build_parser().parse_args([stage, "--params", "p.yaml", "--metrics", "m.json"])
    assert str(args.params) == "p.yaml" and str(args.metrics) == "m.json" and callable(args.func)


def test_outputs_do_not_depend_on_the_interpreter_hash_seed(tmp_path, repo_root):
    """lerobot orders meta/stats.json by a set; the CLI pins the hash seed so the bytes repeat."""
    import os

    script = Path(sys.executable).parent / "flexid"
    raw = tmp_path / "raw"
    params = repo_root / "params.smoke.yaml"
    run_stage(
        "simulate",
        params,
        command=[str(script)],
        check=True,
        out=raw,
        metrics=tmp_path / "s.json",
        plots=tmp_path / "p",
    )
    import yaml

    from pipeline.params import load_raw

    merged = load_raw(params)  # the smoke overlay over params.yaml
    merged["ingest"]["episodes_dir"] = str(raw)
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(merged, sort_keys=False))
    outputs = []
    for hash_seed in ("1", "2"):
        out = tmp_path / f"ds{hash_seed}"
        env = {**os.environ, "PYTHONHASHSEED": hash_seed, "HF_HUB_OFFLINE": "1"}
        subprocess.run(
            [
                str(script),
                "ingest",
                "--params",
                str(tmp_path / "params.yaml"),
                "--out",
                str(out),
                "--metrics",
                str(tmp_path / f"i{hash_seed}.json"),
            ],
            check=True,
            capture_output=True,
            env=env,
        )
        outputs.append((out / "meta" / "stats.json").read_bytes())
    assert outputs[0] == outputs[1]


def _declared():
    from pipeline.bench import BENCH
    from pipeline.commands import STAGES
    from pipeline.sweep import SWEEP

    return [(c.name, c) for c in STAGES] + [
        (f"{g.name} {c.name}", c) for g in (BENCH, SWEEP) for c in g.commands
    ]


@pytest.mark.parametrize("name,command", _declared(), ids=[name for name, _ in _declared()])
def test_each_declared_command_fits_the_function_it_calls(name, command):
    """The keywords the CLI passes (pipeline.commands' convention) are the called function's parameters,
    and every parameter without a default is passed: a stage whose run() is renamed or reordered fails here,
    not on a user's command line."""
    import inspect

    from pipeline.cli import _function

    passed = {arg.target for arg in command.args if arg.instead is None}
    passed |= {"params"} if command.params else set()
    passed |= {"metrics_path"} if command.metrics else set()
    passed |= {"workers"} if command.workers else set()
    passed |= {"run_stage"} if command.runs_stages else set()
    signature = inspect.signature(_function(command.call))
    assert passed <= set(signature.parameters), (name, passed - set(signature.parameters))
    required = {p.name for p in signature.parameters.values() if p.default is inspect.Parameter.empty}
    assert required <= passed, (name, required - passed)
    for arg in command.args:
        if arg.instead is not None:
            assert callable(_function(arg.instead))


def test_ingest_keys_prints_the_table_instead_of_running(capsys, tmp_path):
    from pipeline.sources.keys import stream_keys_table

    # a --params that does not exist: --keys never reads it
    assert main(["ingest", "--params", str(tmp_path / "none.yaml"), "--keys"]) == 0
    assert capsys.readouterr().out == stream_keys_table() + "\n"
    assert main(["ingest", "--params", str(tmp_path / "none.yaml")]) == 2  # without it, the stage runs
    assert "parameter file not found" in capsys.readouterr().err


@pytest.mark.parametrize("name,command", _declared(), ids=[name for name, _ in _declared()])
def test_each_command_explains_itself(name, command, capsys, monkeypatch):
    """`flexid <command> --help` prints the declared description and every argument with its help."""
    monkeypatch.setenv("COLUMNS", "100000")  # argparse wraps at hyphens too: one line per paragraph
    with pytest.raises(SystemExit) as caught:
        build_parser().parse_args([*name.split(), "--help"])
    assert caught.value.code == 0
    out = " ".join(capsys.readouterr().out.split())  # argparse wraps the text
    assert " ".join(command.description.split()) in out
    for arg in command.args:
        assert arg.flag in out and " ".join(arg.help.split()) in out


def test_bench_startup_times_the_tree_it_is_given_not_the_working_one(tmp_path):
    """`python -m` puts the working directory first on the path, before PYTHONPATH: a bench that ran an
    exported revision from this checkout's folder would time this checkout twice (the first try did)."""
    from pipeline.bench import startup
    from pipeline.errors import FlexidError

    (tmp_path / "pipeline").mkdir()
    (tmp_path / "pipeline" / "__init__.py").write_text("")
    (tmp_path / "pipeline" / "cli.py").write_text("import sys\nsys.exit('the exported tree ran')\n")
    with pytest.raises(FlexidError, match="the exported tree ran"):
        startup.timed([sys.executable, "-m", "pipeline.cli", "--help"], tmp_path)
    wall_s, cpu_s = startup.timed([sys.executable, "-m", "pipeline.cli", "--help"], startup.REPO)
    assert wall_s > 0 and cpu_s > 0


@pytest.mark.parametrize("stage", [c.name for c in STAGES if c.params is not None and c.name != "publish"])
def test_a_params_file_without_the_stage_s_section_is_refused_by_name(stage, tmp_path, monkeypatch, capsys):
    """review27: a params file of one's own with an ingest section only (the README's DaISy mapping), given
    to another stage: a one-line refusal naming the missing section, not a traceback (fit and export
    raised AttributeError in the CLI's output check, before the stage's own refusal)."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "own.yaml").write_text(
        "ingest:\n  fps: 10\n  episodes_dir: nowhere\n  streams:\n"
        "    - {feature: action, file: a.csv, format: csv, columns: [u], rate_hz: 10}\n"
    )
    assert main([stage, "--params", "own.yaml"]) == 2
    error = capsys.readouterr().err
    assert error.startswith(f"flexid {stage}: error: ") and "Traceback" not in error
    if stage != "ingest":
        assert "section is missing" in error
