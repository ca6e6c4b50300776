"""The export stage on the smoke rig: every model round-trips through ONNX and torch.export, the metadata
follows its schema, a tampered file and a perturbed model are refused, and an artifact runs in a process
where `import pipeline` fails."""

from __future__ import annotations

import dataclasses
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from pipeline import manifest
from pipeline.artifacts import closed_loop, gate, modules, writer
from pipeline.artifacts import metadata as meta
from pipeline.artifacts.held_back import held_back_rows
from pipeline.artifacts.standalone import Artifact, ArtifactError, verify
from pipeline.errors import FlexidError
from pipeline.fsutil import MARKER, OutputError
from pipeline.nn import delay_correction, delay_rnn
from pipeline.nn import export as nn_export
from pipeline.stages import align, export, finetune, fit, fit_delay, ingest, simulate

pytestmark = pytest.mark.slow

MODELS = ("forward", "inverse", "delay_rnn", "dqn")
BACKENDS = ("onnxruntime", "torch")


@pytest.fixture(scope="module")
def exported(tmp_path_factory, smoke_params):
    root = tmp_path_factory.mktemp("export")
    simulate.run(smoke_params, root / "raw", root / "s.json", root / "p")
    params = smoke_params.model_copy(
        update={
            "ingest": smoke_params.ingest.model_copy(update={"episodes_dir": str(root / "raw")}),
            "fit": smoke_params.fit.model_copy(
                update={"compare_unaligned": False, "compare_static": False, "compare_seed_network": False}
            ),
        }
    )
    ingest.run(params, root / "ds", root / "i.json")
    align.run(params, root / "ds", root / "aligned", root / "a.json", root / "p")
    fit.run(params, root / "aligned", root / "ds", root / "models", root / "f.json", root / "p")
    fit_delay.run(params, root / "models", root / "d.json")
    finetune.run(params, root / "models", root / "ft.json", root / "p", root / "models" / "delay_rnn")
    metrics = export.run(params, root / "models", root / "aligned", root / "export", root / "export.json")
    return root, params, metrics


def _inputs(folder: Path) -> dict[str, np.ndarray]:
    examples = np.load(folder / "examples.npz")
    return {k.removeprefix("input."): examples[k] for k in examples.files if k.startswith("input.")}


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("name", ["forward", "inverse"])
def test_feedforward_round_trip(exported, name, backend):
    root, params, _ = exported
    artifact = Artifact(root / "export" / name, backend)
    net, _ = nn_export.load(root / "models" / name)
    x = _inputs(root / "export" / name)["inputs"]
    # also rows far from the examples: the scaling must be inside the graph, not only near the training range
    x = np.vstack([x, x * 1.5 - 0.1])
    expected = nn_export.predict(net, x).numpy()
    got = artifact.run(inputs=x)["outputs"]
    assert got.dtype == np.float64 and got.shape == expected.shape
    tolerance = (
        params.export.tolerance.inverse_rad if name == "inverse" else params.export.tolerance.forward_m
    )
    np.testing.assert_allclose(got, expected, rtol=0, atol=tolerance)


def test_artifacts_do_not_depend_on_where_the_checkout_lives(exported):
    """The exporters record Python stack traces with absolute paths; an artifact must not carry them (its
    bytes, and DVC's hash, would change with the clone's folder), nor the git commit."""
    root, _, _ = exported
    checkout = str(Path(__file__).resolve().parents[1]).encode()
    for name in ("forward", "inverse", "delay_rnn"):
        folder = root / "export" / name
        for file in ("model.onnx", "metadata.json"):
            assert checkout not in (folder / file).read_bytes(), f"{name}/{file} names {checkout!r}"
        assert "git_commit" not in json.loads((folder / "metadata.json").read_text())["code"]


