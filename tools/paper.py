"""The paper's Table 1 and Figures 2-3 with many paired trials (``rhcast paper``, docs/paper.md).

This module only gathers the public names of the four parts, each in its own module:

- :mod:`rhcast.tools.paper_protocol`: the cells, methods, published numbers and the shipped
  sweep specs (``paper-table1.toml``, ``paper-sweep-r.toml``) that define the protocol;
- :mod:`rhcast.tools.paper_runner`: running the trials as ``network`` sweeps
  (:mod:`rhcast.tools.sweep`) and regrouping the table's rows into paired trial records;
- :mod:`rhcast.tools.paper_report`: ``table1.json``, ``table1.md``, the cost-versus-speed
  summary (statistics from :mod:`rhcast.tools.stats`);
- :mod:`rhcast.tools.paper_plots`: the figures.
"""

from rhcast.control import expected_broadcast_time_bound
from rhcast.tools.paper_protocol import (BOOTSTRAP_RESAMPLES, BOOTSTRAP_STREAM, CELLS, CONTROLLER, FRACTIONS,
                                         METHOD_LABELS, METHODS, PAPER_GAINS, PAPER_TABLE1, SEMANTICS,
                                         TIME_CONVENTIONS, CellSpec, TrialTask, cells_of_spec, controller_settings,
                                         packaged_spec, sampled_times, spec_text, stage_times, trial_tasks)
from rhcast.tools.paper_report import (bar_grid, convention_times, informed_curves, summarize, sweep_summary,
                                       table1_markdown, timing, write_outputs, write_sweep)
from rhcast.tools.paper_runner import (MethodRecord, PaperConfig, PaperResult, SweepConfig, SweepResult, TrialRecord,
                                       load_result, paper_spec, r_sweep_spec, run_paper, run_sweep, trial_records)

__all__ = [
    "FRACTIONS", "METHODS", "METHOD_LABELS", "CONTROLLER", "CellSpec", "CELLS", "PAPER_TABLE1", "PAPER_GAINS",
    "SEMANTICS", "TIME_CONVENTIONS", "BOOTSTRAP_STREAM", "BOOTSTRAP_RESAMPLES", "TrialTask", "trial_tasks",
    "controller_settings", "packaged_spec", "spec_text", "cells_of_spec", "stage_times", "sampled_times",
    "MethodRecord", "TrialRecord", "PaperConfig", "PaperResult", "SweepConfig", "SweepResult", "trial_records",
    "paper_spec", "r_sweep_spec", "run_paper", "run_sweep", "load_result",
    "informed_curves", "bar_grid", "convention_times", "summarize", "timing", "table1_markdown", "write_outputs",
    "sweep_summary", "write_sweep", "expected_broadcast_time_bound",
]
