"""The schema of an artifact's metadata.json (version `flexid.artifact/1`), as pydantic models.

`schema()` is the JSON Schema a runtime (or a test) validates metadata.json against without flexid; the
export stage validates every metadata it writes through `ArtifactMetadata` before writing it.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from pipeline.artifacts.standalone import SCHEMA_VERSION

Sha256 = Annotated[str, Field(pattern=r"^[0-9a-f]{64}$")]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Tensor(_Strict):
    name: Annotated[str, Field(pattern=r"^[A-Za-z_][A-Za-z0-9_]*$")]
    dtype: Literal["float32", "float64", "int64"]
    shape: list[int | Literal["batch"]]
    unit: str
    description: str
    columns: list[str] | None = None


class OnnxFormat(_Strict):
    file: str
    opset: int
    ir_version: int
    producer: str
    checked_with: str  # onnx.checker and the onnxruntime version that ran the gate


class TorchExportFormat(_Strict):
    file: str
    torch: str


class Formats(_Strict):
    onnx: OnnxFormat
    torch_export: TorchExportFormat


class Examples(_Strict):
    file: str
    rows: int
    source: str
    tolerance: dict[str, float]  # per output, in the output's unit


class CodeVersion(_Strict):
    flexid: str
    source_sha256: Sha256  # over pipeline/**/*.py, names and contents


class Training(_Strict):
    model_folder: str
    model_files_sha256: dict[str, Sha256]
    dataset_path: str | None
    dataset_sha256: Sha256 | None
    trainer: dict[str, Any]
    split: dict[str, Any] | None = None
    model_metrics: dict[str, Any]


class Check(_Strict):
    name: str
    value: float | None
    threshold: float | None
    unit: str
    passed: bool
    detail: str


class Validation(_Strict):
    passed: bool
    checks: list[Check]
    data: str  # which rows or runs the checks used
    results: dict[str, Any]  # the numbers behind the checks (closed-loop table, continuous stepping, ...)


class ArtifactMetadata(_Strict):
    schema_version: Literal["flexid.artifact/1"] = SCHEMA_VERSION
    name: str
    kind: Literal["feedforward", "recurrent_step", "q_policy"]
    description: str
    inputs: list[Tensor]
    outputs: list[Tensor]
    state: dict[str, str]  # recurrent: output → the input it feeds at the next call
    control_period_s: float
    assumptions: dict[str, Any]
    training: Training
    params: dict[str, Any]
    code: CodeVersion
    validation: Validation
    formats: Formats
    examples: Examples
    files: dict[str, Sha256]


def schema() -> dict:
    return ArtifactMetadata.model_json_schema()
