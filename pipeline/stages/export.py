"""Stage `export`: the fitted models as validated artifacts a controller loads without flexid.

For each model in `export.models`: build the exportable module (`pipeline.artifacts.modules`), export it as
ONNX and as a `torch.export` program, run the gate (numerical agreement on held-back data; for the inverse
model also the seed's Table 4 closed loop on the simulated arm), and only when every model passes, write
`models/export/<model>/` (and the metrics). A failed check stops the stage and names it and by how much.
"""

from __future__ import annotations

import json
import logging
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.artifacts import closed_loop, gate, modules, writer
from pipeline.artifacts import metadata as meta
from pipeline.artifacts.standalone import ArtifactError, verify
from pipeline.errors import FlexidError, ParamsError
from pipeline.evaluation import splits as data
from pipeline.fsutil import atomic_dir, check_output, write_json
from pipeline.lerobot_io import reader
from pipeline.nn import export as nn_export
from pipeline.nn import spec as specs
from pipeline.params import Params, load_params

log = logging.getLogger("flexid.export")

TOLERANCE_KEY = {"m": "forward_m", "rad": "inverse_rad"}  # by output unit
STAGE = "export"
RUNTIME_FILE = "flexid_artifact.py"
SCHEMA_FILE = "metadata.schema.json"


def _spread(n: int, k: int) -> np.ndarray:
    """k indices spread evenly over range(n) (all of them if k ≥ n): a deterministic subsample."""
    return np.arange(n) if k >= n else np.unique(np.linspace(0, n - 1, k).round().astype(int))


def _check_dataset(dataset_dir: Path, config: dict, folder: Path) -> None:
    expected = config.get("dataset", {}).get("sha256")
    actual = nn_export.dataset_hash(dataset_dir)
    if expected != actual:
        raise FlexidError(
            f"{folder}/config.json: dataset.sha256 {str(expected)[:12]}… is not the hash of {dataset_dir} "
            f"({actual[:12]}…): the held-back rows would not be the ones the model never saw; re-run fit"
        )


def held_back_rows(dataset_dir: Path, config: dict, folder: Path) -> tuple[specs.Rows, str]:
    """The test rows of the model's own split, rebuilt from its config.json as the fit stage built them.

    Rows: `pipeline.nn.spec.rows` of the model's specification (`spec.from_config`: features, channels,
    input and output taps; a row is kept only where its target and every tapped frame are valid). Test rows:
    for a split by episode, every row of `split.episodes.test`; for contiguous blocks, `data.blocks` with
    the recorded fractions and the model's memory as the gap; for the frame-random split, `data.random_frames`
    with the recorded seed. The count must equal `split.rows.test`, or the rows are not the ones fit held back."""
    from pipeline.stages import fit as fit_stage

    _check_dataset(dataset_dir, config, folder)
    split = config.get("split")
    if not split or "scheme" not in split:
        raise FlexidError(f"{folder}/config.json: no split recorded; cannot tell which rows were held back")
    try:
        spec = specs.from_config(config)
    except KeyError as error:
        raise FlexidError(
            f"{folder}/config.json: architecture.{error.args[0]} missing: not a model of the fit stage "
            "(features by name); re-run fit"
        ) from None
    dataset = fit_stage.load_dataset(dataset_dir, spec.features)
    episodes = specs.episodes_for(spec, dataset.episodes)
    rows = specs.rows(spec, episodes)
    scheme, fractions = split["scheme"], tuple(split["fractions"])
    if scheme == "episode":
        held = split.get("episodes", {}).get("test")
        if not held:
            raise FlexidError(f"{folder}/config.json: split.episodes.test missing or empty")
        if max(held) >= len(episodes):
            raise FlexidError(
                f"{folder}/config.json: split.episodes.test names episode {max(held)} but {dataset_dir} has "
                f"{len(episodes)} episodes"
            )
        test = np.flatnonzero(np.isin(rows.episode, held))
        source = f"rows of the test episodes {held} of {dataset_dir} (split by episode)"
    elif scheme == "blocks":
        test = data.blocks(rows, [len(e.y) for e in episodes], fractions, spec.memory).parts[2]
        source = (
            f"last blocks of the episodes of {dataset_dir} (contiguous split {list(fractions)}, "
            f"gap {spec.memory} frames)"
        )
    elif scheme == "random":
        test = data.random_frames(rows, fractions, split["seed"]).parts[2]
        source = f"test rows of {dataset_dir} (frame-random split, seed {split['seed']}: {data.LEAK_LABEL})"
    else:
        raise FlexidError(f"{folder}/config.json: split.scheme {scheme!r} is not one the fit stage writes")
    recorded = split.get("rows", {}).get("test")
    if recorded is not None and recorded != len(test):
        raise FlexidError(
            f"{folder}/config.json: split.rows.test is {recorded} but the {scheme} split of {dataset_dir} "
            f"rebuilt from it gives {len(test)} rows: not the rows the model was tested on; re-run fit"
        )
    if len(test) == 0:
        raise FlexidError(f"{folder}: the recorded split holds back no rows")
    return specs.Rows(rows.x[test], rows.y[test], rows.episode[test], rows.t[test]), source


