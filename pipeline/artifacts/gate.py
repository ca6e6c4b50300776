"""The validation gate: an artifact is written only if every check passes.

Numerical: the ONNX graph (in onnxruntime) and the torch.export program reproduce the in-memory module on
held-back inputs within a tolerance stated in the output's unit (params.yaml: export.tolerance). A recurrent
step is also run over whole held-back windows from a zero state and compared with the trained windowed model.
Closed loop (the inverse model): the seed's Table 4 thresholds (params.yaml: export.closed_loop).
A failed check stops the stage with the check's name, its value, its threshold and by how much it missed.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import torch

from pipeline.artifacts.metadata import Check
from pipeline.artifacts.modules import Exportable
from pipeline.errors import FlexidError


class GateError(FlexidError):
    """A model failed a validation check and was not exported."""


def check(name: str, value: float | None, threshold: float | None, unit: str, detail: str) -> Check:
    """A check passes when value ≤ threshold (every gate quantity is an error: smaller is better)."""
    passed = value is not None and (threshold is None or value <= threshold) and bool(np.isfinite(value))
    return Check(name=name, value=value, threshold=threshold, unit=unit, passed=passed, detail=detail)


def require(model: str, checks: Sequence[Check]) -> None:
    failed = [c for c in checks if not c.passed]
    if not failed:
        return
    lines = [f"export gate: {model} is not exported; {len(failed)} of {len(checks)} checks failed:"]
    for c in failed:
        if c.value is None or c.threshold is None or not np.isfinite(c.value):
            lines.append(f"  {c.name}: {c.value} (threshold {c.threshold} {c.unit}): {c.detail}")
        else:
            lines.append(
                f"  {c.name}: {c.value:.6g} {c.unit} > threshold {c.threshold:.6g} {c.unit} "
                f"(by {c.value - c.threshold:.6g} {c.unit}, {c.value / c.threshold:.3g}×): {c.detail}"
            )
    raise GateError("\n".join(lines))


def in_memory(exportable: Exportable, arrays: Sequence[np.ndarray]) -> list[np.ndarray]:
    with torch.no_grad():
        out = exportable.module(
            *(
                torch.from_numpy(np.ascontiguousarray(a, dtype=s.dtype))
                for a, s in zip(arrays, exportable.inputs, strict=True)
            )
        )
    out = out if isinstance(out, tuple | list) else (out,)
    return [o.numpy() for o in out]


def onnx_runner(model_proto) -> Callable[..., list[np.ndarray]]:
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    session = ort.InferenceSession(
        model_proto.SerializeToString(), options, providers=["CPUExecutionProvider"]
    )
    names = [i.name for i in session.get_inputs()]

    def run(*arrays: np.ndarray) -> list[np.ndarray]:
        return session.run(None, dict(zip(names, arrays, strict=True)))

    return run


def program_runner(program: torch.export.ExportedProgram) -> Callable[..., list[np.ndarray]]:
    module = program.module()

    def run(*arrays: np.ndarray) -> list[np.ndarray]:
        with torch.no_grad():
            out = module(*(torch.from_numpy(np.ascontiguousarray(a)) for a in arrays))
        out = out if isinstance(out, tuple | list) else (out,)
        return [o.numpy() for o in out]

    return run


def agreement(
    exportable: Exportable,
    runners: dict[str, Callable[..., list[np.ndarray]]],
    arrays: Sequence[np.ndarray],
    tolerance: dict[str, float],
    data: str,
) -> tuple[list[Check], list[np.ndarray]]:
    """Each format's outputs against the in-memory module's on the same inputs: max |difference| per output."""
    typed = [np.ascontiguousarray(a, dtype=s.dtype) for a, s in zip(arrays, exportable.inputs, strict=True)]
    reference = in_memory(exportable, typed)
    checks = []
    for fmt, run in runners.items():
        got = run(*typed)
        for spec, ref, out in zip(exportable.outputs, reference, got, strict=True):
            if out.shape != ref.shape:
                checks.append(
                    check(f"{fmt}.{spec.name}.shape", None, None, "", f"{out.shape} against {ref.shape}")
                )
                continue
            error = float(np.max(np.abs(out.astype(float) - ref.astype(float)))) if out.size else 0.0
            checks.append(
                check(
                    f"{fmt}.{spec.name}.max_abs_error",
                    error,
                    tolerance[spec.name],
                    spec.unit,
                    f"{fmt} against the in-memory model on {len(typed[0]) if spec.shape[0] == 'batch' else typed[0].shape} {data}",
                )
            )
    return checks, reference


def step_through(
    run: Callable[..., list[np.ndarray]], features: np.ndarray, hidden0: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Run a recurrent step over (batch, frames, k) features from `hidden0`; outputs (batch, frames), state."""
    hidden = hidden0
    estimates = []
    for t in range(features.shape[1]):
        estimate, hidden = run(np.ascontiguousarray(features[:, t]), hidden)
        estimates.append(estimate)
    return np.stack(estimates, axis=1), hidden


def episode_returns(
    make_env: Callable[[], object], act: Callable[[np.ndarray], np.ndarray], seeds: Sequence[int]
) -> list[float]:
    """Undiscounted return of a policy (observation → action) in a gymnasium environment, one episode per seed."""
    returns = []
    for seed in seeds:
        env = make_env()
        observation, _ = env.reset(seed=int(seed))
        total, done = 0.0, False
        while not done:
            observation, reward, terminated, truncated, _ = env.step(act(observation))
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    return returns


def return_agreement(
    make_env: Callable[[], object],
    policies: dict[str, Callable[[np.ndarray], np.ndarray]],
    reference: Callable[[np.ndarray], np.ndarray],
    seeds: Sequence[int],
    tolerance: float,
) -> tuple[list[Check], dict]:
    """Each exported policy's returns against the in-memory policy's, episode by episode on the same seeds."""
    expected = episode_returns(make_env, reference, seeds)
    checks, results = [], {"seeds": list(seeds), "in_memory": expected}
    for name, act in policies.items():
        got = episode_returns(make_env, act, seeds)
        results[name] = got
        worst = float(np.max(np.abs(np.subtract(got, expected))))
        checks.append(
            check(
                f"{name}.return_max_abs_difference",
                worst,
                tolerance,
                "1",
                f"episode returns on seeds {list(seeds)}",
            )
        )
    return checks, results