@pytest.mark.parametrize("backend", BACKENDS)
def test_delay_gru_round_trip_with_explicit_state(exported, backend):
    from pipeline.delay import baselines

    root, params, _ = exported
    artifact = Artifact(root / "export" / "delay_rnn", backend)
    model, config = delay_rnn.load(root / "models" / "delay_rnn")
    base = config["architecture"]["base"]
    test = fit_delay.build_sessions(params).test
    x, b, _, _ = delay_correction.gru_inputs(
        test[:1], baselines.Choice(base["name"], tuple(base["params"].items()))
    )
    steps = x[0, :: delay_rnn.STEP_TICKS][:60]
    base_s = np.nan_to_num(b[0, :: delay_rnn.STEP_TICKS][:60], nan=0.1)
    with torch.no_grad():
        expected, _ = model(torch.from_numpy(steps[None]))
    # the runtime's loop: zeros at the episode's start, one call per GRU step, the state carried by hand
    hidden = np.zeros((1, 1, config["architecture"]["hidden"]), np.float32)
    got, delays = [], []
    for t in range(len(steps)):
        out = artifact.run(features=steps[t : t + 1], base_s=base_s[t : t + 1], hidden=hidden)
        hidden = out["next_hidden"]
        got.append(float(out["correction"][0]))
        delays.append(float(out["delay_s"][0]))
    np.testing.assert_allclose(got, expected.numpy()[0], rtol=0, atol=params.export.tolerance.hidden)
    np.testing.assert_allclose(
        delays, base_s * (1 + expected.numpy()[0]), rtol=0, atol=params.export.tolerance.delay_s
    )
    # the state matters: the same features from a non-zero state give a different correction
    moved = artifact.run(features=steps[:1], base_s=base_s[:1], hidden=np.full_like(hidden, 0.5))
    fresh = artifact.run(features=steps[:1], base_s=base_s[:1], hidden=np.zeros_like(hidden))
    assert abs(float(moved["correction"][0] - fresh["correction"][0])) > 100 * params.export.tolerance.hidden


@pytest.mark.parametrize("backend", BACKENDS)
def test_dqn_round_trip_and_returns_on_the_same_seeds(exported, backend):
    """The trained DQN from models/dqn: the artifact gives the in-memory network's Q values, greedy action and
    gated correction, and, run in its environment on the same seeds, the same return."""
    from pipeline.rl import train
    from pipeline.rl.dqn import BranchingDuelingQNet
    from pipeline.rl.estimator import load_delay_estimator

    root, params, metrics = exported
    config = json.loads((root / "models" / "dqn" / "config.json").read_text())
    a = config["architecture"]
    net = BranchingDuelingQNet(a["obs_dim"], a["branches"], len(a["levels_nm"]), tuple(a["hidden"]))
    net.load_state_dict(load_file(str(root / "models" / "dqn" / "model.safetensors")))
    artifact = Artifact(root / "export" / "dqn", backend)
    gate_nm = config["gate_nm"]
    # observations far from the examples too, and corrections near the gate: the clip must be in the graph
    obs = _inputs(root / "export" / "dqn")["observation"]
    obs = np.vstack([obs, 3.0 * obs + 0.5])
    with torch.no_grad():
        q = net(torch.from_numpy(obs)).numpy()
    # corrections across the gate, and at the gate on the side each greedy level pushes (whichever way the
    # trained policy leans), so the clip binds
    greedy_levels = np.asarray(a["levels_nm"])[q.argmax(-1)]
    correction = np.tile(np.linspace(-gate_nm, gate_nm, a["branches"]), (len(obs), 1))
    correction = np.where(greedy_levels != 0, np.sign(greedy_levels) * gate_nm, correction)
    out = artifact.run(observation=obs, correction_nm=correction)
    np.testing.assert_allclose(out["q_values"], q, rtol=0, atol=params.export.dqn.q_values)
    np.testing.assert_array_equal(out["action_index"], q.argmax(-1))
    levels = np.asarray(a["levels_nm"])[q.argmax(-1)]
    np.testing.assert_allclose(
        out["next_correction_nm"], np.clip(correction + levels, -gate_nm, gate_nm), rtol=0, atol=1e-12
    )
    assert (
        np.abs(out["next_correction_nm"]).max() <= gate_nm and (np.abs(correction + levels) > gate_nm).any()
    )

    estimator = load_delay_estimator(root / "models" / "delay_rnn")
    ft = params.finetune

    def make_env():
        env = train.make_env(ft, estimator, ft.eval_duration_s, controller="flexid")
        env.config = dataclasses.replace(env.config, regime="constant", task="hold")
        return env

    def in_memory(o):
        with torch.no_grad():
            return net(torch.from_numpy(o[None]))[0].argmax(-1).numpy()

    def exported_policy(o):
        c = o[None, -a["branches"] :] * gate_nm
        return artifact.run(observation=o[None], correction_nm=c)["action_index"][0]

    seeds = [5, 6]  # not the stage's export.dqn seeds: a second draw
    expected = gate.episode_returns(make_env, in_memory, seeds)
    assert gate.episode_returns(make_env, exported_policy, seeds) == expected
    # the check can fail: a policy that always holds the correction (the zero increment) scores differently
    zero = int(np.flatnonzero(np.asarray(a["levels_nm"]) == 0.0)[0])
    held = gate.episode_returns(make_env, lambda o: np.full(a["branches"], zero), seeds)
    assert max(abs(x - y) for x, y in zip(held, expected, strict=True)) > 1e-6
    # the stage's own check, on its regime and seeds, is in the metrics
    dqn = metrics["models"]["dqn"]
    assert dqn["returns"]["in_memory"] == dqn["returns"]["onnxruntime"] == dqn["returns"]["torch_export"]
    assert dqn["environment"]["regime"] == params.export.dqn.regime