def tolerance_key(config: dict, folder: Path) -> str:
    """The numerical tolerance for a network, by the unit of its outputs (m: forward_m, rad: inverse_rad)."""
    units = {c.get("unit") for c in config["architecture"].get("output_columns", [])}
    if not units:
        value = config.get("units", {}).get("outputs")
        units = set(value.values()) if isinstance(value, dict) else {value}
    keys = {TOLERANCE_KEY.get(u) for u in units}
    if None in keys or len(keys) != 1:
        raise FlexidError(
            f"{folder}/config.json: outputs in {sorted(map(str, units))}; export.tolerance has a tolerance for "
            f"outputs all in one of {sorted(TOLERANCE_KEY)}"
        )
    return keys.pop()


def _formats(exportable: modules.Exportable, opset: int):
    import onnx

    log.info("%s: torch.export and ONNX (opset %d)", exportable.name, opset)
    program = writer.torch_program(exportable)
    proto = writer.onnx_model(exportable, opset)
    try:
        onnx.checker.check_model(proto, full_check=True)
    except onnx.checker.ValidationError as error:
        raise FlexidError(
            f"{exportable.name}: the exported ONNX graph does not pass onnx.checker: {error}"
        ) from None
    return (
        program,
        proto,
        {"onnxruntime": gate.onnx_runner(proto), "torch_export": gate.program_runner(program)},
    )


@dataclass
class Gated:
    """One model through its gate: what the writer needs to write its artifact, whatever the model's kind."""

    exportable: modules.Exportable
    program: object  # torch.export's ExportedProgram
    proto: object  # the ONNX ModelProto
    checks: list[meta.Check]
    results: dict
    data: str  # where the held-back inputs came from, in words
    examples: dict[str, np.ndarray]
    tolerance: dict[str, float]
    period_s: float  # the control period the artifact is called at
    folder: Path


def gate_feedforward(name: str, models_dir: Path, aligned_dir: Path, params: Params) -> Gated:
    cfg = params.export
    folder = models_dir / name
    exportable = modules.feedforward(folder, name)
    program, proto, runners = _formats(exportable, cfg.opset)
    held, source = held_back_rows(aligned_dir, exportable.config, folder)
    rows = held.x[_spread(len(held.x), cfg.held_back_rows)]
    tolerance = {"outputs": getattr(cfg.tolerance, tolerance_key(exportable.config, folder))}
    checks, reference = gate.agreement(exportable, runners, [rows], tolerance, source)
    results: dict = {"held_back_rows": len(rows)}
    if modules.is_inverse(exportable.config) and cfg.closed_loop.enabled:
        fps = float(reader.provenance(aligned_dir).get("fps") or 100)
        onnx_run = runners["onnxruntime"]
        table = closed_loop.table4(
            params, lambda x: onnx_run(np.ascontiguousarray(x))[0], exportable.config, fps
        )
        table["inverse_model_run_by"] = "the exported ONNX graph in onnxruntime"
        results["closed_loop"] = table
        limits, nn, ik = cfg.closed_loop, table["inverse_model"], table["rigid_ik"]
        checks += [
            gate.check(
                "closed_loop.radius_error",
                nn["radius_error_mm"],
                limits.radius_error_max_mm,
                "mm",
                f"fitted radius {nn['radius_m']} m against {params.simulate.circle.radius_m} m (rigid IK: {ik['radius_error_mm']} mm)",
            ),
            gate.check(
                "closed_loop.centre_error",
                nn["centre_error_mm"],
                limits.centre_error_max_mm,
                "mm",
                f"fitted centre {nn['centre_yz_m']} (rigid IK: {ik['centre_error_mm']} mm)",
            ),
            gate.check(
                "closed_loop.rms_path_error",
                nn["rms_path_error_mm"],
                limits.rms_path_error_max_mm,
                "mm",
                f"distance of the tracked tip from the desired circle (rigid IK: {ik['rms_path_error_mm']} mm)",
            ),
        ]
        if limits.beat_rigid_ik:
            checks.append(
                gate.check(
                    "closed_loop.rms_path_error_vs_rigid_ik",
                    nn["rms_path_error_mm"],
                    ik["rms_path_error_mm"],
                    "mm",
                    "the inverse model must follow the circle better than rigid IK on the same arm",
                )
            )
    pick = _spread(len(rows), cfg.example_rows)
    examples = {"input.inputs": rows[pick], "output.outputs": reference[0][pick]}
    period = 1.0 / params.simulate.sensors.encoder_rate_hz
    return Gated(exportable, program, proto, checks, results, source, examples, tolerance, period, folder)


