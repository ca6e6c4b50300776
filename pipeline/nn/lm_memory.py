"""Peak memory of the Levenberg–Marquardt trainer's Jacobian accumulation (`lm._Problem.normal_equations`)
against its chunk, beside the bound that lm.py's docstring claims, O(chunk·outputs·P + P²) float64 values.

How it is measured, and why so: torch's CPU tensors live outside Python's allocator (tracemalloc does not
see them) and torch keeps allocator statistics for CUDA only, so this reads the kernel's own count of the
process's resident pages. In a fresh process per setting (`python -m pipeline.nn.lm_memory`), after the
model and the rows are built, the resident-set high-water mark is reset (`/proc/self/clear_refs`, "5") and
one `normal_equations` runs (after a warm-up call on two rows: torch.func's one-time setup is no part of a
chunk's cost): peak = VmHWM − VmRSS before the call, the memory that call alone touched.
glibc's mmap threshold is fixed at 1 MiB in that process (MALLOC_MMAP_THRESHOLD_) so that every large
tensor is mapped and unmapped by itself: without it glibc raises the threshold after the first free and
later chunks may reuse pages already counted before the reset, hiding part of the peak.

The bound's constant factors, which the test's tolerance comes from: one chunk holds the per-parameter
Jacobian blocks that vmap(jacrev) returns (chunk·outputs·P values) and their concatenation J (as many
again) at once, and JᵀJ (P²) beside the product JᵀJ of the chunk (P², a temporary before it is added).
So the peak lies between 1× and about 2× the bound, plus the chunk's activations (chunk × width, small).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any

MMAP_THRESHOLD_BYTES = 1024 * 1024
FLOAT64_BYTES = 8


def bound_bytes(chunk_rows: int, outputs: int, parameters: int) -> int:
    """lm.py's claim, as a number: chunk·outputs·P + P² float64 values (the Jacobian chunk and JᵀJ)."""
    return FLOAT64_BYTES * (chunk_rows * outputs * parameters + parameters * parameters)


def _status_kb(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise RuntimeError(f"/proc/self/status has no {field}")


def _reset_peak() -> None:
    Path("/proc/self/clear_refs").write_text(
        "5"
    )  # the high-water mark back to the current RSS (Linux >= 4.0)


def measure_here(chunk_rows: int, rows: int, inputs: int, hidden: int, outputs: int, seed: int = 0) -> dict:
    """In this process: the resident memory one `normal_equations` over `rows` rows in chunks of
    `chunk_rows` adds at its peak, for a one-hidden-layer network (inputs → hidden → outputs)."""
    import torch

    from pipeline.nn import lm, models

    torch.manual_seed(seed)
    torch.set_num_threads(1)
    net = models.mlp(inputs, [hidden], outputs, "logsig")
    x = torch.rand(rows, inputs, dtype=torch.float64) * 2 - 1
    y = torch.rand(rows, outputs, dtype=torch.float64) * 2 - 1
    problem = lm._Problem(net, x, y, chunk_rows)
    params = lm._params(net)
    parameters = sum(p.numel() for p in params.values())
    # a first call on two rows: torch.func's first vmap(jacrev) imports and sets up ~150 MB of its own, once
    # per process, which is no part of what a chunk costs
    lm._Problem(net, x[:2], y[:2], 2).normal_equations(params)
    before_kb = _status_kb("VmRSS")
    _reset_peak()
    jtj, _jte, _sse = problem.normal_equations(params)
    peak_kb = _status_kb("VmHWM")
    del jtj
    bound = bound_bytes(min(chunk_rows, rows), outputs, parameters)
    peak = (peak_kb - before_kb) * 1024
    return {
        "chunk_rows": chunk_rows,
        "outputs": outputs,
        "params": parameters,
        "rows": rows,
        "inputs": inputs,
        "hidden": hidden,
        "peak_mb": peak / 1e6,
        "bound_mb": bound / 1e6,
        "ratio_to_bound": peak / bound,
        "chunk_term_mb": FLOAT64_BYTES * min(chunk_rows, rows) * outputs * parameters / 1e6,
        "jtj_term_mb": FLOAT64_BYTES * parameters * parameters / 1e6,
    }


def measure(
    chunk_rows: int, rows: int, inputs: int, hidden: int, outputs: int, seed: int = 0
) -> dict[str, Any]:
    """`measure_here` in a fresh process (nothing an earlier setting allocated counts), with its wall time
    and that child's whole peak RSS beside (imports included)."""
    from pipeline.child_process import measure_process, python_argv

    argv = python_argv(
        "pipeline.nn.lm_memory",
        *("--chunk-rows", str(chunk_rows), "--rows", str(rows), "--inputs", str(inputs)),
        *("--hidden", str(hidden), "--outputs", str(outputs), "--seed", str(seed)),
    )
    env = {"MALLOC_MMAP_THRESHOLD_": str(MMAP_THRESHOLD_BYTES), "OMP_NUM_THREADS": "1"}
    env["PYTHONPATH"] = os.pathsep.join(
        [str(Path(__file__).resolve().parents[2]), os.environ.get("PYTHONPATH", "")]
    )
    run = measure_process(argv, env=env)
    out = json.loads(run["stdout"].strip().splitlines()[-1])
    out["process_peak_rss_mb"] = run["peak_rss_mb"]
    out["process_wall_s"] = run["wall_s"]
    return out


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--chunk-rows", type=int, required=True)
    p.add_argument("--rows", type=int, required=True)
    p.add_argument("--inputs", type=int, required=True)
    p.add_argument("--hidden", type=int, required=True)
    p.add_argument("--outputs", type=int, required=True)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    result = measure_here(a.chunk_rows, a.rows, a.inputs, a.hidden, a.outputs, a.seed)
    sys.stdout.write(json.dumps(result) + "\n")


if __name__ == "__main__":
    main()
