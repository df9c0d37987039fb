"""Benchmark harness."""

from deepexplore.bench.plots import plot, plot_coverage
from deepexplore.bench.records import RecordLog, is_error, partial_path
from deepexplore.bench.runner import run_benchmark
from deepexplore.bench.summary import coverage_curves, summarize
from deepexplore.bench.tables import format_coverage_table, format_table
from deepexplore.bench.writers import write_csv, write_json

__all__ = ["RecordLog", "coverage_curves", "format_coverage_table", "format_table", "is_error", "partial_path",
           "plot", "plot_coverage", "run_benchmark", "summarize", "write_csv", "write_json"]
