"""Torch's CPU numerics pinned, so that models/dqn hashes the same on every x86-64 machine (issue 24).

Same seed, same code, different CPU: the weights differ because the kernels do. Two libraries pick their code
path from the CPU they find, and different SIMD widths sum in different orders:

- MKL (torch's BLAS on x86: every Linear's matrix product) dispatches per instruction set. Measured on
  this project's AVX-512 machine, a short training run's weights hash a95bfa4f… with MKL free and a3d16e1a…
  with MKL held to AVX2 (``MKL_ENABLE_INSTRUCTIONS=AVX2``, what an AVX2-only CPU gets): the same run, two
  models. MKL's conditional numerical reproducibility, ``MKL_CBWR=COMPATIBLE`` (Intel, "Introduction to
  Conditional Numerical Reproducibility", oneMKL developer guide), fixes one code path for every x86-64
  CPU, Intel or AMD: with it both runs hash 17328242….
- ATen's own vectorised kernels (reductions, elementwise) dispatch on ``ATEN_CPU_CAPABILITY``; AVX2 and
  AVX-512 gave the same weights in that run, the scalar ``default`` path others, so the capability is held
  at AVX2, which every x86-64 server since 2013 has (on a CPU without it ATen falls back and this is
  recorded: `pin` returns what is in force).

Both are read when first used, not when torch is imported (checked: set after ``import torch``, before the
first operation, they take effect), so `pin` must run before the process's first torch operation: the
finetune stage calls it first thing, and so does each evaluation task (its own process). One thread per
process as well: with a network this small two threads spend their time synchronising (3 updates/s
against 124/s with one) and reductions would depend on the split. Together with the seeded generators and
``torch.use_deterministic_algorithms`` the same params give the same bytes.
"""

from __future__ import annotations

import os

MKL_CBWR = "COMPATIBLE"
ATEN_CPU_CAPABILITY = "avx2"


def pin() -> dict[str, str]:
    """Pin torch's CPU numerics (see the module); returns what is in force, for the model's config."""
    os.environ["MKL_CBWR"] = MKL_CBWR
    os.environ["ATEN_CPU_CAPABILITY"] = ATEN_CPU_CAPABILITY
    import torch

    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True)
    return {
        "mkl_cbwr": os.environ["MKL_CBWR"],
        "aten_cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "torch_threads": str(torch.get_num_threads()),
    }
