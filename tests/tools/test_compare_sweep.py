"""``rhcast compare`` on the sweep machinery reproduces its seeded golden numbers.

The golden file ``golden/compare_forest_formation_small.json`` was first computed by the
comparison code the sweep replaced (``compare_policies``, commit 3822c6a), and is
regenerated on purpose by ``golden/make_compare_golden.py`` when results change (its
docstring lists when and why): ``forest-formation`` with 6 robots and a 20 s run, seeds
0..3, the three policies. The same case as a sweep of ``scenario`` trials over the shipped
``compare.toml`` must give the same summary (broadcast times, paired 95 % intervals, coverage,
pooled rate ratios, status counts, pooled reliability), float for float, and the same per-run
metrics.
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

from rhcast.errors import ConfigError
from rhcast.tools.compare import compare_groups, compare_spec, compare_summary
from rhcast.tools.sweep import LocalPool, parse_spec, run_sweep

GOLDEN = Path(__file__).parent / "golden"


def _golden_case():
    spec = importlib.util.spec_from_file_location("make_compare_golden", GOLDEN / "make_compare_golden.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.slow
def test_compare_on_the_sweep_reproduces_the_golden_numbers(tmp_path):
    case = _golden_case()
    golden = json.loads(case.FILE.read_text())
    spec = compare_spec([case.SCENARIO], seeds=case.SEEDS,
                        parameters={"robots.count": case.ROBOTS, "run.duration": case.DURATION})
    res = run_sweep(spec, table=tmp_path / "compare.csv", backend=LocalPool(2))
    assert res.failed == 0
    (runs,) = compare_groups(spec, res.rows).values()
    assert compare_summary(runs) == golden["summary"]
    for policy, ms in golden["runs"].items():
        assert [m["seed"] for m in runs[policy]] == list(case.SEEDS)
        for got, want in zip(runs[policy], ms):
            for key, value in want.items():
                if key == "reliability":  # per-run intervals are not stored: the pooled ones are compared above
                    value = [{k: r[k] for k in ("bin", "count", "predicted", "observed")} for r in value]
                assert got[key] == value, (policy, got["seed"], key)


def test_compare_specs_are_checked():
    with pytest.raises(ConfigError, match=r"grid: needs a policy\.kind axis"):
        compare_spec(["forest-formation"], seeds=[0, 1], base=parse_spec(
            '[sweep]\nkind = "scenario"\nseeds = [0]\n[grid]\nrobots.count = [4, 5]'))
    with pytest.raises(ConfigError, match=r"a comparison spec runs scenario trials"):
        compare_spec(["forest-formation"], seeds=[0, 1], base=parse_spec('[sweep]\nkind = "calibration"\nseeds = [0]'))
    with pytest.raises(ConfigError, match=r"grid\.robots\.count: also set in \[parameters\]"):
        compare_spec(["forest-formation"], seeds=[0, 1], parameters={"robots.count": 4}, base=parse_spec(
            '[sweep]\nkind = "scenario"\nseeds = [0]\n[grid]\nrobots.count = [4, 5]\npolicy.kind = ["rhc", "coverage"]'))
    spec = compare_spec(["forest-formation", "forest-patrol"], seeds=range(3, 6))
    assert spec.seeds == (3, 4, 5) and len(spec.trials()) == 2 * 3 * 3
