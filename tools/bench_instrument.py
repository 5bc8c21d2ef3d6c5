"""Run the controller benchmark on an older controller, with the phase split attached from outside.

Controllers before :attr:`Decision.timings <rhcast.control.Decision.timings>` existed report
no phases. To compare with them on the same machine, check the older commit out in a git
worktree with its own virtual environment, copy this file and ``tools/bench_controller.py``
into its ``tools/``, and run, from the worktree::

    python tools/bench_instrument.py --instrument 20 before.json

``--instrument`` wraps the older program's methods with wall-clock accumulators: every call
of ``Program.predict`` (which returned ``q`` and ``J`` together) counts as ``jacobian``,
``Program.solve`` as ``solve``, building and compiling a cvxpy program inside a step as
``compile``. Without ``--instrument`` the controller's own timings are used. The optional
third argument selects cases by index in :data:`~rhcast.tools.bench_controller.CASES`
(comma-separated).
"""

from __future__ import annotations

import json
import sys
import time
import warnings


def _instrument() -> None:
    from rhcast.control import _program as pg
    from rhcast.control import receding_horizon as rh

    acc: dict[str, float] = {}

    def wrap(cls, name: str, key: str) -> None:
        f = getattr(cls, name)

        def g(*a, **k):
            t0 = time.perf_counter()
            try:
                return f(*a, **k)
            finally:
                acc[key] = acc.get(key, 0.0) + time.perf_counter() - t0

        setattr(cls, name, g)

    wrap(pg.Program, "predict", "jacobian")
    wrap(pg.Program, "solve", "solve")
    wrap(rh.RecedingHorizonController, "_program", "compile")
    decide = rh.RecedingHorizonController.decide

    def timed(self, *a, **k):
        acc.clear()
        d = decide(self, *a, **k)
        object.__setattr__(d, "timings", dict(acc))
        return d

    rh.RecedingHorizonController.decide = timed


def main(argv: list[str]) -> None:
    """``[--instrument] [runs] [out.json] [case indices]``."""
    if "--instrument" in argv:
        _instrument()
    args = [a for a in argv if not a.startswith("--")]
    runs = int(args[0]) if args else 20
    out = args[1] if len(args) > 1 else None
    from rhcast.tools import bench_controller as bc
    from rhcast.tools.clikit import print_table

    cases = bc.CASES if len(args) < 3 else tuple(c for i, c in enumerate(bc.CASES) if str(i) in args[2].split(","))
    warnings.filterwarnings("ignore")
    start = time.perf_counter()
    rows = bc.bench_controller(runs, cases=cases, tick=lambda s: print(
        f"{s} {time.perf_counter() - start:.1f} s", file=sys.stderr, flush=True))
    print_table(bc.controller_table(rows))
    if out:
        with open(out, "w") as fh:
            json.dump([r.as_dict() for r in rows], fh, indent=1)


if __name__ == "__main__":
    main(sys.argv[1:])
