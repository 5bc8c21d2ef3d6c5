"""Regenerate the golden output of ``rhcast compare`` pinned by ``tests/tools/test_compare_sweep.py``.

``compare_forest_formation_small.json`` was produced by this script at commit 3822c6a, with
the comparison code of that commit (``compare_policies``: its own process pool, before
``rhcast compare`` ran on the sweep machinery)::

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
    from rhcast.tools.cli_run import compare_policies, compare_summary, load_config

    cfg = load_config(SCENARIO, robots=ROBOTS).updated({"run": {"duration": DURATION}})
    runs = compare_policies(cfg, seeds=SEEDS, workers=2)
    for ms in runs.values():
        for m in ms:
            m.pop("wall_time", None)  # a measurement of the machine, not a result
    doc = {"scenario": SCENARIO, "robots": ROBOTS, "duration": DURATION, "seeds": list(SEEDS),
           "summary": compare_summary(runs), "runs": runs}
    FILE.write_text(json.dumps(doc, indent=1, allow_nan=False) + "\n")
