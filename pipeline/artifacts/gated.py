"""What every model's gate shares: its exported formats with a runner each, a deterministic subsample of
its held-back inputs, and `Gated`, what a gate hands the writer whatever the model's kind.

The gates themselves are by kind (`feedforward_gate`, `delay_gate`, `dqn_gate`): what "held back" means
differs (the fit stage's test rows, fit-delay's test episodes, the DQN's own environment on fixed seeds),
the checks (`pipeline.artifacts.gate`) and the artifact (`pipeline.artifacts.writer`) do not.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from pipeline.artifacts import gate, modules, writer
from pipeline.artifacts import metadata as meta
from pipeline.errors import FlexidError

if TYPE_CHECKING:
    import onnx
    import torch

log = logging.getLogger("flexid.export")


def spread(n: int, k: int) -> np.ndarray:
    """k indices spread evenly over range(n) (all of them if k ≥ n): a deterministic subsample."""
    return np.arange(n) if k >= n else np.unique(np.linspace(0, n - 1, k).round().astype(int))


def exported_formats(
    exportable: modules.Exportable, opset: int
) -> tuple[torch.export.ExportedProgram, onnx.ModelProto, dict[str, Callable[..., list[np.ndarray]]]]:
    """The module as a torch.export program and as an ONNX graph (checked by onnx.checker, full check),
    and a runner for each format, by name."""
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
