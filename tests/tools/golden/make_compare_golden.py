"""Regenerate the golden output of ``rhcast compare`` pinned by ``tests/tools/test_compare_sweep.py``.

``compare_forest_formation_small.json`` was first produced at commit 3822c6a by the comparison
code of that commit (``compare_policies``, its own process pool). It has since been
regenerated on purpose, through the sweep machinery that ``rhcast compare`` runs on, when
results changed: the link-budget subproblems moved to their interior-point solver
(``control/_link_qp.py``), and (2026-12-13) robot-tree contacts became inelastic as
documented (the velocity into the tree is removed; before, an aliasing bug left it) and the
Jacobian got one tangent column per link pair::

    .venv/bin/python tests/tools/golden/make_compare_golden.py

The case is small so that the test runs in seconds: ``forest-formation`` with 6 robots and a
20 s run, seeds 0..3, the three policies. The file holds the summary (broadcast times with
their paired 95 % intervals, coverage, pooled rate ratios, status counts, pooled
reliability) and every run's metrics. Only rerun this script on purpose (a deliberate change
of results); a refactoring that changes any of these numbers is a change of results.
"""

import json
from pathlib import Path

HERE = Path(__file__).parent

#: The pinned case (also read by the test).
SCENARIO = "forest-formation"
ROBOTS = 6
DURATION = 20.0
SEEDS = (0, 1, 2, 3)
FILE = HERE / "compare_forest_formation_small.json"

if __name__ == "__main__":
    import tempfile

    from rhcast.tools.compare import compare_groups, compare_spec, compare_summary
    from rhcast.tools.sweep import LocalPool, run_sweep

    spec = compare_spec([SCENARIO], seeds=SEEDS, parameters={"robots.count": ROBOTS, "run.duration": DURATION})
    with tempfile.TemporaryDirectory() as tmp:
        res = run_sweep(spec, table=Path(tmp) / "compare.csv", backend=LocalPool(2))
    assert res.failed == 0
    (runs,) = compare_groups(spec, res.rows).values()
    for ms in runs.values():
        for m in ms:
            m.pop("wall_time", None)  # a measurement of the machine, not a result
    doc = {"scenario": SCENARIO, "robots": ROBOTS, "duration": DURATION, "seeds": list(SEEDS),
           "summary": compare_summary(runs), "runs": runs}
    FILE.write_text(json.dumps(doc, indent=1, allow_nan=False) + "\n")
