"""Regenerate the golden outputs of ``rhcast paper`` pinned by ``tests/tools/test_paper_golden.py``.

The files in this folder were first produced by this script at commit e17ead0 (before ``rhcast
paper`` ran on the sweep machinery), with the paper code of that commit, and regenerated with the
current code when the controller's SCP iterates changed (the speed work: one exact Jacobian per
step, Broyden updates, a direct Clarabel QP; later the exact Jacobian's contraction summed over
``a`` first, which moves the exact predictor's SCP iterates within its stopping tolerance: the
15-node CTMC numbers by at most 2.6e-4 relative, the statuses not at all; later the dual solver
of the receiver/sender subproblems, whose solutions differ from Clarabel's within its tolerance,
~1e-6, which over a closed loop changes some transmissions), which changes the decisions and so
the trials::

    .venv/bin/python tests/tools/golden/make_paper_golden.py

and the 15-node file by the command line of that commit::

    .venv/bin/rhcast paper --trials 2 --cells 15 --seed 0 --out /tmp/golden15
    cp /tmp/golden15/table1.json tests/tools/golden/paper_15_trials2_seed0.json

They pin the numbers: a refactoring that changes any of them is a change of results, not a
refactoring. Only rerun this script on purpose (a deliberate change of the protocol).
"""

from dataclasses import replace
from pathlib import Path

from rhcast.tools.paper import CELLS, PaperConfig, SweepConfig, run_paper, run_sweep, write_outputs, write_sweep

HERE = Path(__file__).parent

#: A 6-node cell with all three methods and a 20-node "100" cell: every code path, in seconds.
TINY = replace(CELLS["15"], name="tiny", n=6, p=0.6)
SMALL_100 = replace(CELLS["100"], n=20, p=0.3)

if __name__ == "__main__":
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        res = run_paper(PaperConfig(trials=4, seed=0, cells=(TINY, SMALL_100)), workers=2)
        paths = write_outputs(res, Path(tmp) / "paper", figures=False)
        (HERE / "paper_tiny_small100_trials4_seed0.json").write_text(paths["table1.json"].read_text())
        sw = run_sweep(SweepConfig(trials=3, seed=1, r_values=(0.1, 0.4), methods=("ctmc", "rmc"), cell=TINY),
                       workers=2)
        paths = write_sweep(sw, Path(tmp) / "sweep")
        (HERE / "cost_speed_tiny_trials3_seed1.json").write_text(paths["cost_speed.json"].read_text())
