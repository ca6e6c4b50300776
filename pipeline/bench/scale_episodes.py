"""`flexid bench scale-episodes`: the episodes section of reports/bench/scale.json (see pipeline/bench/scale.py)."""

from __future__ import annotations

import argparse

from pipeline.errors import FlexidError


def add_cli(bench_sub: argparse._SubParsersAction) -> None:
    p = bench_sub.add_parser(
        "scale-episodes", help="(being built) the episodes section of reports/bench/scale.json"
    )

    def run(args: argparse.Namespace) -> None:
        raise FlexidError("bench scale-episodes is not built yet")

    p.set_defaults(func=run)
