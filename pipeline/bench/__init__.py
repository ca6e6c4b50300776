"""Benchmarks: each prints ratios measured side by side in one run, never absolute timings alone."""
