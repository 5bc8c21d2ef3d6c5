"""``rhcast paper`` on the sweep machinery gives the numbers of the paper code it replaced.

The golden files in ``golden/`` were first computed by the paper code of commit e17ead0 (its own
worker pool and records), before ``rhcast paper`` became a sweep, and this test showed the sweep
machinery gave them number for number. They were regenerated once, on purpose, when the
controller's SCP changed its iterates (one exact Jacobian per step plus Broyden updates, a direct
Clarabel QP): a different but equally valid decision path gives different trials.
``golden/make_paper_golden.py`` says how. Same configuration and seeds, same ``table1.json`` and
``cost_speed.json``, number for number: the bootstrap draws, the t quantiles and every mean are
computed in the same order.
Only the ``config`` block may gain keys, and the documents may gain the time-convention blocks.
The 15-node file is pinned by ``test_paper.py::test_cli_paper_small_run`` (the same command).
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

from rhcast.tools.paper import CELLS, PaperConfig, SweepConfig, run_paper, run_sweep, summarize, sweep_summary
from rhcast.tools.sweep import LocalPool

GOLDEN = Path(__file__).parent / "golden"

#: The golden cells (golden/make_paper_golden.py).
TINY = replace(CELLS["15"], name="tiny", n=6, p=0.6)
SMALL_100 = replace(CELLS["100"], n=20, p=0.3)

#: Keys the new documents add (the time conventions); everything else must be equal.
NEW_KEYS = {"time_convention", "conventions"}


def _plain(doc):
    return json.loads(json.dumps(doc))


def _contains(new, old) -> bool:
    """``new`` holds everything ``old`` does (dicts may have gained keys, e.g. a new controller setting)."""
    if isinstance(old, dict):
        return isinstance(new, dict) and all(k in new and _contains(new[k], v) for k, v in old.items())
    return new == old


def _same(new: dict, old: dict) -> None:
    assert set(old) <= set(new) and set(new) - set(old) <= NEW_KEYS
    for key in old:
        if key == "config":
            assert _contains(new[key], old[key])
        elif key != "rhcast_version":
            assert new[key] == old[key], key


def test_table1_small_case_is_unchanged(tmp_path):
    old = json.loads((GOLDEN / "paper_tiny_small100_trials4_seed0.json").read_text())
    res = run_paper(PaperConfig(trials=4, seed=0, cells=(TINY, SMALL_100)), backend=LocalPool(2),
                    table=tmp_path / "trials.csv")
    new = _plain(summarize(res))
    _same(new, old)
    assert new["time_convention"] == "continuous"
    assert new["conventions"]["continuous"]["tiny"]["rmc"]["mean"] == old["tiny"]["rmc"]
    # the same rows give the same document once more, read back from the table (resume path)
    again = run_paper(PaperConfig(trials=4, seed=0, cells=(TINY, SMALL_100)), backend=LocalPool(1),
                      table=tmp_path / "trials.csv")
    assert again.ran == 0
    assert _plain(summarize(again)) == new


def test_cost_speed_small_case_is_unchanged():
    old = json.loads((GOLDEN / "cost_speed_tiny_trials3_seed1.json").read_text())
    res = run_sweep(SweepConfig(trials=3, seed=1, r_values=(0.1, 0.4), methods=("ctmc", "rmc"), cell=TINY),
                    backend=LocalPool(2))
    _same(_plain(sweep_summary(res)), old)
