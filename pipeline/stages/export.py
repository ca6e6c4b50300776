"""Stage `export`: the fitted models as validated artifacts a controller loads without flexid.

For each model in `export.models`: build the exportable module (`pipeline.artifacts.modules`), export it as
ONNX and as a `torch.export` program, run the gate of its kind (`pipeline.artifacts.feedforward_gate`,
`delay_gate`, `dqn_gate`: numerical agreement on held-back data; for the inverse model also the seed's
Table 4 closed loop on the simulated arm), and only when every model passes, write
`models/export/<model>/` (and the metrics). A failed check stops the stage and names it and by how much.
"""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

from pipeline import manifest
from pipeline.artifacts import gate, modules, writer
from pipeline.artifacts import metadata as meta
from pipeline.artifacts.delay_gate import gate_delay
from pipeline.artifacts.dqn_gate import DQN_KIND, gate_dqn
from pipeline.artifacts.feedforward_gate import gate_feedforward
from pipeline.artifacts.standalone import ArtifactError, verify
from pipeline.errors import FlexidError, ParamsError
from pipeline.fsutil import atomic_dir, check_output, write_json
from pipeline.params import Params

log = logging.getLogger("flexid.export")

STAGE = "export"
RUNTIME_FILE = "flexid_artifact.py"
SCHEMA_FILE = "metadata.schema.json"


def inputs(params: Params, models_dir: Path, **_) -> dict[str, Path]:
    """The model folders export reads (the CLI refuses an --out inside one of them)."""
    if params.export is None:  # run() refuses it, with the section's name
        return {}
    return {f"export.models[{i}]": Path(models_dir) / name for i, name in enumerate(params.export.models)}


def run(params: Params, models_dir: Path, aligned_dir: Path, out_dir: Path, metrics_path: Path) -> dict:
    if params.export is None:
        raise ParamsError("params: the export section is missing")
    cfg = params.export
    check_output(out_dir, STAGE)  # before any work: a folder that is not ours is refused at once
    gated = {}
    for name in cfg.models:
        folder = models_dir / name
        manifest.verify(folder, "model")  # an edited weights file is refused, not exported with a fresh hash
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
