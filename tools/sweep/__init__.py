"""Parameter sweeps: a trial kind crossed with a grid or a list of configurations and seeds,
run on all local cores or a Dask cluster into a resumable tidy table (docs/sweeps.md).

- :func:`load_spec` / :func:`parse_spec` / :func:`spec_from_dict`: a validated
  :class:`SweepSpec` (TOML in, :class:`rhcast.ConfigError` naming the field on any mistake).
- :func:`run_sweep`: run the spec's trials (:class:`LocalPool` by default, or
  :class:`DaskBackend`) into a table (:class:`ResultTable`: Parquet, or CSV without pyarrow),
  skipping the trials already there; returns a :class:`SweepResult`.
- :func:`read_table`: a table back as rows.
- Trial kinds (:class:`TrialKind`, :data:`KINDS`): ``network`` (the paper's closed-loop runs,
  :mod:`rhcast.tools.sweep.network`), ``calibration`` (a known random number, for checking a
  set-up and measuring overhead), or ``"module:attribute"`` for one's own.
- :func:`rhcast.tools.sweep.plot.plot_sweep`: an outcome against a parameter with 95 % bands.

Example:
    >>> spec = load_spec("r-sweep.toml")                                   # doctest: +SKIP
    >>> res = run_sweep(spec, table="out/r-sweep.parquet", backend=LocalPool(2))  # doctest: +SKIP
    >>> res.ran, res.resumed, res.failed                                   # doctest: +SKIP
"""

from rhcast.tools.sweep.backends import DaskBackend, LocalPool, WorkerDied, available_cores, make_backend
from rhcast.tools.sweep.kinds import KINDS, Column, Param, TrialKind, code_digest, get_kind, table_columns
from rhcast.tools.sweep.runner import SweepResult, TrialEvent, log_path, run_sweep
from rhcast.tools.sweep.spec import SweepSpec, Trial, load_spec, parse_spec, spec_from_dict, trial_key
from rhcast.tools.sweep.table import ResultTable, default_suffix, pyarrow_available, read_table, write_table

__all__ = [
    "SweepSpec", "Trial", "load_spec", "parse_spec", "spec_from_dict", "trial_key",
    "run_sweep", "SweepResult", "TrialEvent", "log_path",
    "LocalPool", "DaskBackend", "WorkerDied", "make_backend", "available_cores",
    "ResultTable", "read_table", "write_table", "pyarrow_available", "default_suffix",
    "TrialKind", "Param", "Column", "KINDS", "get_kind", "code_digest", "table_columns",
]