def test_metadata_follows_its_schema(exported):
    root, params, _ = exported
    schema = json.loads((root / "export" / export.SCHEMA_FILE).read_text())
    assert schema == meta.schema()
    for name in MODELS:
        folder = root / "export" / name
        raw = json.loads((folder / "metadata.json").read_text())
        data = meta.ArtifactMetadata.model_validate(raw)
        assert set(schema["required"]) <= set(raw)
        assert data.validation.passed and all(c.passed for c in data.validation.checks)
        assert all(t.unit for t in [*data.inputs, *data.outputs])
        assert data.files == {
            n: writer.sha256_file(folder / n) for n in ("model.onnx", "model.pt2", "examples.npz")
        }
        assert len(data.code.source_sha256) == 64 and data.params["seed"] == params.seed
        if name == "delay_rnn":  # trained on episodes fit-delay generates from params: no dataset file
            assert data.training.dataset_sha256 is None and data.params["fit_delay"] is not None
        elif name == "dqn":  # trained in the simulated teleop loop: no dataset file either
            assert data.training.dataset_sha256 is None and data.params["finetune"] is not None
        else:
            assert data.training.dataset_sha256 == nn_export.dataset_hash(root / "aligned")
    inverse = meta.ArtifactMetadata.model_validate_json((root / "export/inverse/metadata.json").read_text())
    config = json.loads((root / "models/inverse/config.json").read_text())
    assert inverse.assumptions["lead_s"] == config["delays_s"]["observation.tip_position"]
    assert inverse.assumptions["taps_frames"] == config["architecture"]["taps"]
    assert inverse.inputs[0].unit == "m" and inverse.outputs[0].unit == "rad"
    assert inverse.control_period_s == pytest.approx(1 / params.simulate.sensors.encoder_rate_hz)
    gru = meta.ArtifactMetadata.model_validate_json((root / "export/delay_rnn/metadata.json").read_text())
    assert gru.state == {"next_hidden": "hidden"} and gru.control_period_s == 0.002
    # the schema refuses what a runtime could not use: a missing unit, an unknown dtype, an unknown key
    for broken in (
        {**raw, "inputs": [{k: v for k, v in raw["inputs"][0].items() if k != "unit"}]},
        {**raw, "outputs": [{**raw["outputs"][0], "dtype": "float16"}]},
        {**raw, "surprise": 1},
        {k: v for k, v in raw.items() if k != "training"},
    ):
        with pytest.raises(ValueError):
            meta.ArtifactMetadata.model_validate(broken)


