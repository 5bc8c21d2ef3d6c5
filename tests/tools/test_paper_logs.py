"""``rhcast paper --log-dir``: one MCAP log per trial, each a self-describing network run."""

from __future__ import annotations

import numpy as np
from typer.testing import CliRunner

from rhcast.logs import read_log
from rhcast.records import DecisionRecord, Informed, Transmission
from rhcast.tools.cli import app
from rhcast.tools.sweep.table import read_table

runner = CliRunner()


def test_paper_log_dir_writes_one_log_per_trial(tmp_path):
    out, logs = tmp_path / "paper", tmp_path / "logs"
    res = runner.invoke(app, ["paper", "--trials", "1", "--cells", "15", "--workers", "1", "--out", str(out),
                              "--log-dir", str(logs)])
    assert res.exit_code == 0, res.output
    assert f"one log per trial run in {logs}" in res.stdout
    _, rows = read_table(next(out.glob("trials.*")))
    files = sorted(logs.glob("*.mcap"))
    assert sorted(f.stem for f in files) == sorted(r["trial_key"] for r in rows) and len(files) == 3
    by_key = {r["trial_key"]: r for r in rows}
    for f in files:
        log = read_log(f)
        row = by_key[f.stem]
        assert log.recovery.complete and log.run.kind == "network" and log.run.policy == row["method"]
        assert log.run.config["params"]["n"] == 15 and log.run.seed == row["seed"]
        tx = log[Transmission]
        # a complete broadcast: one event per node but the source, the last at the broadcast time
        assert len(tx) == 14 and tx[-1].t == row["t100"]
        assert len(log[DecisionRecord]) == row["n_decisions"] and len(log[Informed]) == row["n_decisions"] + 1
        assert log.summary.metrics["t100"] == row["t100"]
    # the three methods of a trial share graph, source and seed: the same first sender
    assert len({read_log(f)[Transmission][0].sender for f in files}) == 1
    assert np.isfinite([r["t100"] for r in rows]).all()
