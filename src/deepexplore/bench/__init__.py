"""Benchmark harness."""

from deepexplore.bench.records import RecordLog, is_error, partial_path
from deepexplore.bench.runner import (
    coverage_curves,
    format_coverage_table,
    format_table,
    plot,
    plot_coverage,
    run_benchmark,
    summarize,
    write_csv,
    write_json,
)

__all__ = ["RecordLog", "coverage_curves", "format_coverage_table", "format_table", "is_error", "partial_path",
           "plot", "plot_coverage", "run_benchmark", "summarize", "write_csv", "write_json"]