@pytest.mark.parametrize("victim", ["model.onnx", "model.pt2", "examples.npz", "metadata.json"])
def test_tampered_file_is_refused(exported, tmp_path, victim):
    root, _, _ = exported
    folder = tmp_path / "inverse"
    shutil.copytree(root / "export" / "inverse", folder)
    verify(folder)  # the untouched copy verifies
    blob = bytearray((folder / victim).read_bytes())
    blob[len(blob) // 2] ^= 0x01
    (folder / victim).write_bytes(bytes(blob))
    with pytest.raises(ArtifactError, match=victim.replace(".", r"\.")):
        Artifact(folder, "onnxruntime")


def test_checksums_cover_every_file(exported, tmp_path):
    root, _, _ = exported
    folder = tmp_path / "forward"
    shutil.copytree(root / "export" / "forward", folder)
    (folder / "model.onnx").unlink()
    with pytest.raises(ArtifactError, match="missing"):
        verify(folder)
    check = subprocess.run(
        ["sha256sum", "-c", "SHA256SUMS"], cwd=root / "export" / "forward", capture_output=True, text=True
    )
    assert check.returncode == 0, check.stdout + check.stderr


@pytest.mark.parametrize("backend", BACKENDS)
def test_artifact_runs_in_a_process_without_pipeline(exported, backend, tmp_path):
    root, _, _ = exported
    runtime = tmp_path / "flexid_artifact.py"
    shutil.copy(root / "export" / export.RUNTIME_FILE, runtime)
    folders = [str(root / "export" / name) for name in MODELS]
    # -I: no PYTHONPATH, no user site; and `import pipeline` is made to fail outright
    code = (
        "import json, runpy, sys; sys.modules['pipeline'] = None; "
        f"runtime = runpy.run_path({str(runtime)!r}); "
        f"print(json.dumps([runtime['self_test'](f, {backend!r}) for f in {folders!r}]))"
    )
    proc = subprocess.run(
        [sys.executable, "-I", "-c", code], capture_output=True, text=True, timeout=300, cwd=tmp_path
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    reports = json.loads(proc.stdout.strip().splitlines()[-1])
    assert [r["artifact"] for r in reports] == list(MODELS)
    for report in reports:
        assert report["ok"] and not report["pipeline_imported"] and report["rows"] > 0, report
        assert report["backend"] == backend
    # the script's own command line, as a user runs it, exits 0 on a good artifact
    cli = subprocess.run(
        [sys.executable, "-I", str(runtime), folders[1], "--backend", backend],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
    )
    assert cli.returncode == 0 and json.loads(cli.stdout)["ok"], cli.stderr[-2000:]


def _perturb_output_offset(folder: Path, joint: int, offset_rad: float) -> None:
    """Shift one output of a saved model by a constant (its output scaler's mean): the command is off by
    offset_rad."""
    state = load_file(str(folder / "model.safetensors"))
    state["y_scaler.mean"] = state["y_scaler.mean"].clone()
    state["y_scaler.mean"][joint] += offset_rad
    save_file(state, str(folder / "model.safetensors"))


def test_perturbed_inverse_model_is_refused_by_the_closed_loop(exported, tmp_path):
    root, params, metrics = exported
    models = tmp_path / "models"
    # fit names models freely: the inverse model under another name is still the one the closed loop drives
    # (its role is read from its features, desired tip → commands)
    shutil.copytree(root / "models" / "inverse", models / "ik_net")
    config = json.loads((models / "ik_net" / "config.json").read_text())
    (models / "ik_net" / "config.json").write_text(json.dumps({**config, "name": "ik_net", "kind": "ik_net"}))
    # 80 mrad on the base yaw swings the circle sideways by about 80 mrad × 0.45 m ≈ 36 mm: over the smoke
    # params' 20 mm centre threshold, which the unperturbed model meets (about 6 mm)
    _perturb_output_offset(models / "ik_net", 0, 0.08)
    manifest.write(
        models / "ik_net"
    )  # as if fit had written this model: the closed loop, not the manifest, refuses
    only_inverse = params.model_copy(
        update={"export": params.export.model_copy(update={"models": ["ik_net"]})}
    )
    out = tmp_path / "export"
    with pytest.raises(gate.GateError) as refused:
        export.run(only_inverse, models, root / "aligned", out, tmp_path / "export.json")
    message = str(refused.value)
    assert "ik_net is not exported" in message and "closed_loop.centre_error" in message and "by " in message
    assert not out.exists() and not (tmp_path / "export.json").exists()
    # the unperturbed model passed the same check with room to spare
    passed = metrics["closed_loop"]["inverse_model"]["centre_error_mm"]
    assert passed < params.export.closed_loop.centre_error_max_mm


def test_numerical_gate_refuses_an_export_that_differs(exported):
    root, params, _ = exported
    exportable = modules.feedforward(root / "models" / "forward", "forward")
    x = _inputs(root / "export" / "forward")["inputs"]
    exact = gate.program_runner(writer.torch_program(exportable))

    def off_by_10_um(*arrays):  # a runtime whose output is 10 µm off: ten times the 1 µm tolerance
        return [a + 1e-5 for a in exact(*arrays)]

    checks, _ = gate.agreement(
        exportable,
        {"exact": exact, "shifted": off_by_10_um},
        [x],
        {"outputs": params.export.tolerance.forward_m},
        "rows",
    )
    assert [c.passed for c in checks] == [True, False]
    with pytest.raises(gate.GateError, match=r"shifted\.outputs\.max_abs_error: 1e-05 m > threshold 1e-06 m"):
        gate.require("forward", checks)


def test_closed_loop_table_in_the_metrics(exported):
    _, params, metrics = exported
    table = metrics["closed_loop"]
    for row in ("inverse_model", "rigid_ik"):
        entry = table[row]
        assert entry["frames"] > 100
        assert entry["radius_error_mm"] == pytest.approx(
            abs(entry["radius_m"] - params.simulate.circle.radius_m) * 1e3, abs=2e-3
        )
    # rigid IK on the flexible arm sags and lags: its path is measurably off the circle, the model's less so
    assert table["rigid_ik"]["rms_path_error_mm"] > 2.0
    assert table["inverse_model"]["rms_path_error_mm"] < table["rigid_ik"]["rms_path_error_mm"]
    assert table["seed_table4"]["inverse_model"]["radius_error_mm"] == 1.0


@pytest.mark.parametrize("name", ["forward", "inverse"])
def test_held_back_rows_are_the_rows_fit_tested_on(exported, name):
    """The gate's rows are fit's test rows: the in-memory network scores exactly fit's recorded test error on
    them, and for a split by episode they come from the test episodes only."""
    from pipeline.evaluation import scoring as evaluation
    from pipeline.nn import spec as specs

    root, _, _ = exported
    folder = root / "models" / name
    net, config = nn_export.load(folder)
    rows, source = held_back_rows(root / "aligned", config, folder)
    split = config["split"]
    assert len(rows.x) == split["rows"]["test"] > 0
    if split["scheme"] == "episode":
        assert set(rows.episode.tolist()) == set(split["episodes"]["test"])
        assert not set(rows.episode.tolist()) & set(split["episodes"]["train"])
        assert "test episodes" in source
    spec = specs.from_config(config)
    mine = evaluation.headline(evaluation.scores(spec, rows.y, nn_export.predict(net, rows.x).numpy()))
    recorded = evaluation.headline(
        json.loads((folder / "metrics.json").read_text())["test"]["network"]["one_step"]
    )
    # another row set (one row more or less, a training row) moves an RMS over a few hundred rows by far more
    assert mine == pytest.approx(recorded, rel=1e-9)


def test_held_back_rows_refuse_a_split_that_does_not_rebuild(exported, tmp_path):
    root, _, _ = exported
    config = json.loads((root / "models" / "forward" / "config.json").read_text())
    split = config["split"]
    wrong = {**config, "split": {**split, "rows": {**split["rows"], "test": split["rows"]["test"] + 1}}}
    with pytest.raises(FlexidError, match=r"split\.rows\.test is \d+ but"):
        held_back_rows(root / "aligned", wrong, tmp_path)
    with pytest.raises(FlexidError, match="no split recorded"):
        held_back_rows(root / "aligned", {k: v for k, v in config.items() if k != "split"}, tmp_path)


def test_export_output_carries_its_marker_and_a_foreign_folder_is_refused(exported, tmp_path):
    root, params, _ = exported
    marker = json.loads((root / "export" / MARKER).read_text())
    assert marker["stage"] == "export"
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("not a flexid output")
    # refused before any work (no model is gated) and left as it was
    with pytest.raises(OutputError, match="not a flexid output"):
        export.run(params, tmp_path / "no-models", root / "aligned", foreign, tmp_path / "export.json")
    assert (foreign / "notes.txt").read_text() == "not a flexid output"
    assert not (tmp_path / "export.json").exists()


def test_circle_fit_recovers_a_noisy_partial_circle():
    rng = np.random.default_rng(3)
    phase = np.concatenate([rng.uniform(0, 2 * np.pi, 400), np.full(300, 0.3)])  # a dwell, as a lagging arm
    noise_m = 1e-3
    yz = np.column_stack([0.01 + 0.15 * np.cos(phase), 0.8 + 0.15 * np.sin(phase)])
    yz += noise_m * rng.standard_normal(yz.shape)
    circle = closed_loop.fit_circle(yz)
    # the geometric fit's error is of order noise / sqrt(n) (≈ 0.04 mm); 0.3 mm is a wide margin
    assert circle.radius_m == pytest.approx(0.15, abs=3e-4)
    assert np.hypot(circle.centre_yz_m[0] - 0.01, circle.centre_yz_m[1] - 0.8) < 3e-4


class _BranchingQ(torch.nn.Module):
    """The shape the finetune stage's network has: observation (batch, n) → Q values (batch, branches, levels)."""

    def __init__(self, n_obs: int, branches: int, levels: int, dtype=torch.float32):
        super().__init__()
        self.body = torch.nn.Sequential(torch.nn.Linear(n_obs, 32, dtype=dtype), torch.nn.ReLU())
        self.heads = torch.nn.Linear(32, branches * levels, dtype=dtype)
        self.branches, self.levels = branches, levels

    def forward(self, obs):
        return self.heads(self.body(obs)).reshape(-1, self.branches, self.levels)


def _runners(exportable):
    return {
        "onnxruntime": gate.onnx_runner(writer.onnx_model(exportable, 20)),
        "torch_export": gate.program_runner(writer.torch_program(exportable)),
    }


def test_q_policy_returns_match_in_the_environment():
    from pipeline.sim.teleop import TORQUE_LEVELS_NM, TeleopConfig, TeleopEnv

    torch.manual_seed(0)
    env = TeleopEnv(TeleopConfig(task="hold", regime="variable", duration_s=0.2))
    n_obs, branches = env.observation_space.shape[0], len(env.action_space.nvec)
    net = _BranchingQ(n_obs, branches, len(TORQUE_LEVELS_NM))
    exportable = modules.q_policy(net, "dqn", n_obs, branches, TORQUE_LEVELS_NM.tolist(), gate_nm=2.0)
    runners = _runners(exportable)

    def policy(run):
        return lambda obs: run(obs[None].astype(np.float32))[1][0]

    def in_memory(obs):
        return gate.in_memory(exportable, [obs[None]])[1][0]

    checks, results = gate.return_agreement(
        lambda: TeleopEnv(TeleopConfig(task="hold", regime="variable", duration_s=0.2)),
        {k: policy(r) for k, r in runners.items()},
        in_memory,
        seeds=[0, 1],
        tolerance=1e-9,
    )
    assert all(c.passed for c in checks), checks
    # the returns are a real signal: a policy that always pushes +0.5 N·m on every joint scores differently
    pushing = gate.episode_returns(
        lambda: TeleopEnv(TeleopConfig(task="hold", regime="variable", duration_s=0.2)),
        lambda obs: np.full(branches, len(TORQUE_LEVELS_NM) - 1),
        [0],
    )
    assert abs(pushing[0] - results["in_memory"][0]) > 1e-6


def test_q_policy_increment_gate_in_the_graph():
    torch.manual_seed(1)
    n_obs, branches, levels = 25, 7, (-0.5, -0.25, 0.0, 0.25, 0.5)
    net = _BranchingQ(n_obs, branches, len(levels), torch.float64)
    exportable = modules.q_policy(
        net, "dqn", n_obs, branches, levels, gate_nm=2.0, incremental=True, dtype="float64"
    )
    assert exportable.state == {"next_correction_nm": "correction_nm"}
    rng = np.random.default_rng(1)
    obs = rng.normal(size=(64, n_obs))
    previous = rng.uniform(-2.0, 2.0, size=(64, branches))
    previous[:8] = 2.0  # at the gate already: a positive increment must not pass it
    checks, (q, index, correction) = gate.agreement(
        exportable,
        _runners(exportable),
        [obs, previous],
        {"q_values": 1e-12, "action_index": 0, "next_correction_nm": 1e-12},
        "random observations",
    )
    assert all(c.passed for c in checks), checks
    np.testing.assert_array_equal(index, q.argmax(-1))
    expected = np.clip(previous + np.asarray(levels)[index], -2.0, 2.0)
    np.testing.assert_allclose(correction, expected, rtol=0, atol=1e-12)
    assert np.max(np.abs(correction)) <= 2.0
    assert np.any((previous[:8] + np.asarray(levels)[index[:8]]) > 2.0)  # the clip was exercised
