"""Write one artifact folder: the ONNX graph (torch.onnx's dynamo exporter, checked by onnx.checker and run by
onnxruntime), the `torch.export` program, held-back examples, metadata.json and SHA256SUMS.

Nothing is written where a caller expects a finished artifact until every file exists: the folder is
staged by the caller (`pipeline.fsutil.atomic_dir`) and this module only fills it.
"""

from __future__ import annotations

import hashlib
import json
import logging
import warnings
from pathlib import Path

import numpy as np
import torch

from pipeline import __version__, manifest
from pipeline.artifacts import metadata as meta
from pipeline.artifacts.modules import BATCH, Exportable
from pipeline.artifacts.standalone import METADATA, SUMS, sha256_file
from pipeline.errors import FlexidError

log = logging.getLogger("flexid.export")

ONNX_FILE, PROGRAM_FILE, EXAMPLES_FILE = "model.onnx", "model.pt2", "examples.npz"
MAX_BATCH = 1 << 16


def _dynamic_shapes(exportable: Exportable) -> tuple[dict[int, torch.export.Dim], ...]:
    batch = torch.export.Dim(BATCH, min=1, max=MAX_BATCH)
    return tuple({spec.shape.index(BATCH): batch} for spec in exportable.inputs)


def torch_program(exportable: Exportable) -> torch.export.ExportedProgram:
    _quiet_exporters()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # torch.export's notes on GRU flat weights and pytree specs
        return torch.export.export(
            exportable.module.eval(), exportable.example, dynamic_shapes=_dynamic_shapes(exportable)
        )


def _quiet_exporters() -> None:
    """The dynamo exporter's passes log every optimisation at INFO, and torch.onnx warns about torchvision
    operators it does not use; the stage's own log says what is exported."""
    for name in ("onnx_ir", "onnxscript", "torch.onnx", "torch.export", "torch._export"):
        logging.getLogger(name).setLevel(logging.ERROR)


def onnx_model(exportable: Exportable, opset: int):
    """The module as an ONNX ModelProto with the artifact's input and output names."""
    _quiet_exporters()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        program = torch.onnx.export(
            exportable.module.eval(),
            exportable.example,
            input_names=[s.name for s in exportable.inputs],
            output_names=[s.name for s in exportable.outputs],
            dynamic_shapes=_dynamic_shapes(exportable),
            opset_version=opset,
            dynamo=True,
            verbose=False,
        )
    return without_source_paths(program.model_proto)


def without_source_paths(model_proto):
    """The dynamo exporter records each node's Python stack trace (absolute paths of this checkout) in its
    `metadata_props` and `doc_string`. They carry nothing a runtime needs and make the artifact's bytes
    depend on where the repository was cloned, so they are dropped; the graph itself is untouched."""

    def clean(nodes) -> None:
        for node in nodes:
            del node.metadata_props[:]
            node.doc_string = ""
            for attribute in node.attribute:
                if attribute.HasField("g"):
                    clean(attribute.g.node)
                for graph in attribute.graphs:
                    clean(graph.node)

    clean(model_proto.graph.node)
    for function in model_proto.functions:
        clean(function.node)
    return model_proto


def source_sha256(root: Path | None = None) -> str:
    """sha256 over the package's Python sources (relative names and contents), in name order."""
    root = Path(root) if root is not None else Path(__file__).resolve().parents[1]
    digest = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        digest.update(path.relative_to(root).as_posix().encode())
        digest.update(sha256_file(path).encode())
    return digest.hexdigest()


def write(
    folder: Path,
    exportable: Exportable,
    program: torch.export.ExportedProgram,
    model_proto,
    examples: dict[str, np.ndarray],
    example_source: str,
    tolerance: dict[str, float],
    validation: meta.Validation,
    training: meta.Training,
    params: dict,
    control_period_s: float,
) -> meta.ArtifactMetadata:
    """Fill `folder` (an empty staging folder) with the artifact's files; return its validated metadata."""
    import onnx
    import onnxruntime

    folder = Path(folder)
    onnx.save(model_proto, str(folder / ONNX_FILE))
    for node in program.graph.nodes:  # the same stack traces, with this checkout's paths, in the program
        node.meta.pop("stack_trace", None)
    torch.export.save(program, str(folder / PROGRAM_FILE))
    np.savez(folder / EXAMPLES_FILE, **examples)
    files = {name: sha256_file(folder / name) for name in (ONNX_FILE, PROGRAM_FILE, EXAMPLES_FILE)}
    opset = next(o.version for o in model_proto.opset_import if o.domain in ("", "ai.onnx"))
    metadata = meta.ArtifactMetadata(
        name=exportable.name,
        kind=exportable.kind,
        description=exportable.description,
        inputs=[meta.Tensor(**s.as_dict()) for s in exportable.inputs],
        outputs=[meta.Tensor(**s.as_dict()) for s in exportable.outputs],
        state=exportable.state,
        control_period_s=control_period_s,
        assumptions=exportable.assumptions,
        training=training,
        params=params,
        code=meta.CodeVersion(flexid=__version__, source_sha256=source_sha256()),
        validation=validation,
        formats=meta.Formats(
            onnx=meta.OnnxFormat(
                file=ONNX_FILE,
                opset=opset,
                ir_version=model_proto.ir_version,
                producer=f"{model_proto.producer_name} {model_proto.producer_version}",
                checked_with=f"onnx {onnx.__version__} checker, onnxruntime {onnxruntime.__version__}",
            ),
            torch_export=meta.TorchExportFormat(file=PROGRAM_FILE, torch=torch.__version__),
        ),
        examples=meta.Examples(
            file=EXAMPLES_FILE,
            rows=int(next(iter(examples.values())).shape[0]),
            source=example_source,
            tolerance=tolerance,
        ),
        files=files,
    )
    (folder / METADATA).write_text(json.dumps(metadata.model_dump(mode="json"), indent=2) + "\n")
    names = sorted([*files, METADATA])
    (folder / SUMS).write_text("".join(f"{sha256_file(folder / n)}  {n}\n" for n in names))
    return metadata


def training_record(model_folder: Path, config: dict) -> meta.Training:
    """Where the model came from: its folder's files and hashes, its dataset's hash, trainer and split."""
    model_folder = Path(model_folder)
    if not (model_folder / "config.json").is_file():
        raise FlexidError(f"{model_folder}: config.json missing; not a flexid model folder")
    metrics_path = model_folder / "metrics.json"
    dataset = config.get("dataset", {})
    return meta.Training(
        model_folder=str(model_folder),
        # the model's own files; its manifest only restates their hashes (left out: metadata as before manifests)
        model_files_sha256={
            p.name: sha256_file(p)
            for p in sorted(model_folder.iterdir())
            if p.is_file() and p.name != manifest.MANIFEST
        },
        dataset_path=dataset.get("path"),
        dataset_sha256=dataset.get("sha256"),
        trainer=config.get("trainer", {}),
        split=config.get("split"),
        model_metrics=json.loads(metrics_path.read_text()) if metrics_path.is_file() else {},
    )