def gate_delay(name: str, models_dir: Path, params: Params) -> Gated:
    """The delay GRU on held-back episodes: the fit-delay stage's own test episodes (fresh seeds and the test
    traces, rebuilt from params by `pipeline.stages.fit_delay.build_episodes`), features and base estimates
    as it computes them (`fit_delay.gru_inputs`)."""
    import torch

    from pipeline.delay import baselines
    from pipeline.nn import delay_rnn
    from pipeline.stages import fit_delay

    cfg = params.export
    folder = models_dir / name
    if params.teleop is None or params.fit_delay is None:
        raise ParamsError("params: the teleop and fit_delay sections say which episodes were held back")
    exportable = modules.delay_gru(folder, name)
    model, config = delay_rnn.load(folder)
    program, proto, runners = _formats(exportable, cfg.opset)
    _, test, _ = fit_delay.build_episodes(params)
    test = [test[i] for i in _spread(len(test), max(2, cfg.held_back_rows // 128))]
    base = config["architecture"]["base"]
    choice = baselines.Choice(base["name"], tuple((k, v) for k, v in base["params"].items()))
    x, b, target_ratio, scored = fit_delay.gru_inputs(test, choice)
    source = f"{len(test)} of fit-delay's held-back episodes (test seeds and test traces)"
    steps = x[:, :: delay_rnn.STEP_TICKS]
    base_steps = np.nan_to_num(b[:, :: delay_rnn.STEP_TICKS], nan=0.0)
    with torch.no_grad():
        g, _ = model(torch.from_numpy(steps))
    g = g.numpy()
    hidden0 = np.zeros((model.gru.num_layers, len(test), model.gru.hidden_size))
    tolerance = {
        "delay_s": cfg.tolerance.delay_s,
        "correction": cfg.tolerance.hidden,
        "next_hidden": cfg.tolerance.hidden,
    }
    checks = []
    estimates = {}
    for fmt, run in runners.items():
        hidden = hidden0
        outs, corrections = [], []
        for t in range(steps.shape[1]):
            delay, correction, hidden = run(
                np.ascontiguousarray(steps[:, t], np.float32),
                np.ascontiguousarray(base_steps[:, t], np.float32),
                np.ascontiguousarray(hidden, np.float32),
            )
            outs.append(delay)
            corrections.append(correction)
        estimates[fmt] = np.stack(outs, axis=1)
        error = float(np.max(np.abs(np.stack(corrections, axis=1) - g)))
        checks.append(
            gate.check(
                f"{fmt}.correction.episode_max_abs_error",
                error,
                cfg.tolerance.hidden,
                "1",
                f"stepped through each whole episode from a zero state against the trained model, {len(test)} episodes × {steps.shape[1]} steps",
            )
        )
    # one step from the states the in-memory model reaches half-way through each episode
    half = steps.shape[1] // 2
    with torch.no_grad():
        _, mid_state = model(torch.from_numpy(steps[:, :half]))
    step_inputs = [steps[:, half], base_steps[:, half], mid_state.numpy()]
    step_checks, reference = gate.agreement(
        exportable, runners, step_inputs, tolerance, "held-back steps, mid-episode states"
    )
    checks += step_checks
    with np.errstate(invalid="ignore"):
        truth = b * (1.0 + target_ratio)
        held = np.repeat(estimates["onnxruntime"], delay_rnn.STEP_TICKS, axis=1)[:, : x.shape[1]]
        error_s = np.abs(held - truth)[scored]
        base_error_s = np.abs(b - truth)[scored]
    results = {
        "held_back_episodes": len(test),
        "mae_ms": {
            "artifact_onnxruntime": round(float(np.nanmean(error_s)) * 1e3, 3),
            "base_alone": round(float(np.nanmean(base_error_s)) * 1e3, 3),
            "base": base,
            "note": "round-trip estimate against the target on the scored ticks of the same held-back episodes",
        },
    }
    pick = _spread(len(test), cfg.example_rows)
    examples = {
        "input.features": step_inputs[0][pick],
        "input.base_s": step_inputs[1][pick],
        "input.hidden": np.ascontiguousarray(step_inputs[2][:, pick]),
        "output.delay_s": reference[0][pick],
        "output.correction": reference[1][pick],
        "output.next_hidden": np.ascontiguousarray(reference[2][:, pick]),
    }
    return Gated(
        exportable,
        program,
        proto,
        checks,
        results,
        source,
        examples,
        tolerance,
        float(config["architecture"].get("control_period_s", 0.002)),
        folder,
    )


DQN_KIND = "branching_dueling_double_dqn"  # config.json `kind` of the finetune stage's models/dqn


def gate_dqn(name: str, models_dir: Path, params: Params) -> Gated:
    """The finetune stage's DQN as a greedy policy with the safety gate in the graph (increments: next
    correction = clip(correction + level, ±gate)). The gate runs the policy in its environment
    (`FinetuneEnv`, controller flexid, one regime and task from export.dqn, randomised robots, the station's
    delay GRU from models/delay_rnn as finetune uses it) on the same seeds for the in-memory network and for
    each exported format: the returns must match. The observations met there (with the correction in force)
    are the held-back inputs of the numerical check."""
    import dataclasses

    import torch

    from pipeline.rl import train
    from pipeline.rl.estimator import load_delay_estimator

    cfg = params.export
    folder = models_dir / name
    if params.finetune is None:
        raise ParamsError("params: the finetune section says how the DQN's environment is built")
    exportable = modules.dqn_policy(folder, name)
    net, config = exportable.module.q_network, exportable.config
    a, gate_nm = config["architecture"], float(config["gate_nm"])
    every, period = int(config["decision_every_control_periods"]), exportable.assumptions["control_period_s"]
    ft = params.finetune
    if list(a["levels_nm"]) != list(ft.levels_nm) or gate_nm != ft.gate_nm or every != ft.action_every:
        raise FlexidError(
            f"{folder}/config.json: levels {a['levels_nm']}, gate {gate_nm} N·m, a decision every {every} "
            f"periods; params.yaml finetune says {ft.levels_nm}, {ft.gate_nm}, {ft.action_every}: the "
            "environment would not be the one the policy was trained in; re-run finetune"
        )
    program, proto, runners = _formats(exportable, cfg.opset)
    delay_model = models_dir / "delay_rnn"
    estimator = load_delay_estimator(delay_model)
    regime, task = cfg.dqn.regime, cfg.dqn.task

    def make_env():
        env = train.make_env(ft, estimator, ft.eval_duration_s, controller="flexid")
        env.config = dataclasses.replace(env.config, regime=regime, task=task)
        return env

    seen: list[np.ndarray] = []

    def in_memory(observation: np.ndarray) -> np.ndarray:  # as BranchingDQN.greedy
        seen.append(observation)
        with torch.no_grad():
            q = net(torch.from_numpy(np.asarray(observation, dtype=np.float64)[None]))
        return q[0].argmax(dim=-1).numpy()

    def exported(run):
        def act(observation: np.ndarray) -> np.ndarray:
            correction = (
                observation[None, -a["branches"] :] * gate_nm
            )  # the observation holds correction/gate
            return run(np.ascontiguousarray(observation[None]), np.ascontiguousarray(correction))[1][0]

        return act

    seeds = list(cfg.dqn.seeds)
    checks, returns = gate.return_agreement(
        make_env, {fmt: exported(run) for fmt, run in runners.items()}, in_memory, seeds, cfg.dqn.return_abs
    )
    observations = np.stack(seen)
    rows = observations[_spread(len(observations), cfg.held_back_rows)]
    corrections = rows[:, -a["branches"] :] * gate_nm
    source = (
        f"observations of the in-memory policy in FinetuneEnv ({regime} delay, {task}, randomised robots), "
        f"env seeds {seeds}"
    )
    tolerance = {"q_values": cfg.dqn.q_values, "action_index": 0.0, "next_correction_nm": cfg.dqn.q_values}
    step_checks, reference = gate.agreement(exportable, runners, [rows, corrections], tolerance, source)
    checks += step_checks
    pick = _spread(len(rows), cfg.example_rows)
    examples = {
        "input.observation": rows[pick],
        "input.correction_nm": corrections[pick],
        **{f"output.{s.name}": r[pick] for s, r in zip(exportable.outputs, reference, strict=True)},
    }
    results = {
        "environment": {
            "regime": regime,
            "task": task,
            "duration_s": ft.eval_duration_s,
            "controller": "flexid",
        },
        "returns": returns,
        "held_back_observations": len(rows),
        "delay_estimator": str(delay_model),
    }
    return Gated(exportable, program, proto, checks, results, source, examples, tolerance, period, folder)


def run(params: Params, models_dir: Path, aligned_dir: Path, out_dir: Path, metrics_path: Path) -> dict:
    if params.export is None:
        raise ParamsError("params: the export section is missing")
    cfg = params.export
    check_output(out_dir, STAGE)  # before any work: a folder that is not ours is refused at once
    gated = {}
    for name in cfg.models:
        folder = models_dir / name
        if not (folder / "config.json").is_file():
            raise FlexidError(
                f"{folder}: no model folder (config.json missing); run the stage that writes it"
            )
        config = json.loads((folder / "config.json").read_text())
        if modules.is_network(config):
            gated[name] = gate_feedforward(name, models_dir, aligned_dir, params)
        elif config.get("kind") == "delay_rnn":
            gated[name] = gate_delay(name, models_dir, params)
        elif config.get("kind") == DQN_KIND:
            gated[name] = gate_dqn(name, models_dir, params)
        else:
            raise FlexidError(
                f"{folder}/config.json: kind {config.get('kind')!r}, architecture.type "
                f"{config.get('architecture', {}).get('type')!r}: neither a fit network nor the delay GRU"
            )
        for c in gated[name].checks:
            log.info("%s: %s %s %s (threshold %s)", name, c.name, c.value, c.unit, c.threshold)
    # one closed-loop table in the metrics: one model may play the seed's inverse model
    driven = [n for n, g in gated.items() if "closed_loop" in g.results]
    if len(driven) > 1:
        raise FlexidError(f"export.models: {driven} all map the desired tip to commands; export one of them")
    failures = []
    for name, g in gated.items():
        try:
            gate.require(name, g.checks)
        except gate.GateError as error:
            failures.append(str(error))
    if failures:
        raise gate.GateError("\n".join(failures))
    params_record = {"seed": params.seed, "export": cfg.model_dump()}
    metrics: dict = {"models": {}}
    with atomic_dir(out_dir, stage=STAGE) as staging:
        for name, g in gated.items():
            section = {"feedforward": "fit", "recurrent_step": "fit_delay", "q_policy": "finetune"}[
                g.exportable.kind
            ]
            record = {
                **params_record,
                section: getattr(params, section).model_dump() if getattr(params, section) else None,
            }
            if "closed_loop" in g.results:
                record["simulate"] = params.simulate.model_dump()
                record["rig"] = params.rig.model_dump() if params.rig else None
            validation = meta.Validation(passed=True, checks=g.checks, data=g.data, results=g.results)
            target = staging / name
            target.mkdir()
            written = writer.write(
                target,
                g.exportable,
                g.program,
                g.proto,
                g.examples,
                f"held-back inputs ({g.data}) and the in-memory model's outputs",
                g.tolerance,
                validation,
                writer.training_record(g.folder, g.exportable.config),
                record,
                g.period_s,
            )
            try:
                verify(target)
            except ArtifactError as error:
                raise FlexidError(f"{name}: the artifact just written does not verify: {error}") from None
            metrics["models"][name] = {
                "kind": written.kind,
                "inputs": {t.name: t.shape for t in written.inputs},
                "outputs": {t.name: t.shape for t in written.outputs},
                "checks": {
                    c.name: {"value": c.value, "threshold": c.threshold, "unit": c.unit} for c in g.checks
                },
                **g.results,
                "files_bytes": {n: (target / n).stat().st_size for n in written.files},
            }
        shutil.copy(
            Path(__file__).resolve().parents[1] / "artifacts" / "standalone.py", staging / RUNTIME_FILE
        )
        (staging / SCHEMA_FILE).write_text(json.dumps(meta.schema(), indent=2) + "\n")
    if driven:
        metrics["closed_loop"] = {"model": driven[0], **metrics["models"][driven[0]].pop("closed_loop")}
    write_json(metrics_path, metrics)
    log.info("wrote %s (%s)", out_dir, ", ".join(gated))
    return metrics


def main(params_path: Path, models_dir: Path, aligned_dir: Path, out_dir: Path, metrics_path: Path) -> dict:
    return run(
        load_params(params_path), Path(models_dir), Path(aligned_dir), Path(out_dir), Path(metrics_path)
    )
