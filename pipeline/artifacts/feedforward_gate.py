"""The gate of a fitted feedforward network (forward or inverse model): its exported formats against the
in-memory module on its own held-back rows, within the tolerance of its output unit; for the inverse model
also the seed's Table 4 closed loop on the simulated arm, the exported ONNX graph driving it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.artifacts import closed_loop, gate, modules
from pipeline.artifacts.gated import Gated, exported_formats, spread
from pipeline.artifacts.held_back import held_back_rows
from pipeline.errors import FlexidError
from pipeline.lerobot_io import reader
from pipeline.params import Params

TOLERANCE_KEY = {"m": "forward_m", "rad": "inverse_rad"}  # by output unit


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


def gate_feedforward(name: str, models_dir: Path, aligned_dir: Path, params: Params) -> Gated:
    """Model `name` of `models_dir` through its gate, on the held-back rows of `aligned_dir`."""
    cfg = params.export
    folder = models_dir / name
    exportable = modules.feedforward(folder, name)
    program, proto, runners = exported_formats(exportable, cfg.opset)
    held, source = held_back_rows(aligned_dir, exportable.config, folder)
    rows = held.x[spread(len(held.x), cfg.held_back_rows)]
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
    pick = spread(len(rows), cfg.example_rows)
    examples = {"input.inputs": rows[pick], "output.outputs": reference[0][pick]}
    period = 1.0 / params.simulate.sensors.encoder_rate_hz
    return Gated(exportable, program, proto, checks, results, source, examples, tolerance, period, folder)
