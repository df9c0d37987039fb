"""Benchmark harness."""

from deepexplore.bench.records import RecordLog, is_error, partial_path
from deepexplore.bench.runner import (
    Interrupted,
    format_table,
    interrupts_raise,
    plot,
    run_benchmark,
    summarize,
    write_csv,
    write_json,
)

__all__ = ["Interrupted", "RecordLog", "format_table", "interrupts_raise", "is_error", "partial_path", "plot",
           "run_benchmark", "summarize", "write_csv", "write_json"]
