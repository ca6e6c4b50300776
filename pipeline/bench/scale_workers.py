"""`flexid bench scale-workers`: the workers section of reports/bench/scale.json (see pipeline/bench/scale.py)."""

from __future__ import annotations

import argparse

from pipeline.errors import FlexidError


def add_cli(bench_sub: argparse._SubParsersAction) -> None:
    p = bench_sub.add_parser(
        "scale-workers", help="(being built) the workers section of reports/bench/scale.json"
    )

    def run(args: argparse.Namespace) -> None:
        raise FlexidError("bench scale-workers is not built yet")

    p.set_defaults(func=run)
