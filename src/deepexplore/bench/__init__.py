"""Benchmark harness."""

from deepexplore.bench.runner import format_table, plot, run_benchmark, summarize, write_csv, write_json

__all__ = ["format_table", "plot", "run_benchmark", "summarize", "write_csv", "write_json"]
