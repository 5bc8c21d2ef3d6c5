"""``rhcast sweep plot``: the curves' numbers against an independent computation, and the PNG."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats as ss
from typer.testing import CliRunner

from rhcast.errors import ConfigError
from rhcast.tools.cli import app
from rhcast.tools.sweep import get_kind, read_table, table_columns, write_table
from rhcast.tools.sweep.plot import sweep_curves



@pytest.fixture
def table(tmp_path):
    """A calibration table written directly (no trials run): value = mean + sd z, 8 seeds, two labels."""
    kind = get_kind("calibration")
    rows = []
    for mean in (0.0, 1.0, 3.0):
        for label in ("a", "b"):
            for seed in range(8):
                z = float(np.random.default_rng([seed, int(mean), ord(label)]).standard_normal())
                rows.append({"trial_key": f"{mean}-{label}-{seed}", "kind": "calibration", "status": "ok",
                             "seed": seed, "mean": mean, "sd": 1.0, "work": 0.0, "label": label,
                             "value": mean + z, "z": z, "wall_pid": 1})
    rows.append({**rows[0], "trial_key": "failed", "status": "error", "value": None, "error": "RuntimeError: x"})
    path = tmp_path / "cal.csv"
    write_table(rows, path, kind)
    assert [c.name for c in table_columns(kind)] == read_table(path)[0]
    return path


def test_curves_are_means_with_t_intervals(table):
    cols, rows = read_table(table)
    curves = sweep_curves(cols, rows, x="mean", y="value", hue="label")
    assert list(curves.curves) == ["a", "b"] and curves.rows == 48  # the failed row is left out
    for label, pts in curves.curves.items():
        assert [x for x, _ in pts] == [0.0, 1.0, 3.0]
        for x, est in pts:
            vals = np.array([r["value"] for r in rows if r["status"] == "ok" and r["label"] == label
                             and r["mean"] == x])
            lo, hi = ss.t.interval(0.95, vals.size - 1, loc=vals.mean(), scale=ss.sem(vals))
            assert est.n == 8 and est.mean == pytest.approx(vals.mean(), rel=1e-14)
            assert (est.lo, est.hi) == (pytest.approx(lo, rel=1e-12), pytest.approx(hi, rel=1e-12))


def test_other_varying_parameters_must_be_fixed(table):
    cols, rows = read_table(table)
    with pytest.raises(ConfigError, match=r"parameters other than --x and --hue vary in the rows: label \('a', 'b'\); "
                                          r"select rows with --where label=VALUE, or plot label as --hue"):
        sweep_curves(cols, rows, x="mean", y="value")
    with pytest.raises(ConfigError, match="'label' is not a numeric outcome"):
        sweep_curves(cols, rows, x="mean", y="label", hue="label")


def test_cli_writes_a_png(tmp_path, table):
    runner = CliRunner()
    png = tmp_path / "fig" / "value.png"
    res = runner.invoke(app, ["sweep", "plot", str(table), "--x", "mean", "--y", "value", "--hue", "label",
                              "--out", str(png)])
    assert res.exit_code == 0, res.output
    data = png.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
    res = runner.invoke(app, ["sweep", "plot", str(table), "--x", "mean", "--y", "value", "--where", "label=b",
                              "--hue", "none"])
    assert res.exit_code == 0, res.output
    assert (tmp_path / "cal-value-vs-mean.png").read_bytes()[:4] == b"\x89PNG"
    res = runner.invoke(app, ["sweep", "plot", str(table), "--x", "radius", "--y", "value"])
    assert res.exit_code == 2 and "'--x'" in res.output and "'radius' is not a column" in res.output
    res = runner.invoke(app, ["sweep", "plot", str(table), "--x", "mean", "--y", "value", "--where", "label=c"])
    assert res.exit_code == 2 and "no row has label = 'c'" in res.output
